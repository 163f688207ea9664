# PPO on MuJoCo with a reward learned from preferences: Christiano et al., "Deep reinforcement learning from human
# preferences", NeurIPS 2017 (arXiv:1706.03741). The PPO part follows CleanRL's ppo_continuous_action.py.
import contextlib
import math
import os
import random
import sqlite3
import time
from collections import deque
from dataclasses import dataclass
from typing import Literal

import gymnasium as gym
import numpy as np
import torch
import tyro
from gymnasium.wrappers.utils import RunningMeanStd
from torch import nn, optim
from torch.distributions.normal import Normal
from torch.utils.tensorboard import SummaryWriter


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    seed: int = 1
    """seed of the experiment"""
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=False`"""
    cuda: bool = True
    """if toggled, cuda will be used when it is available"""
    track: bool = False
    """if toggled, this experiment will be tracked with Weights and Biases"""
    wandb_project_name: str = "prefppo"
    """the wandb's project name"""
    wandb_entity: str | None = None
    """the entity (team) of wandb's project"""
    capture_video: bool = False
    """whether to capture videos of the agent's performance (check out `videos` folder)"""
    save_model: bool = False
    """whether to save the final policy and reward ensemble into `runs/{run_name}` (labels, checkpoints: always)"""
    resume: str | None = None
    """continue a stopped or killed run from its folder `runs/<run_name>`, with that run's arguments"""

    # Algorithm specific arguments
    env_id: str = "Hopper-v5"
    """the id of the MuJoCo environment (continuous actions)"""
    total_timesteps: int = 1000000
    """total timesteps of the experiments, the random-policy phase of preference learning included"""
    learning_rate: float = 3e-4
    """the learning rate of the optimizer"""
    num_envs: int = 1
    """the number of parallel game environments"""
    num_steps: int = 2048
    """the number of steps to run in each environment per policy rollout"""
    anneal_lr: bool = True
    """Toggle learning rate annealing for policy and value networks"""
    gamma: float = 0.99
    """the discount factor gamma"""
    gae_lambda: float = 0.95
    """the lambda for the general advantage estimation"""
    num_minibatches: int = 32
    """the number of mini-batches"""
    update_epochs: int = 10
    """the K epochs to update the policy"""
    norm_adv: bool = True
    """Toggles advantages normalization"""
    clip_coef: float = 0.2
    """the surrogate clipping coefficient"""
    clip_vloss: bool = True
    """Toggles whether or not to use a clipped loss for the value function, as per the paper."""
    ent_coef: float = 0.0
    """coefficient of the entropy"""
    vf_coef: float = 0.5
    """coefficient of the value function"""
    max_grad_norm: float = 0.5
    """the maximum norm for the gradient clipping"""
    target_kl: float | None = None
    """the target KL divergence threshold"""
    eval_episodes: int = 10
    """episodes of the standard env run with the final deterministic policy (0 skips the evaluation)"""

    # Preference learning arguments (Sec. 2.2 and App. A.1 of the paper)
    reward_source: Literal["pref", "env"] = "pref"
    """`pref`: PPO on the reward learned from preferences; `env`: plain PPO on the env's true reward (the baseline)"""
    fixed_horizon: bool = False
    """the paper's fixed-horizon episodes (App. A): unhealthy states penalised instead of ended. Off by default: the
    episode ends as in the standard env and a segment that reaches the end goes on in an absorbing state of reward 0"""
    num_labels: int = 1400
    """the label budget: preference queries answered over the whole run"""
    segment_length: int | None = None
    """steps per query segment; default 1.5 s of the task, from rl-teacher's per-env table"""
    ensemble_size: int = 3
    """reward predictors in the ensemble, each fitted to its own bootstrap resample (1 turns the ensemble off)"""
    reward_dropout: float = 0.0
    """dropout probability in the reward predictors; the paper uses dropout "in some domains" (Sec. 2.2.3): Atari"""
    reward_l2: float = 1e-3
    """initial L2 coefficient, then adapted within L2_RANGE times it to keep validation loss in [1.1, 1.5] x training
    loss (0 turns L2 off)"""
    label_noise: float = 0.1
    """assumed chance that the teacher answers uniformly at random: P' = (1 - noise) P + noise / 2 (0 turns it off)"""
    query_selection: Literal["disagreement", "random", "diverse"] = "disagreement"
    """`disagreement`: ask the pairs whose predicted preference varies most across the ensemble; `random`: any;
    `diverse`: of the most disputed pairs, a batch spread over state space (k-center, as B-Pref's kcenter_disagree)"""
    candidate_multiplier: int = 10
    """candidate pairs sampled per query asked, for the disagreement and diverse pickers"""
    diverse_multiplier: int = 5
    """with `diverse`: the top-variance pairs kept per query asked, from which k-center picks (B-Pref: half of them)"""
    initial_label_fraction: float = 0.25
    """share of the budget labelled on rollouts of the randomly initialised policy, before RL starts"""
    initial_label_rounds: int = 1
    """rounds in which the initial labels are asked, each picked by the ensemble fitted to the rounds before (1: all
    at once, by the untrained ensemble, as in the paper; 4 was tried, see the README)"""
    label_schedule_horizon: float = 2e6
    """T0 of the label rate, proportional to T0 / (T + T0) at RL step T"""
    pretrain_epochs: int = 200
    """epochs over the initial labels before RL starts"""
    reward_updates: int = 2
    """reward-model minibatch updates after every rollout (the paper fits the reward continuously, asynchronously)"""
    reward_batch_size: int = 64
    """labelled pairs per reward-model minibatch"""
    reward_learning_rate: float = 3e-4
    """Adam learning rate of the reward ensemble"""
    reward_loss: Literal["comparison", "regression"] = "comparison"
    """`comparison`: Bradley-Terry on the labels; `regression`: MSE to the segments' true returns (Sec. 3.3 "target")"""

    # Simulated teachers of B-Pref (Lee et al. 2021): a preset, and overrides of its parameters
    teacher: Literal["oracle", "stoc", "mistake", "skip", "equal", "myopic", "human"] = "oracle"
    """who answers the queries: the paper's oracle (the higher true return wins), a B-Pref preset (see TEACHERS), or
    `human`: you, on a web page (see README)"""
    teacher_beta: float | None = None
    """rationality: labels drawn with P[first] = sigmoid(beta (R1 - R2)); inf always picks the better (None: preset)"""
    teacher_gamma: float | None = None
    """myopia: step t of an L-step segment weighs gamma^(L-1-t) in the teacher's return (None: preset)"""
    teacher_eps: float | None = None
    """mistake: chance that the teacher's label is flipped (None: preset)"""
    teacher_skip: float | None = None
    """skip: queries with both returns below this fraction of a typical segment return are dropped (None: preset)"""
    teacher_equal: float | None = None
    """equal: returns closer than this fraction of a typical segment return are labelled 0.5 (None: preset)"""
    label_host: str = "127.0.0.1"
    """`--teacher human`: the address the labeling page listens on (the default is reachable from this machine only)"""
    label_port: int = 8765
    """`--teacher human`: the labeling page's port (0 picks a free one)"""
    label_guide: str | None = None
    """`--teacher human`: what "better" means, shown above the clips (default: the paper's guide for the task)"""
    preferences: str | None = None
    """start with the labels of an earlier run's preference database, `runs/<run_name>/preferences.sqlite`"""

    # Offline data: queries cut from recorded trajectories, some of known reward (format in the README)
    offline_dataset: str | None = None
    """npz file of trajectories: the initial labels are asked on its segments instead of on random-policy rollouts"""
    anchor_fraction: float = 0.0
    """with --offline-dataset: share of its episodes whose true rewards the reward model is told (anchor segments)"""
    save_dataset: str | None = None
    """write every step of this run (raw obs, executed actions, reward paid, episode ends) to this npz file"""

    # to be filled in runtime
    batch_size: int = 0
    """the batch size (computed in runtime)"""
    minibatch_size: int = 0
    """the mini-batch size (computed in runtime)"""
    num_iterations: int = 0
    """the number of iterations (computed in runtime)"""
    num_random_iterations: int = 0
    """rollouts of the initial policy before RL starts (computed in runtime)"""
    pool_rollouts: int = 0
    """latest rollouts kept to cut online queries from (computed in runtime)"""


# Segment lengths (steps) of rl-teacher's 1.5 s clips, rl_teacher/envs.py.
SEGMENT_LENGTH = {"Hopper": 60, "Walker2d": 45, "HalfCheetah": 30, "Swimmer": 60, "Ant": 30, "Reacher": 15,
                  "InvertedPendulum": 15, "InvertedDoublePendulum": 15}  # fmt: skip


def fail(message: str):
    """A one-line error and exit code 1, instead of a traceback from deep inside."""
    raise SystemExit(f"error: {message}")


def check_args(args: Args) -> None:
    """Rejects impossible settings up front, and fills in the per-env defaults."""
    try:
        spec = gym.spec(args.env_id)
    except gym.error.Error as e:
        fail(f"unknown env id {args.env_id!r} ({e}); pick a MuJoCo env such as Hopper-v5 or HalfCheetah-v5")
    probe = gym.make(spec)
    action_space, dt = probe.action_space, getattr(probe.unwrapped, "dt", 0.02)
    probe.close()
    if not isinstance(action_space, gym.spaces.Box):
        fail(
            f"{args.env_id} has a {action_space} action space; this script needs continuous actions (Box), "
            "use prefa2c_atari.py for Atari"
        )
    args.batch_size = args.num_envs * args.num_steps
    args.minibatch_size = args.batch_size // args.num_minibatches
    args.num_iterations = args.total_timesteps // args.batch_size
    if args.num_iterations < 1:
        fail(f"--total-timesteps {args.total_timesteps} is less than one rollout ({args.batch_size} steps)")
    if args.reward_source == "env":
        if args.offline_dataset or args.anchor_fraction or args.teacher != "oracle" or args.preferences:
            fail("--offline-dataset, --anchor-fraction, --teacher and --preferences need --reward-source pref")
        return
    if not 0 <= args.anchor_fraction < 1 or (args.anchor_fraction and not args.offline_dataset):
        fail(f"--anchor-fraction {args.anchor_fraction} needs --offline-dataset and must be in [0, 1)")
    if args.num_labels < 1:
        fail(f"--num-labels must be at least 1, got {args.num_labels}")
    if args.ensemble_size < 1:
        fail(f"--ensemble-size must be at least 1, got {args.ensemble_size}")
    if not 0 <= args.label_noise < 1:
        fail(f"--label-noise must be in [0, 1), got {args.label_noise}")
    for name, value in TEACHERS.get(args.teacher, ORACLE).items():  # the preset fills the parameters not given
        if getattr(args, f"teacher_{name}") is None:
            setattr(args, f"teacher_{name}", value)
    if not (args.teacher_beta > 0 and 0 < args.teacher_gamma <= 1 and 0 <= args.teacher_eps <= 1):
        fail(
            f"teacher parameters out of range: --teacher-beta {args.teacher_beta} must be > 0, --teacher-gamma "
            f"{args.teacher_gamma} in (0, 1], --teacher-eps {args.teacher_eps} in [0, 1]"
        )
    if min(args.teacher_skip, args.teacher_equal) < 0:
        fail(f"--teacher-skip {args.teacher_skip} and --teacher-equal {args.teacher_equal} must be >= 0")
    if args.reward_loss == "regression" and (
        args.teacher == "human" or any(getattr(args, f"teacher_{k}") != v for k, v in ORACLE.items())
    ):
        fail("--reward-loss regression fits the true segment returns, which only the oracle teacher gives")
    if args.teacher == "human" and args.offline_dataset:
        fail("--teacher human needs clips, drawn from simulator states that an --offline-dataset does not hold")
    if not 0 < args.initial_label_fraction <= 1:
        fail(f"--initial-label-fraction must be in (0, 1] (1: all labels before RL), got {args.initial_label_fraction}")
    if args.initial_label_rounds < 1:
        fail(f"--initial-label-rounds must be at least 1, got {args.initial_label_rounds}")
    if args.query_selection == "diverse" and not 1 <= args.diverse_multiplier <= args.candidate_multiplier:
        fail(
            f"--diverse-multiplier {args.diverse_multiplier} must be between 1 and --candidate-multiplier "
            f"{args.candidate_multiplier}: the pairs it keeps are taken from the candidates"
        )
    if args.segment_length is None:
        args.segment_length = SEGMENT_LENGTH.get(args.env_id.split("-")[0], min(60, round(1.5 / dt)))
    horizon = spec.max_episode_steps or math.inf
    if not 1 <= args.segment_length <= min(horizon, args.num_steps):
        fail(
            f"--segment-length {args.segment_length} must be between 1 and the episode length ({horizon}) "
            f"and the rollout length (--num-steps {args.num_steps})"
        )
    # Enough random-policy steps that the initial labels' segments need not overlap: two segments per label.
    initial_steps = 2 * args.segment_length * math.ceil(args.initial_label_fraction * args.num_labels)
    args.pool_rollouts = max(1, math.ceil(initial_steps / args.batch_size))
    args.num_random_iterations = 0 if args.offline_dataset else args.pool_rollouts  # a dataset replaces them
    if args.num_random_iterations >= args.num_iterations:
        fail(
            f"label budget too large for the run: {args.num_labels} labels need {args.num_random_iterations} "
            f"random-policy rollouts of the {args.num_iterations} in --total-timesteps {args.total_timesteps}; "
            "lower --num-labels or raise --total-timesteps"
        )


# ---------------------------------------------------------------------------------------------------------------
# Environment
# ---------------------------------------------------------------------------------------------------------------
# What the oracle judges by, per step: the standard env's reward, control costs included. rl-teacher dropped them (a
# rater cannot see a torque), but a rater does see a limb thrash, and a policy paid nothing for it thrashes: on
# Reacher, whose control cost is most of a random arm's reward, PrefPPO ended below the random policy (README). Added
# for the pendulums: rl-teacher's terms for what a rater sees of a balancing pole (rl_teacher/envs.py).
TEACHER_REWARD = {
    # the pole's tilt grades the steps that stay up, which the env pays 1 each
    "InvertedPendulum": lambda sim: -(sim.data.qpos[1] ** 2),
    # the height of the tip above the 1 m at which the episode ends
    "InvertedDoublePendulum": lambda sim: 10 * (sim.data.site_xpos[0, 2] - 1),
}


class OracleReward(gym.Wrapper):
    """With `oracle_reward`, pays the reward the oracle judges by; with `fixed_horizon`, also hides termination from
    the learner and the reward model (App. A: a done signal leaks reward information), a state where the standard env
    would have ended being penalised instead. Always reports the return the *standard* env would have given, for
    evaluation against published PPO numbers."""

    def __init__(self, env: gym.Env, fixed_horizon: bool, oracle_reward: bool = False):
        super().__init__(env)
        self.fixed_horizon = fixed_horizon
        self.oracle_reward = fixed_horizon or oracle_reward
        self.visible_terms = TEACHER_REWARD.get(env.spec.name, lambda sim: 0.0)
        # the bonus of the envs that end when unhealthy (Hopper, Walker2d, Ant); the pendulums' reward includes theirs
        self.healthy_reward = env.unwrapped._healthy_reward if hasattr(env.unwrapped, "is_healthy") else 0.0

    def reset(self, **kwargs):
        self.standard_return, self.standard_length, self.standard_done = 0.0, 0, False
        self.training_return = 0.0
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        # v5 envs built with terminate_when_unhealthy=False still know when the standard env would have ended.
        healthy = getattr(self.env.unwrapped, "is_healthy", True)
        if not self.standard_done:
            self.standard_return += float(reward)
            self.standard_length += 1
            self.standard_done = terminated or not healthy
        if self.oracle_reward:
            # instead of termination, a state where the standard env would have ended costs its healthy bonus (the
            # env pays 0 there, the oracle -1, so that falling is worse than the absorbing state's 0 after it)
            reward = float(reward) + self.visible_terms(self.env.unwrapped) - (0.0 if healthy else self.healthy_reward)
        self.training_return += float(reward)
        if self.fixed_horizon:
            terminated = False
        if terminated or truncated:
            info["standard_return"], info["standard_length"] = self.standard_return, self.standard_length
            info["training_return"] = self.training_return  # the true return of the episode the learner saw
        return obs, reward, terminated, truncated, info


def make_mujoco(env_id: str, fixed_horizon: bool, **kwargs) -> gym.Env:
    """The standard env, or one that keeps running when unhealthy."""
    if fixed_horizon:
        try:
            return gym.make(env_id, terminate_when_unhealthy=False, **kwargs)
        except TypeError:  # HalfCheetah, Swimmer, ...: nothing to switch off, OracleReward hides the rest
            pass
    return gym.make(env_id, **kwargs)


def track_agent(env: gym.Env) -> gym.Env:
    """Makes the env's rgb_array camera follow its root body: gymnasium v5's default camera stays where the episode
    starts, and a walker or a swimmer soon leaves the frame. For --capture-video and the human teacher's clips; an
    agent whose root cannot move (Reacher's arm) keeps the env's own camera."""
    import mujoco  # only now: mujoco reads MUJOCO_GL (headless rendering) when it is first imported

    sim = env.unwrapped
    root_joint = sim.model.jnt_type[sim.model.body_jntadr[1]] if sim.model.body_jntnum[1] else None
    if root_joint in (int(mujoco.mjtJoint.mjJNT_FREE), int(mujoco.mjtJoint.mjJNT_SLIDE)):
        camera = sim.mujoco_renderer
        tracking = {"type": int(mujoco.mjtCamera.mjCAMERA_TRACKING), "trackbodyid": 1}
        camera.default_cam_config = dict(camera.default_cam_config or {}) | tracking
        camera.camera_id = None  # otherwise every frame resets the camera to the free one
    return env


def make_env(env_id, idx, capture_video, run_name, fixed_horizon, oracle_reward=False):
    def thunk():
        if capture_video and idx == 0:
            env = track_agent(make_mujoco(env_id, fixed_horizon, render_mode="rgb_array"))
            env = gym.wrappers.RecordVideo(env, f"videos/{run_name}")
        else:
            env = make_mujoco(env_id, fixed_horizon)
        env = OracleReward(env, fixed_horizon, oracle_reward)
        return gym.wrappers.ClipAction(env)

    return thunk


# App. A.1: the raters saw each MuJoCo segment as a 1.5 s clip, whatever its length in steps (rl-teacher plays Hopper's
# 60 steps at 40 fps, Reacher's 15 at 10).
CLIP_SECONDS = 1.5


class SegmentRenderer:
    """For the human teacher, in its render thread: draws a segment from its stored simulator states (qpos, qvel),
    so the learner never renders, with a camera that follows the agent; a frame per step, played over 1.5 s."""

    def __init__(self, env_id: str, size: int = 256):
        self.env = gym.make(env_id, render_mode="rgb_array", width=size, height=size)
        self.env.reset(seed=0)
        track_agent(self.env)
        self.sim = self.env.unwrapped

    def __call__(self, states):
        frames = []
        for state in states:
            self.sim.set_state(state[: self.sim.model.nq], state[self.sim.model.nq :])
            frames.append(self.env.render())
        return np.stack(frames), len(frames) / CLIP_SECONDS

    def close(self):
        self.env.close()


def normalize_obs(raw_obs: np.ndarray, obs_rms: RunningMeanStd) -> np.ndarray:
    """What the policy sees: CleanRL's NormalizeObservation and clip, kept outside the env so that the reward model
    gets the raw observations (pitfalls.md: drifting normalisation would move its inputs under it)."""
    return np.clip((raw_obs - obs_rms.mean) / np.sqrt(obs_rms.var + 1e-8), -10, 10)


# ---------------------------------------------------------------------------------------------------------------
# Reward ensemble (Sec. 2.2.3, App. A.1)
# ---------------------------------------------------------------------------------------------------------------
class EnsembleLinear(nn.Module):
    """K independent linear layers applied in one batched matmul, so the whole ensemble trains in one pass."""

    def __init__(self, ensemble_size: int, in_features: int, out_features: int):
        super().__init__()
        bound = 1 / math.sqrt(in_features)  # nn.Linear's default initialisation, per member
        self.weight = nn.Parameter(torch.empty(ensemble_size, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(ensemble_size, 1, out_features).uniform_(-bound, bound))

    def forward(self, x):  # (n, in) shared by all members, then (K, n, out)
        return torch.matmul(x, self.weight) + self.bias


class RewardEnsemble(nn.Module):
    """K predictors r(o, a): 2 hidden layers of 64, leaky ReLU 0.01 (App. A.1), optional dropout."""

    def __init__(self, obs_dim: int, act_dim: int, ensemble_size: int, dropout: float):
        super().__init__()
        k = ensemble_size
        self.net = nn.Sequential(
            EnsembleLinear(k, obs_dim + act_dim, 64), nn.LeakyReLU(0.01), nn.Dropout(dropout),
            EnsembleLinear(k, 64, 64), nn.LeakyReLU(0.01), nn.Dropout(dropout),
            EnsembleLinear(k, 64, 1),
        )  # fmt: skip
        self.register_buffer("input_mean", torch.zeros(obs_dim + act_dim))
        self.register_buffer("input_std", torch.ones(obs_dim + act_dim))
        self.register_buffer("member_mean", torch.zeros(k))
        self.register_buffer("member_std", torch.ones(k))
        self.register_buffer("reward_mean", torch.zeros(()))
        self.register_buffer("reward_std", torch.ones(()))

    @torch.no_grad()
    def fit_input_scale(self, obs, actions):
        """Standardises each input dimension by its mean and std over the given steps, once, before the first labels.
        Raw dimensions differ up to 100x in scale (Reacher: joint velocities std 9, the fingertip-to-target vector its
        reward depends on 0.1), while initialisation, Adam's step and L2 treat every weight alike: a small dimension
        needs large weights, which come slowly and cost the most L2. Fixed afterwards, so that a stored segment means
        the same to the model for the whole run (pitfalls.md); a dimension constant over the steps keeps its scale."""
        steps = torch.cat([obs, actions], -1).flatten(0, -2)
        steps = steps[~steps.isnan().any(-1)]
        std = steps.std(0)
        self.input_mean, self.input_std = steps.mean(0), torch.where(std > 1e-6, std, 1.0)

    def member_rewards(self, obs, actions):
        """Per-step reward of every member: (..., D) -> (K, ...). A NaN observation is a step after the episode ended,
        in the absorbing state, which earns 0 (as the env's reward does): this pins the offset of the learned reward."""
        alive = ~obs.isnan().any(-1)
        x = (torch.cat([obs, actions], -1) - self.input_mean) / self.input_std
        rewards = x.new_zeros(len(self.member_mean), *x.shape[:-1])
        rewards[:, alive] = self.net(x[alive]).squeeze(-1)  # only the steps before the end: on Hopper a third
        return rewards

    def segment_returns(self, seg_obs, seg_actions):
        """Summed, undiscounted reward of each segment per member (Eq. 1): (..., L, D) -> (K, ...)."""
        return self.member_rewards(seg_obs, seg_actions).sum(-1)

    @torch.no_grad()
    def forward(self, obs, actions):
        """The reward given to PPO: members normalised on their own, averaged, normalised again (Sec. 2.2.3)."""
        return self.normalize(self.member_rewards(obs, actions))

    def normalize(self, members):
        members = members.movedim(0, -1)
        return (((members - self.member_mean) / self.member_std).mean(-1) - self.reward_mean) / self.reward_std

    @torch.no_grad()
    def fit_normalization(self, obs, actions, center=True):
        """Sets every member, and their mean, to zero mean and unit std on the given steps; returns their reward.
        Without `center` only the scale is set, to a root mean square of 1: once comparisons with ended segments have
        fixed the reward of living against the absorbing state's 0, a shift would change which is better, ending the
        episode or going on; and a member that predicts a constant reward of living (std 0) must not blow up."""
        self.eval()

        def scale(x, dim=-1):
            return (x.std(dim) if center else x.pow(2).mean(dim).sqrt()).clamp_min(1e-8)

        members = self.member_rewards(obs, actions).flatten(1)
        self.member_mean, self.member_std = members.mean(1) * center, scale(members)
        self.reward_mean.zero_(), self.reward_std.fill_(1.0)
        reward = self.normalize(members)
        self.reward_mean, self.reward_std = reward.mean() * center, scale(reward)
        return ((reward - self.reward_mean) / self.reward_std).reshape(obs.shape[:-1])

    def l2_penalty(self):
        """Sum of squared weights, per member: (K,)."""
        return sum(layer.weight.pow(2).sum((1, 2)) for layer in self.net if isinstance(layer, EnsembleLinear))


def preference_loss(returns, mu, label_noise):
    """Bradley-Terry cross-entropy (Eq. 1-2) with the label-noise mixture P' = (1 - e) P + e / 2 (Sec. 2.2.3).
    returns: (..., 2) summed rewards of the two segments; mu: (...) probability that the first is preferred."""
    logit = returns[..., 0] - returns[..., 1]
    log_keep = math.log1p(-label_noise)
    log_random = torch.full_like(logit, math.log(label_noise / 2) if label_noise > 0 else -math.inf)
    log_p_first = torch.logaddexp(log_keep + nn.functional.logsigmoid(logit), log_random)
    log_p_second = torch.logaddexp(log_keep + nn.functional.logsigmoid(-logit), log_random)
    return -(mu * log_p_first + (1 - mu) * log_p_second)


# How far from --reward-l2 adaptive L2 may go. With a few hundred labels the validation loss stays above 1.5x the
# training loss, so the rule raises L2 to its cap: at 1000x (1.0) it flattened Reacher's reward (README), at 10x the
# model learns on every task of Fig. 1; unbounded, it grew some members' L2 to 3,500 and zeroed them for good.
L2_RANGE = (0.1, 10.0)


def adapt_l2(l2_coef, train_loss, val_loss, factor=1.1, bounds=(0.0, math.inf)):
    """Raises L2 where validation loss exceeds 1.5x training loss, lowers it below 1.1x (App. A), within `bounds`:
    a member whose held-out pairs are harder than its training pairs never gets into the band, and unbounded, its L2
    grew until it flattened the member to a constant for good (3 of PrefPPO's 72 Hopper members; 0.001 to 3,500)."""
    ratio = val_loss / train_loss
    adapted = torch.where(ratio > 1.5, l2_coef * factor, torch.where(ratio < 1.1, l2_coef / factor, l2_coef))
    return adapted.clamp(*bounds)


# float32 blobs: true_returns (2,), obs (2, L, obs_dim), actions (2, L, act_dim), anchor_returns (2,), NaN if unknown
LABEL_COLUMNS = "time, teacher, mu, true_returns, obs, actions, anchor_returns"


class PreferenceDB:
    """The labelled pairs D: both segments' (raw obs, action), the label mu = P(first preferred), the true returns
    (for diagnostics only), and per member a Poisson(1) bootstrap count: a count of 0, chance 1/e, puts the pair
    in that member's held-out validation set (Sec. 2.2.3: bootstrap resamples, 1/e held out).
    Every label lives first in an SQLite file, committed before it counts, so that no label is lost when a run is
    killed; `sync` then loads the rows it has not seen. The human teacher's web page writes rows from its own thread."""

    def __init__(self, path, segment_length, obs_dim, act_dim, ensemble_size):
        self.path, self.shape = path, {"segment_length": segment_length, "obs_dim": obs_dim, "act_dim": act_dim}
        self.obs = torch.zeros(0, 2, segment_length, obs_dim)
        self.actions = torch.zeros(0, 2, segment_length, act_dim)
        self.mu, self.true_returns = torch.zeros(0), torch.zeros(0, 2)
        # Known-reward anchors, apart from the labels: the true return a segment is known to have, NaN where unknown
        self.anchor_returns = torch.zeros(0, 2)
        self.counts = torch.zeros(0, ensemble_size)
        self.last_row = 0
        with self.connect() as con:
            con.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value INTEGER)")
            con.execute("CREATE TABLE IF NOT EXISTS labels (id INTEGER PRIMARY KEY, time REAL, teacher TEXT, "
                        "mu REAL, true_returns BLOB, obs BLOB, actions BLOB, anchor_returns BLOB)")  # fmt: skip
            con.executemany("INSERT OR IGNORE INTO meta VALUES (?, ?)", self.shape.items())
        self.check(path)

    def __len__(self):
        return len(self.mu)

    @contextlib.contextmanager
    def connect(self, path=None):
        """A connection that commits at the end of the `with` block (or rolls back on an error), then closes."""
        con = sqlite3.connect(f"file:{path}?mode=ro" if path else self.path, uri=bool(path), timeout=60)
        try:
            with con:
                yield con
        finally:
            con.close()

    def check(self, path):
        """Raises ValueError, with what to do, unless `path` is a preference database of segments of this shape."""
        try:
            with self.connect(path) as con:
                shape = dict(con.execute("SELECT key, value FROM meta").fetchall())
                con.execute(f"SELECT id, {LABEL_COLUMNS} FROM labels LIMIT 1").fetchall()
        except sqlite3.Error as e:
            raise ValueError(f"{path} is not a preference database written by this script ({e})") from e
        if shape != self.shape:
            raise ValueError(f"{path} holds segments of {shape}, this run needs {self.shape}")

    def persist(self, obs, actions, mu, true_returns, teacher, anchor_returns=None):
        """Commits labelled pairs to disk; safe to call from any thread."""
        if anchor_returns is None:
            anchor_returns = np.full((len(mu), 2), np.nan)
        rows = [(time.time(), teacher, float(m), *(np.asarray(x, np.float32).tobytes() for x in (r, o, a, k)))
                for o, a, m, r, k in zip(obs, actions, mu, true_returns, anchor_returns, strict=True)]  # fmt: skip
        with self.connect() as con:
            con.executemany(f"INSERT INTO labels ({LABEL_COLUMNS}) VALUES (?, ?, ?, ?, ?, ?, ?)", rows)

    def copy_from(self, path):
        """Adds every label of another run's database (`--preferences`)."""
        self.check(path)
        with self.connect() as con:
            con.execute("ATTACH DATABASE ? AS earlier", (f"file:{path}?mode=ro",))
            con.execute(f"INSERT INTO labels ({LABEL_COLUMNS}) SELECT {LABEL_COLUMNS} FROM earlier.labels ORDER BY id")

    def sync(self):
        """Loads the rows committed since the last call; returns how many."""
        with self.connect() as con:
            rows = con.execute("SELECT id, mu, true_returns, obs, actions, anchor_returns FROM labels WHERE id > ? "
                               "ORDER BY id", (self.last_row,)).fetchall()  # fmt: skip
        if not rows:
            return 0
        ids, mu, true_returns, obs, actions, anchor_returns = zip(*rows, strict=True)

        def load(blobs, like):
            return torch.from_numpy(np.stack([np.frombuffer(b, np.float32) for b in blobs])).view(-1, *like.shape[1:])

        self.obs = torch.cat([self.obs, load(obs, self.obs)])
        self.actions = torch.cat([self.actions, load(actions, self.actions)])
        self.true_returns = torch.cat([self.true_returns, load(true_returns, self.true_returns)])
        self.anchor_returns = torch.cat([self.anchor_returns, load(anchor_returns, self.anchor_returns)])
        self.mu = torch.cat([self.mu, torch.tensor(mu, dtype=torch.float32)])
        self.counts = torch.cat([self.counts, torch.poisson(torch.ones(len(rows), self.counts.shape[1]))])
        starved = self.counts.sum(0) == 0  # every member needs at least one training pair
        self.counts[-1, starved] = 1
        self.last_row = ids[-1]
        return len(rows)

    def add(self, obs, actions, mu, true_returns, anchor_returns=None, teacher="oracle"):
        anchor_returns = None if anchor_returns is None else anchor_returns.numpy()
        self.persist(obs.numpy(), actions.numpy(), mu.numpy(), true_returns.numpy(), teacher, anchor_returns)
        self.sync()


def train_reward_ensemble(
    reward_ensemble, optimizer, db, l2_coef, num_updates, batch_size, label_noise, device, regression=False,
    l2_bounds=(0.0, math.inf),
):  # fmt: skip
    """Minibatches shared by all members in one pass. Each member weights a pair by its bootstrap count, so the
    pairs it holds out (count 0) give its validation loss and accuracy at no extra cost; then L2 adapts (App. A).
    `regression` fits the segments' true returns by mean squared error instead (Sec. 3.3, "target"). A segment of
    known return (an anchor) enters the model with that return, which pins the scale and offset of the learned reward.
    Returns the new L2 coefficients and, per member, training loss, validation loss and validation accuracy."""
    reward_ensemble.train()
    sums = torch.zeros(6, len(l2_coef), device=device)  # over the round, per member: see `batch_sums`
    for _ in range(num_updates):
        idx = torch.randint(len(db), (batch_size,))
        mu, counts = db.mu[idx].to(device), db.counts[idx].T.to(device)
        returns = reward_ensemble.segment_returns(db.obs[idx].to(device), db.actions[idx].to(device))  # (K, B, 2)
        anchors = db.anchor_returns[idx].to(device)  # an anchor's known return stands in for its predicted sum
        returns = torch.where(anchors.isnan(), returns, anchors)
        if regression:
            loss = (returns - db.true_returns[idx].to(device)).pow(2).mean(-1)  # (K, B)
        else:
            loss = preference_loss(returns, mu, label_noise)  # (K, B)
        train_loss = (loss * counts).sum(1) / counts.sum(1).clamp_min(1)
        optimizer.zero_grad()
        (train_loss + l2_coef * reward_ensemble.l2_penalty()).sum().backward()
        optimizer.step()
        with torch.no_grad():
            held_out, decided = (counts == 0).float(), (mu != 0.5).float()
            correct = ((returns[..., 0] > returns[..., 1]).float() == mu).float()
            batch_sums = [
                loss * counts,
                counts,
                loss * held_out,
                held_out,
                correct * held_out * decided,
                held_out * decided,
            ]
            sums += torch.stack([x.sum(1) for x in batch_sums])
    train_loss, val_loss, val_accuracy = (sums[i] / sums[i + 1].clamp_min(1) for i in (0, 2, 4))
    # App. A's x1.1 step per epoch's worth of pairs: after a round of a few minibatches the loss ratio is too noisy
    # for a full step, which random-walked L2 over orders of magnitude within a run (PrefPPO's Hopper runs)
    factor = 1.1 ** min(1.0, num_updates * batch_size / len(db))
    l2_coef = torch.where(sums[3] > 0, adapt_l2(l2_coef, train_loss, val_loss, factor, l2_bounds), l2_coef)
    return l2_coef, train_loss, val_loss, val_accuracy


def learned_rewards(reward_ensemble, db, obs, actions):
    """r̂ for PPO on a rollout, (T, E). Comparisons fix the reward's offset only through segments that ended
    (absorbing state, reward 0): until D holds one, r̂ is centred and scaled on the rollout (Sec. 2.2.3). After, it is
    only scaled, and on the labelled segments: a rollout's own std collapses when the policy repeats itself (a Hopper
    standing still), which would blow up the reward of living."""
    if not db.obs.isnan().any():
        return reward_ensemble.fit_normalization(obs, actions, center=True)
    reference = torch.arange(0, len(db), max(1, len(db) // 256))  # 256 pairs spread over D's history
    seg_obs, seg_actions = db.obs[reference].to(obs.device), db.actions[reference].to(obs.device)
    alive = ~seg_obs.isnan().any(-1)
    reward_ensemble.fit_normalization(seg_obs[alive], seg_actions[alive], center=False)
    return reward_ensemble(obs, actions)


# ---------------------------------------------------------------------------------------------------------------
# Query picker
# ---------------------------------------------------------------------------------------------------------------
class SegmentPool:
    """The latest rollouts, raw, from which candidate segments are cut. A segment never spans a time limit; one that
    reaches a termination goes on in the absorbing state (NaN observations and actions, reward 0), so that a clip
    that falls is compared with one that does not. Simulator states are kept only for the human teacher, to draw the
    clips (zero-width otherwise); the absorbing state shows the last one."""

    def __init__(self, num_rollouts: int, segment_length: int):
        self.rollouts = deque(maxlen=num_rollouts)
        self.segment_length = segment_length

    def add(self, raw_obs, actions, true_rewards, sim_states, episode_ends, terminations=None):
        num_steps, L = raw_obs.shape[0], self.segment_length
        steps = torch.arange(num_steps, device=episode_ends.device).unsqueeze(1).expand_as(episode_ends)
        # the first step at or after each step on which an episode ends (num_steps + L if none)
        next_end = torch.where(episode_ends.bool(), steps, num_steps + L).flip(0).cummin(0).values.flip(0)
        next_end, steps = next_end[: num_steps - L + 1], steps[: num_steps - L + 1]
        terminations = torch.zeros_like(episode_ends) if terminations is None else terminations
        ends_in_termination = terminations.bool().gather(0, next_end.clamp_max(num_steps - 1)) & (next_end < num_steps)
        # start t is valid when no time limit comes before its last step (a termination may come anywhere)
        valid = (next_end >= steps + L - 1) | ends_in_termination
        lengths = (next_end - steps + 1).clamp_max(L)[valid]  # steps before the absorbing state
        starts = valid.nonzero()  # (m, 2): step, env
        columns = (raw_obs, actions, true_rewards, sim_states)
        # copies: on the CPU, .cpu() would keep the rollout buffers themselves, which every rollout overwrites
        self.rollouts.append(
            (*(x.to("cpu", copy=True) for x in columns), torch.cat([starts, lengths[:, None]], 1).cpu())
        )

    def typical_return(self) -> float:
        """The true return of a segment at the pool's mean reward per step: B-Pref's scale for the skip and equal
        thresholds (its mean episode return x L / episode length, the same in fixed-horizon episodes)."""
        return torch.cat([rewards.flatten() for _, _, rewards, *_ in self.rollouts]).mean().item() * self.segment_length

    def num_segments(self) -> int:
        return sum(len(starts) for *_, starts in self.rollouts)

    def steps(self):
        """Every step of the pool: raw obs (n, D) and executed actions (n, A)."""
        raw_obs = torch.cat([obs.flatten(0, 1) for obs, *_ in self.rollouts])
        actions = torch.cat([executed.flatten(0, 1) for _, executed, *_ in self.rollouts])
        return raw_obs, actions

    def sample_segments(self, num: int):
        """Uniform over valid segments of the pool: obs (n, L, D), actions (n, L, A), true rewards (n, L), simulator
        states (n, L, S)."""
        *columns, starts = zip(*self.rollouts, strict=True)
        starts = torch.cat([torch.nn.functional.pad(s, (1, 0), value=i) for i, s in enumerate(starts)])
        picked = starts[torch.randint(len(starts), (num,))]
        rollout, env, length = picked[:, :1], picked[:, 2:3], picked[:, 3:]
        offsets = torch.arange(self.segment_length)
        ended = offsets >= length  # (n, L): the absorbing state
        steps = picked[:, 1:2] + torch.minimum(offsets, length - 1)  # which repeats the last step's state
        obs, actions, rewards, states = (torch.stack(column)[rollout, steps, env] for column in columns)
        nan = ended.unsqueeze(-1)
        return obs.masked_fill(nan, math.nan), actions.masked_fill(nan, math.nan), rewards.masked_fill(ended, 0), states

    def sample_pairs(self, num_pairs: int):
        """Pairs of segments: obs (n, 2, L, D), actions (n, 2, L, A), true rewards (n, 2, L), states (n, 2, L, S)."""
        return tuple(x.view(num_pairs, 2, *x.shape[1:]) for x in self.sample_segments(2 * num_pairs))


# The file format of --offline-dataset and --save-dataset: an .npz archive, one row per step, episodes one after
# another (see the README).
DATASET_FIELDS = {"observations": 2, "actions": 2, "rewards": 1, "episode_ends": 1}  # name: number of dimensions


def save_dataset(path, raw_obs, actions, rewards, episode_ends):
    """Writes a run's steps, (T, E, ...) as collected, env after env; the last step of each env ends an episode."""
    episode_ends = episode_ends.bool().clone()
    episode_ends[-1] = True  # the recording stops there
    steps = [x.transpose(0, 1).flatten(0, 1).numpy() for x in (raw_obs, actions, rewards, episode_ends)]
    np.savez_compressed(path, **dict(zip(DATASET_FIELDS, steps, strict=True)))


def load_dataset(path: str, env_id: str) -> dict[str, torch.Tensor]:
    """Reads an --offline-dataset file and checks it against the env: any defect is a one-line error."""
    probe = gym.make(env_id)
    dims = {"observations": probe.observation_space.shape[0], "actions": probe.action_space.shape[0]}
    probe.close()
    try:
        with np.load(path, allow_pickle=False) as archive:
            data = {key: archive[key] for key in archive.files}
    except Exception as e:  # a missing file, not an archive, a corrupt member: numpy raises many kinds
        fail(f"--offline-dataset {path}: cannot read it as an .npz archive ({type(e).__name__}: {e})")
    missing = [name for name in DATASET_FIELDS if name not in data]
    if missing:
        fail(f"--offline-dataset {path}: no {', '.join(missing)} (it needs {', '.join(DATASET_FIELDS)})")
    for name, ndim in DATASET_FIELDS.items():
        field = data[name]
        if field.ndim != ndim or len(field) != len(data["observations"]) or len(field) == 0:
            fail(f"--offline-dataset {path}: {name} has shape {field.shape}; every field needs the same N > 0 rows")
        if name in dims and field.shape[1] != dims[name]:
            fail(f"--offline-dataset {path}: {name} have {field.shape[1]} dimensions, {env_id} has {dims[name]}")
        if not (np.issubdtype(field.dtype, np.number) or field.dtype == bool):
            fail(f"--offline-dataset {path}: {name} are {field.dtype}, not numbers")
    if not (np.isfinite(data["observations"]).all() and np.isfinite(data["actions"]).all()):
        fail(f"--offline-dataset {path}: observations and actions must be finite")
    if np.isinf(data["rewards"]).any() or not np.isin(data["episode_ends"], [0, 1]).all():
        fail(f"--offline-dataset {path}: rewards must be finite or NaN (unknown), episode_ends 0/1 or bool")
    dataset = {name: torch.tensor(data[name], dtype=torch.float32) for name in DATASET_FIELDS}
    dataset["episode_ends"][-1] = 1.0  # the file's last step ends an episode
    return dataset


def offline_pools(dataset, segment_length: int, anchor_fraction: float):
    """The dataset's segments, as a pool of segments to learn about and one of anchors: a random anchor_fraction of
    the episodes whose rewards are all known. Episodes with a NaN reward are left out: a synthetic teacher needs it."""
    ends = dataset["episode_ends"]
    episode = torch.cat([torch.zeros(1), ends.cumsum(0)[:-1]]).long()  # episode index of each step
    known = torch.ones(int(episode[-1]) + 1, dtype=torch.bool)
    known[episode[dataset["rewards"].isnan()]] = False
    known_episodes = known.nonzero().flatten()
    anchor = torch.zeros_like(known)
    anchor[known_episodes[torch.randperm(len(known_episodes))[: round(anchor_fraction * len(known_episodes))]]] = True
    if anchor_fraction > 0 and not 0 < anchor.sum() < len(known_episodes):
        fail(
            f"--anchor-fraction {anchor_fraction} of the dataset's {len(known_episodes)} episodes of known reward "
            "leaves no anchor or nothing else to learn about"
        )
    pools = []
    for chosen in (known & ~anchor, anchor):
        steps, pool = chosen[episode], SegmentPool(1, segment_length)
        if steps.sum() >= segment_length:
            obs, actions, rewards, ends = (dataset[name][steps].unsqueeze(1) for name in DATASET_FIELDS)
            pool.add(obs, actions, rewards, torch.zeros(len(obs), 1, 0), ends)  # no simulator states: no clips
        pools.append(pool if pool.rollouts and pool.num_segments() else None)
    if pools[0] is None or (anchor_fraction > 0 and pools[1] is None):
        fail(f"no episode of known reward in the dataset is {segment_length} steps long (--segment-length)")
    return pools


def pick_queries(
    reward_ensemble, seg_obs, seg_actions, num_queries, query_selection, diverse_multiplier=1, asked_obs=None
):
    """Indices of the candidate pairs to ask: those whose predicted P[first preferred] varies most across the
    ensemble (Sec. 2.2.4), or the first ones, since candidates are already drawn at random. `diverse` keeps the
    diverse_multiplier x num_queries most disputed pairs, then picks the batch from them by k-center, away from each
    other and from the pairs already asked (`asked_obs`, (m, 2, L, D)), so that it covers more of state space."""
    if query_selection == "random":
        return torch.arange(num_queries)
    reward_ensemble.eval()
    with torch.no_grad():
        returns = reward_ensemble.segment_returns(seg_obs, seg_actions)
        p_first = torch.sigmoid(returns[..., 0] - returns[..., 1])  # (K, n)
    variance = p_first.var(0, unbiased=False)
    if query_selection == "disagreement":
        return variance.topk(num_queries).indices.cpu()
    disputed = variance.topk(min(len(variance), diverse_multiplier * num_queries)).indices  # most disputed first
    # a pair's features: both segments' states, each observation dimension scaled by its std over the candidates
    seg_obs, asked_obs = seg_obs.nan_to_num(), None if asked_obs is None else asked_obs.nan_to_num()  # absorbing: 0
    scale = seg_obs[disputed].flatten(0, -2).std(0).clamp_min(1e-6)
    features = (seg_obs[disputed] / scale).flatten(1)
    asked = (asked_obs.to(seg_obs.device) / scale).flatten(1) if asked_obs is not None else features[:0]
    return disputed[k_center_greedy(features, num_queries, asked)].cpu()


def k_center_greedy(features, num_picks, centers):
    """Greedy farthest-point selection (k-center, Sener and Savarese 2018, as in B-Pref): each pick is the point
    farthest, in Euclidean distance, from the centers and the earlier picks; with no centers the first is point 0."""
    nearest = (
        torch.cdist(features, centers).min(1).values if len(centers) else features.new_full((len(features),), math.inf)
    )
    picks = []
    for _ in range(min(num_picks, len(features))):
        picks.append(int(nearest.argmax()))
        nearest = torch.minimum(nearest, (features - features[picks[-1]]).norm(dim=1))
    return torch.tensor(picks, dtype=torch.long)


def labels_wanted(rl_step: int, rl_total_steps: int, num_labels: int, initial_fraction: float, horizon: float) -> int:
    """Labels the schedule wants by RL step T: the initial share at T = 0, then a rate proportional to
    horizon / (T + horizon) (App. A.1), integrated and rescaled so the whole budget is spent at the end."""
    initial = math.ceil(initial_fraction * num_labels)
    spent = math.log1p(rl_step / horizon) / math.log1p(rl_total_steps / horizon)
    return min(num_labels, initial + math.floor((num_labels - initial) * min(1.0, spent) + 1e-9))


# ---------------------------------------------------------------------------------------------------------------
# Oracle teacher
# ---------------------------------------------------------------------------------------------------------------
def oracle_label(true_returns):
    """The paper's synthetic teacher: prefers the segment with the higher true return; equal returns give 0.5.
    true_returns: (n, 2); returns mu = P(first preferred), (n,)."""
    return (torch.sign(true_returns[:, 0] - true_returns[:, 1]) + 1) / 2


# B-Pref's simulated teachers (Lee et al. 2021, Sec. 3.2), as the parameters of `bpref_label`: rationality beta (inf:
# deterministic), myopia gamma, mistake eps, and the skip and equal thresholds as fractions of a typical segment return.
ORACLE = {"beta": math.inf, "gamma": 1.0, "eps": 0.0, "skip": 0.0, "equal": 0.0}
TEACHERS = {
    "oracle": ORACLE,
    "stoc": {**ORACLE, "beta": 1.0},
    "mistake": {**ORACLE, "eps": 0.1},
    "skip": {**ORACLE, "skip": 0.1},
    "equal": {**ORACLE, "equal": 0.1},
    "myopic": {**ORACLE, "gamma": 0.9},
}


def bpref_label(seg_rewards, typical_return, beta, gamma, eps, skip, equal):
    """B-Pref's simulated teacher (Lee et al. 2021) on the true per-step rewards of the pairs, (n, 2, L), in its order:
    skip, equal, myopia, rationality, mistake. With the oracle's parameters it is `oracle_label` and draws no random
    numbers. Returns mu = P(first preferred) of the answered queries, and which of the n were answered (not skipped)."""
    returns = seg_rewards.sum(-1)
    # B-Pref's thresholds: the fraction times a typical segment's return; a threshold <= 0 skips nothing
    skip_threshold, equal_threshold = skip * typical_return, equal * typical_return
    answered = returns.max(1).values > skip_threshold if skip_threshold > 0 else torch.ones(len(returns), dtype=bool)
    equally_good = (returns[:, 0] - returns[:, 1]).abs() < equal_threshold  # on the undiscounted returns, as B-Pref
    if gamma < 1:  # the myopic teacher weighs recent steps more: the last step 1, the first gamma^(L-1)
        steps = seg_rewards.shape[-1]
        returns = (seg_rewards * gamma ** torch.arange(steps - 1, -1, -1, dtype=seg_rewards.dtype)).sum(-1)
    if math.isinf(beta):
        mu = oracle_label(returns)
    else:  # a Bradley-Terry rater: the better segment wins more often the larger the gap
        mu = torch.bernoulli(torch.sigmoid(beta * (returns[:, 0] - returns[:, 1])))
    if eps > 0:
        mu = torch.where(torch.rand(len(mu)) < eps, 1 - mu, mu)
    mu = torch.where(equally_good, 0.5, mu)
    return mu[answered], answered


def ask_teacher(args, reward_ensemble, db, pool, num_queries, device, anchor_pool=None, human=None):
    """One round of queries: candidates cut from the pool, the picker's choice, the teacher's labels into D (skipped
    queries are dropped, Sec. 2.2: "can't tell"). With an anchor pool, the second segment of every pair is an anchor,
    whose known return goes into D. A human teacher gets the queries on its page and answers them while RL goes on
    (asynchronous, Sec. 2.1). Returns the number asked, skipped ones too (B-Pref counts them)."""
    num_candidates = num_queries * args.candidate_multiplier
    if anchor_pool is None:
        cand_obs, cand_actions, cand_rewards, cand_states = pool.sample_pairs(num_candidates)
    else:
        pairs = zip(pool.sample_segments(num_candidates), anchor_pool.sample_segments(num_candidates), strict=True)
        cand_obs, cand_actions, cand_rewards, cand_states = (torch.stack(pair, 1) for pair in pairs)
    picked = pick_queries(
        reward_ensemble, cand_obs.to(device), cand_actions.to(device), num_queries, args.query_selection,
        args.diverse_multiplier, db.obs,
    )  # fmt: skip
    if human is not None:  # what the page stores with the answer: the segments and their true returns
        for i in picked:
            human.ask(
                (cand_obs[i].numpy(), cand_actions[i].numpy(), cand_rewards[i].sum(-1).numpy()), cand_states[i].numpy()
            )
        return len(picked)
    seg_rewards = cand_rewards[picked]
    mu, answered = bpref_label(
        seg_rewards, pool.typical_return(), args.teacher_beta, args.teacher_gamma, args.teacher_eps, args.teacher_skip,
        args.teacher_equal,
    )  # fmt: skip
    true_returns = seg_rewards.sum(-1)[answered]
    anchor_returns = torch.full_like(true_returns, math.nan)
    if anchor_pool is not None:
        anchor_returns[:, 1] = true_returns[:, 1]
    if answered.any():
        db.add(
            cand_obs[picked][answered], cand_actions[picked][answered], mu, true_returns, anchor_returns, args.teacher
        )
    return len(picked)


# ---------------------------------------------------------------------------------------------------------------
# PPO learner
# ---------------------------------------------------------------------------------------------------------------
def layer_init(layer, std=2**0.5, bias_const=0.0):
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    def __init__(self, envs):
        super().__init__()
        obs_dim = np.array(envs.single_observation_space.shape).prod()
        act_dim = np.prod(envs.single_action_space.shape)
        self.critic = nn.Sequential(
            layer_init(nn.Linear(obs_dim, 64)), nn.Tanh(),
            layer_init(nn.Linear(64, 64)), nn.Tanh(),
            layer_init(nn.Linear(64, 1), std=1.0),
        )  # fmt: skip
        self.actor_mean = nn.Sequential(
            layer_init(nn.Linear(obs_dim, 64)), nn.Tanh(),
            layer_init(nn.Linear(64, 64)), nn.Tanh(),
            layer_init(nn.Linear(64, act_dim), std=0.01),
        )  # fmt: skip
        self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))

    def get_value(self, x):
        return self.critic(x)

    def get_action_and_value(self, x, action=None):
        action_mean = self.actor_mean(x)
        probs = Normal(action_mean, torch.exp(self.actor_logstd.expand_as(action_mean)))
        if action is None:
            action = probs.sample()
        return action, probs.log_prob(action).sum(1), probs.entropy().sum(1), self.critic(x)


def save_checkpoint(path: str, **state):
    """Written beside the old one, then renamed over it: a run killed while saving keeps its last checkpoint."""
    torch.save(state, f"{path}.tmp")
    os.replace(f"{path}.tmp", path)


def load_checkpoint(run_dir: str) -> dict:
    """The checkpoint of `run_dir`, its arguments as Args with `resume` set."""
    path = os.path.join(run_dir, "checkpoint.pt")
    if not os.path.exists(path):
        fail(f"no checkpoint at {path}: --resume takes the folder of a run of this script, runs/<run_name>")
    try:
        checkpoint = torch.load(path, weights_only=False)
        checkpoint["args"] = Args(**(checkpoint["args"] | {"resume": run_dir}))  # fails for another script's run
        return checkpoint
    except Exception as e:
        fail(f"{path} cannot be read ({e}); the run's labels are safe in its preferences.sqlite, see --preferences")


def evaluate_policy(agent, obs_rms, env_id, episodes, seed, device):
    """True returns of the deterministic policy on the standard env, with its own termination."""
    env = gym.wrappers.ClipAction(gym.make(env_id))
    returns = []
    for episode in range(episodes):
        raw_obs, _ = env.reset(seed=seed + episode)
        episode_return, done = 0.0, False
        while not done:
            with torch.no_grad():
                obs = torch.tensor(normalize_obs(raw_obs, obs_rms), dtype=torch.float32, device=device)
                action = agent.actor_mean(obs[None])[0].cpu().numpy()
            raw_obs, reward, terminated, truncated, _ = env.step(action)
            episode_return += float(reward)
            done = terminated or truncated
        returns.append(episode_return)
    env.close()
    return returns


if __name__ == "__main__":
    args = tyro.cli(Args)
    if args.resume:
        if args.preferences:
            fail("--resume continues a run with its own labels; --preferences starts a new one: give one of them")
        checkpoint = load_checkpoint(args.resume)
        args = checkpoint["args"]
    if args.capture_video or args.teacher == "human":
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; read when mujoco is first imported
    check_args(args)
    preferences = args.reward_source == "pref"
    dataset = load_dataset(args.offline_dataset, args.env_id) if args.offline_dataset else None  # checked up front
    run_name = f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    if args.resume:
        run_dir = args.resume.rstrip("/")
    else:
        run_dir = f"runs/{run_name}"
        try:  # two runs in one folder would share, and mix, one preference database and one checkpoint
            os.makedirs(run_dir)
        except FileExistsError:
            fail(f"{run_dir} exists: a run of the same --env-id, --exp-name and --seed started in the same second; "
                 "give this one another --exp-name")  # fmt: skip
    run_name = os.path.basename(run_dir)
    print(f"run folder: {run_dir} (TensorBoard logs, labels, checkpoint; --resume {run_dir} continues it)", flush=True)
    if args.track:
        import wandb

        wandb.init(
            project=args.wandb_project_name, entity=args.wandb_entity, sync_tensorboard=True,
            config=vars(args), name=run_name, monitor_gym=True, save_code=True,
        )  # fmt: skip
    writer = SummaryWriter(run_dir)
    writer.add_text(
        "hyperparameters",
        "|param|value|\n|-|-|\n" + "\n".join(f"|{key}|{value}|" for key, value in vars(args).items()),
    )

    # TRY NOT TO MODIFY: seeding
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")

    # env setup: the standard env's episodes, or with --fixed-horizon the paper's (App. A), and the oracle's reward.
    # SAME_STEP autoreset keeps every stored step a real transition (gymnasium 1.x defaults to NEXT_STEP).
    envs = gym.vector.SyncVectorEnv(
        [
            make_env(args.env_id, i, args.capture_video, run_name, args.fixed_horizon, preferences)
            for i in range(args.num_envs)
        ],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    obs_dim, act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    # the env's own bounds: gymnasium 1.x's ClipAction widens the vector env's action space to (-inf, inf)
    action_low = torch.tensor(envs.envs[0].unwrapped.action_space.low, device=device)
    action_high = torch.tensor(envs.envs[0].unwrapped.action_space.high, device=device)
    obs_rms, return_rms = RunningMeanStd(shape=(obs_dim,)), RunningMeanStd(shape=())

    agent = Agent(envs).to(device)
    optimizer = optim.Adam(agent.parameters(), lr=args.learning_rate, eps=1e-5)
    if preferences:
        reward_ensemble = RewardEnsemble(obs_dim, act_dim, args.ensemble_size, args.reward_dropout).to(device)
        reward_optimizer = optim.Adam(reward_ensemble.parameters(), lr=args.reward_learning_rate)
        l2_coef = torch.full((args.ensemble_size,), args.reward_l2, device=device)
        l2_bounds = tuple(f * args.reward_l2 for f in L2_RANGE)
        try:
            db_path = f"{run_dir}/preferences.sqlite"
            db = PreferenceDB(db_path, args.segment_length, obs_dim, act_dim, args.ensemble_size)
            if args.preferences and not args.resume:  # a resumed run has them already
                db.copy_from(args.preferences)
        except ValueError as e:
            fail(str(e))
        db.sync()
        pool = SegmentPool(args.pool_rollouts, args.segment_length)
        if dataset is not None:
            offline_pool, anchor_pool = offline_pools(dataset, args.segment_length, args.anchor_fraction)
        num_asked = len(db)  # queries put to the teacher: the budget counts skipped ones too (B-Pref)
        train_loss = val_loss = val_accuracy = torch.full((args.ensemble_size,), math.nan)
        state_dim = envs.call("state_vector")[0].shape[0] if args.teacher == "human" else 0
        teacher = None  # the human teacher's page, with `--teacher human`
        if args.teacher == "human":
            try:
                import labeling  # optional machinery, not the algorithm

                teacher = labeling.HumanTeacher(
                    lambda: SegmentRenderer(args.env_id),
                    lambda pair, mu: db.persist([pair[0]], [pair[1]], [mu], [pair[2]], "human"),
                    args.label_host, args.label_port, guide=labeling.guide_for(args.env_id, args.label_guide),
                )  # fmt: skip
            except ImportError as e:
                fail(f"--teacher human needs the labeling page's packages, see requirements.txt ({e})")
            except OSError as e:
                fail(
                    f"the labeling page cannot listen on {args.label_host}:{args.label_port} ({e}); try --label-port 0"
                )
            teacher.status["budget"] = args.num_labels
            port = teacher.url.rsplit(":", 1)[1]
            print(f"label at {teacher.url}  (ssh -L {port}:127.0.0.1:{port} host, from a laptop)", flush=True)

    # ALGO Logic: Storage setup
    obs = torch.zeros((args.num_steps, args.num_envs, obs_dim)).to(device)
    raw_obs = torch.zeros((args.num_steps, args.num_envs, obs_dim)).to(device)
    actions = torch.zeros((args.num_steps, args.num_envs, act_dim)).to(device)
    logprobs = torch.zeros((args.num_steps, args.num_envs)).to(device)
    true_rewards = torch.zeros((args.num_steps, args.num_envs)).to(device)
    dones = torch.zeros((args.num_steps, args.num_envs)).to(device)
    terminations = torch.zeros((args.num_steps, args.num_envs)).to(device)
    episode_ends = torch.zeros((args.num_steps, args.num_envs)).to(device)
    values = torch.zeros((args.num_steps, args.num_envs)).to(device)
    sim_states = torch.zeros((args.num_steps, args.num_envs, state_dim if preferences else 0))
    discounted_return = np.zeros(args.num_envs)
    learned_return = np.zeros(args.num_envs)

    # TRY NOT TO MODIFY: start the game
    global_step, start_iteration = 0, 0
    if args.resume:
        start_iteration, global_step = checkpoint["iteration"], checkpoint["global_step"]
        agent.load_state_dict(checkpoint["agent"]), optimizer.load_state_dict(checkpoint["optimizer"])
        obs_rms, return_rms = checkpoint["obs_rms"], checkpoint["return_rms"]
        discounted_return = checkpoint["discounted"]
        num_asked = max(checkpoint.get("num_asked", 0), len(db)) if preferences else 0
        if preferences:
            reward_ensemble.load_state_dict(checkpoint["reward_ensemble"]), l2_coef.copy_(checkpoint["l2_coef"])
            reward_optimizer.load_state_dict(checkpoint["reward_optimizer"])
        print(f"resumed {run_dir} at global_step={global_step}" + (f" with {len(db)} labels" if preferences else ""))
    start_time, start_step = time.time(), global_step
    next_raw_obs, _ = envs.reset(seed=args.seed + start_iteration)
    envs.action_space.seed(args.seed + start_iteration)
    next_done = torch.zeros(args.num_envs).to(device)
    rl_total_steps = (args.num_iterations - args.num_random_iterations) * args.batch_size
    initial = labels_wanted(  # the labels asked before RL starts
        0, rl_total_steps, args.num_labels, args.initial_label_fraction, args.label_schedule_horizon
    )
    wanted = initial  # labels the schedule wants by now, for the progress line
    pretrain_iteration = max(args.num_random_iterations, 1)  # the last random-policy rollout, or the first rollout
    recorded = []  # the rollouts, for --save-dataset

    for iteration in range(start_iteration + 1, args.num_iterations + 1):
        # what `--resume` needs, as it was after the previous iteration; the labels are on disk already
        save_checkpoint(
            f"{run_dir}/checkpoint.pt", args=vars(args), iteration=iteration - 1, global_step=global_step,
            agent=agent.state_dict(), optimizer=optimizer.state_dict(), obs_rms=obs_rms, return_rms=return_rms,
            discounted=discounted_return, **(dict(reward_ensemble=reward_ensemble.state_dict(), l2_coef=l2_coef,
            reward_optimizer=reward_optimizer.state_dict(), num_asked=num_asked) if preferences else {}),
        )  # fmt: skip
        rl_iteration = iteration - args.num_random_iterations  # <= 0 while the initial policy collects labels
        if args.anneal_lr and rl_iteration > 0:
            frac = 1.0 - (rl_iteration - 1.0) / (args.num_iterations - args.num_random_iterations)
            optimizer.param_groups[0]["lr"] = frac * args.learning_rate

        for step in range(args.num_steps):
            global_step += args.num_envs
            if rl_iteration > 0:  # the policy's input statistics, of the steps PPO learns from: the random-policy
                obs_rms.update(next_raw_obs)  # phase's narrow, quickly-falling states would outweigh them long after
            next_obs = torch.tensor(normalize_obs(next_raw_obs, obs_rms), dtype=torch.float32, device=device)
            obs[step], raw_obs[step], dones[step] = next_obs, torch.tensor(next_raw_obs, device=device), next_done
            if sim_states.shape[-1]:  # what the human teacher's clips are drawn from
                sim_states[step] = torch.tensor(np.stack(envs.call("state_vector")))

            # ALGO LOGIC: action logic
            with torch.no_grad():
                action, logprob, _, value = agent.get_action_and_value(next_obs)
                values[step] = value.flatten()
            actions[step] = action
            logprobs[step] = logprob

            # TRY NOT TO MODIFY: execute the game and log data.
            next_raw_obs, reward, terminated, truncated, infos = envs.step(action.cpu().numpy())
            next_done = torch.tensor(np.logical_or(terminated, truncated), dtype=torch.float32, device=device)
            true_rewards[step] = torch.tensor(reward, device=device)
            terminations[step] = torch.tensor(terminated, dtype=torch.float32, device=device)
            episode_ends[step] = next_done
            final_info = infos.get("final_info", {})
            for i in np.flatnonzero(final_info.get("_standard_return", [])):
                if rl_iteration > 0:  # the random policy's many short episodes would hide the phase's own lines
                    print(f"global_step={global_step}, episodic_return={final_info['standard_return'][i]:.1f}")
                writer.add_scalar("charts/episodic_return", final_info["standard_return"][i], global_step)
                writer.add_scalar("charts/episodic_length", final_info["standard_length"][i], global_step)
                writer.add_scalar("charts/training_return", final_info["training_return"][i], global_step)

        executed_actions = torch.max(torch.min(actions, action_high), action_low)
        if args.save_dataset:
            recorded.append([x.cpu().clone() for x in (raw_obs, executed_actions, true_rewards, episode_ends)])

        if preferences and rl_iteration <= 0:
            sps = int((global_step - start_step) / (time.time() - start_time))
            print(f"global_step={global_step}, random-policy phase: rollout {iteration} of "
                  f"{args.num_random_iterations}, for the first {initial} labels, SPS={sps}")  # fmt: skip

        # PREFERENCES: ask the teacher for the labels the schedule wants now, refit the reward, relabel the rollout
        if preferences:
            pool.add(raw_obs, executed_actions, true_rewards, sim_states, episode_ends, terminations)
            # With --initial-label-rounds > 1 the initial labels come in rounds, each picked by the ensemble fitted to
            # the rounds before: on Hopper, pairs picked by the untrained ensemble are mostly decided by which segment
            # stays up longer, and say little about moving forward (README: it fixed early r̂, not the final return).
            pretraining = iteration == pretrain_iteration
            if pretraining:  # the reward model's input scale, from the steps the initial queries are cut from
                reward_ensemble.fit_input_scale(*(pool if dataset is None else offline_pool).steps())
            num_rounds = args.initial_label_rounds if pretraining else 1
            for round_index in range(1, num_rounds + 1) if rl_iteration >= 0 else []:
                round_share = math.ceil(initial * round_index / num_rounds)  # the initial labels by this round's end
                if dataset is not None and pretraining:  # the initial labels, from the dataset
                    num_new = round_share - math.ceil(initial * (round_index - 1) / num_rounds)
                    num_asked += ask_teacher(args, reward_ensemble, db, offline_pool, num_new, device, anchor_pool)
                last_print = 0.0
                while True:
                    wanted = labels_wanted(
                        rl_iteration * args.batch_size, rl_total_steps, args.num_labels, args.initial_label_fraction,
                        args.label_schedule_horizon,
                    )  # fmt: skip
                    wanted = min(wanted, round_share) if round_index < num_rounds else wanted
                    db.sync()  # the human's answers since the last rollout, from disk
                    if args.teacher == "human":  # a few queries waiting at most: the rater gets fresh ones, no backlog
                        num_new = min(wanted - len(db), teacher.max_waiting) - teacher.waiting()
                    else:
                        num_new = wanted - num_asked
                    if num_new > 0:
                        num_asked += ask_teacher(args, reward_ensemble, db, pool, num_new, device, human=teacher)
                    if args.teacher != "human" or not pretraining or len(db) >= wanted:
                        break
                    # the initial labels are the reward model's first training set: RL waits for them (App. A.1)
                    teacher.status.update(labels=len(db), wanted=initial, message="RL waits for the initial labels.")
                    if time.time() - last_print > 30:
                        print(f"waiting for the initial labels before RL starts: {len(db)}/{initial}, at {teacher.url}")
                        last_print = time.time()
                    time.sleep(0.5)
                # pre-training before RL: epochs over the initial labels (App. A.1); later a few updates per rollout
                epochs = args.pretrain_epochs if round_index == num_rounds else args.pretrain_epochs // num_rounds
                updates = (
                    [math.ceil(len(db) / args.reward_batch_size)] * epochs if pretraining else [args.reward_updates]
                )
                for num_updates in updates if len(db) else []:  # a skipping teacher may have left D empty
                    l2_coef, train_loss, val_loss, val_accuracy = train_reward_ensemble(
                        reward_ensemble, reward_optimizer, db, l2_coef, num_updates, args.reward_batch_size,
                        args.label_noise, device, args.reward_loss == "regression",
                        l2_bounds=l2_bounds,
                    )  # fmt: skip
            if rl_iteration >= 0:
                rewards = learned_rewards(reward_ensemble, db, raw_obs, executed_actions)  # the rollout, relabelled
                writer.add_scalar("reward/labels", len(db), global_step)
                writer.add_scalar("reward/queries", num_asked, global_step)
                writer.add_scalar("reward/train_loss", train_loss.mean().item(), global_step)
                writer.add_scalar("reward/val_loss", val_loss.mean().item(), global_step)
                writer.add_scalar("reward/val_accuracy", val_accuracy.mean().item(), global_step)
                writer.add_scalar("reward/l2_coef", l2_coef.mean().item(), global_step)
                if args.teacher == "human":
                    teacher.status.update(labels=len(db), wanted=wanted, val_accuracy=val_accuracy.mean().item(),
                                          message="RL is running; labels are welcome at any time.")  # fmt: skip
            if pretraining:
                print(f"reward pre-training: {args.pretrain_epochs} epochs over {len(db)} labels, held-out accuracy "
                      f"{val_accuracy.mean().item():.3f}; RL starts: {rl_total_steps} steps of PPO on the learned "
                      f"reward, {args.num_labels - len(db)} more labels asked over them", flush=True)  # fmt: skip
            if rl_iteration <= 0:  # the initial policy only collects experience for the first labels
                continue
            correlation = torch.corrcoef(torch.stack([rewards.flatten(), true_rewards.flatten()]))[0, 1]
            writer.add_scalar("reward/true_reward_correlation", correlation.item(), global_step)
        else:
            rewards = true_rewards

        # Scale rewards by the running std of the discounted return, exactly as CleanRL's NormalizeReward and
        # TransformReward(clip 10) do, so both reward sources meet the same PPO with its tuned defaults.
        step_rewards, step_terminations = rewards.cpu().numpy(), terminations.cpu().numpy()
        scaled_rewards = np.zeros_like(step_rewards)
        for step in range(args.num_steps):
            discounted_return = discounted_return * args.gamma * (1 - step_terminations[step]) + step_rewards[step]
            return_rms.update(discounted_return)
            scaled_rewards[step] = np.clip(step_rewards[step] / np.sqrt(return_rms.var + 1e-8), -10, 10)
        scaled_rewards = torch.tensor(scaled_rewards, device=device)
        if preferences:
            for step, step_ends in enumerate(episode_ends.cpu().numpy()):
                learned_return += step_rewards[step]
                for i in np.flatnonzero(step_ends):
                    writer.add_scalar("charts/learned_return", learned_return[i], global_step)
                    learned_return[i] = 0.0

        # bootstrap value if not done
        with torch.no_grad():
            next_obs = torch.tensor(normalize_obs(next_raw_obs, obs_rms), dtype=torch.float32, device=device)
            next_value = agent.get_value(next_obs).reshape(1, -1)
            advantages = torch.zeros_like(scaled_rewards).to(device)
            lastgaelam = 0
            for t in reversed(range(args.num_steps)):
                if t == args.num_steps - 1:
                    nextnonterminal = 1.0 - next_done
                    nextvalues = next_value
                else:
                    nextnonterminal = 1.0 - dones[t + 1]
                    nextvalues = values[t + 1]
                delta = scaled_rewards[t] + args.gamma * nextvalues * nextnonterminal - values[t]
                advantages[t] = lastgaelam = delta + args.gamma * args.gae_lambda * nextnonterminal * lastgaelam
            returns = advantages + values

        # flatten the batch
        b_obs = obs.reshape((-1, obs_dim))
        b_logprobs = logprobs.reshape(-1)
        b_actions = actions.reshape((-1, act_dim))
        b_advantages = advantages.reshape(-1)
        b_returns = returns.reshape(-1)
        b_values = values.reshape(-1)

        # Optimizing the policy and value network
        b_inds = np.arange(args.batch_size)
        clipfracs = []
        for _epoch in range(args.update_epochs):
            np.random.shuffle(b_inds)
            for start in range(0, args.batch_size, args.minibatch_size):
                end = start + args.minibatch_size
                mb_inds = b_inds[start:end]

                _, newlogprob, entropy, newvalue = agent.get_action_and_value(b_obs[mb_inds], b_actions[mb_inds])
                logratio = newlogprob - b_logprobs[mb_inds]
                ratio = logratio.exp()

                with torch.no_grad():
                    # calculate approx_kl http://joschu.net/blog/kl-approx.html
                    old_approx_kl = (-logratio).mean()
                    approx_kl = ((ratio - 1) - logratio).mean()
                    clipfracs += [((ratio - 1.0).abs() > args.clip_coef).float().mean().item()]

                mb_advantages = b_advantages[mb_inds]
                if args.norm_adv:
                    mb_advantages = (mb_advantages - mb_advantages.mean()) / (mb_advantages.std() + 1e-8)

                # Policy loss
                pg_loss1 = -mb_advantages * ratio
                pg_loss2 = -mb_advantages * torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)
                pg_loss = torch.max(pg_loss1, pg_loss2).mean()

                # Value loss
                newvalue = newvalue.view(-1)
                if args.clip_vloss:
                    v_loss_unclipped = (newvalue - b_returns[mb_inds]) ** 2
                    v_clipped = b_values[mb_inds] + torch.clamp(
                        newvalue - b_values[mb_inds], -args.clip_coef, args.clip_coef
                    )
                    v_loss_clipped = (v_clipped - b_returns[mb_inds]) ** 2
                    v_loss = 0.5 * torch.max(v_loss_unclipped, v_loss_clipped).mean()
                else:
                    v_loss = 0.5 * ((newvalue - b_returns[mb_inds]) ** 2).mean()

                entropy_loss = entropy.mean()
                loss = pg_loss - args.ent_coef * entropy_loss + v_loss * args.vf_coef

                optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                optimizer.step()

            if args.target_kl is not None and approx_kl > args.target_kl:
                break

        y_pred, y_true = b_values.cpu().numpy(), b_returns.cpu().numpy()
        var_y = np.var(y_true)
        explained_var = np.nan if var_y == 0 else 1 - np.var(y_true - y_pred) / var_y

        # TRY NOT TO MODIFY: record rewards for plotting purposes
        writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
        writer.add_scalar("losses/value_loss", v_loss.item(), global_step)
        writer.add_scalar("losses/policy_loss", pg_loss.item(), global_step)
        writer.add_scalar("losses/entropy", entropy_loss.item(), global_step)
        writer.add_scalar("losses/old_approx_kl", old_approx_kl.item(), global_step)
        writer.add_scalar("losses/approx_kl", approx_kl.item(), global_step)
        writer.add_scalar("losses/clipfrac", np.mean(clipfracs), global_step)
        writer.add_scalar("losses/explained_variance", explained_var, global_step)
        sps = int((global_step - start_step) / (time.time() - start_time))
        labels = ""
        if preferences:
            labels = (f", labels={len(db)} (wanted now {wanted}, budget {args.num_labels}), "
                      f"reward_val_accuracy={val_accuracy.mean().item():.3f}")  # fmt: skip
        print(f"global_step={global_step}, SPS={sps}{labels}")
        writer.add_scalar("charts/SPS", sps, global_step)

    if args.eval_episodes > 0:
        eval_returns = evaluate_policy(agent, obs_rms, args.env_id, args.eval_episodes, args.seed + 10_000, device)
        for episode, episode_return in enumerate(eval_returns):
            writer.add_scalar("eval/episodic_return", episode_return, episode)
        print(f"eval: true return over {args.eval_episodes} episodes of the standard env, "
              f"mean={np.mean(eval_returns):.1f} std={np.std(eval_returns):.1f}")  # fmt: skip

    if args.save_dataset:
        save_dataset(args.save_dataset, *(torch.cat(rollouts) for rollouts in zip(*recorded, strict=True)))
        print(f"dataset of {len(recorded) * args.batch_size} steps saved to {args.save_dataset}")

    if args.save_model:
        model_path = f"{run_dir}/{args.exp_name}.cleanrl_model"
        checkpoint = {"args": vars(args), "agent": agent.state_dict(),
                      "obs_rms": {"mean": obs_rms.mean, "var": obs_rms.var, "count": obs_rms.count}}  # fmt: skip
        if preferences:  # the preference database is already on disk, next to it; counts: who trained on which pair
            checkpoint.update(reward_ensemble=reward_ensemble.state_dict(), bootstrap_counts=db.counts)
        torch.save(checkpoint, model_path)
        print(f"model saved to {model_path}")

    minutes = (time.time() - start_time) / 60
    summary = f"done: {global_step} steps in {minutes:.0f} min"
    if preferences:
        summary += f"; {len(db)} labels of the budget's {args.num_labels} ({num_asked} asked), in {db_path}"
    if args.eval_episodes > 0:
        summary += f"; final deterministic policy {np.mean(eval_returns):.1f} over {args.eval_episodes} episodes"
    print(summary + (f"; model in {model_path}" if args.save_model else ""))
    if preferences and args.teacher == "human":
        teacher.close(f"The run has ended: {global_step} steps, {len(db)} labels of the budget's {args.num_labels}")
    envs.close()
    writer.close()
