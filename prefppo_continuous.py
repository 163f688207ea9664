# PPO on MuJoCo with a reward learned from preferences: Christiano et al., "Deep reinforcement learning from human
# preferences", NeurIPS 2017 (arXiv:1706.03741). PPO follows CleanRL's ppo_continuous_action.py; the optional
# machinery (human teacher, B-Pref teachers, datasets, checkpoints) lives in prefrl_utils/.
import functools
import math
import os
import random
import time
from collections import deque, namedtuple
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

from prefrl_utils import fail
from prefrl_utils.checkpoint import episodes_in_progress, resume_episodes, run_folder, save_checkpoint
from prefrl_utils.checks import FLAG_RANGES, check_args, check_env, check_ranges
from prefrl_utils.options import OptionalArgs, uses_bpref
from prefrl_utils.preference_db import mujoco_preference_store


@dataclass
class Args(OptionalArgs):  # the optional features' flags (--resume, --teacher-beta, ...): prefrl_utils/options.py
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
    bootstrap_truncation: bool = True
    """a time limit is not an end: PPO bootstraps from the value of the state it cut off (off: CleanRL's PPO)"""
    fixed_horizon: bool | None = None
    """App. A's fixed horizon, termination hidden (None: when learning Ant's reward; False: episodes end, absorbing)"""

    # Preference learning arguments (Sec. 2.2 and App. A.1 of the paper)
    reward_source: Literal["pref", "env"] = "pref"
    """`pref`: PPO on the reward learned from preferences; `env`: plain PPO on the env's true reward (the baseline)"""
    num_labels: int = 1400
    """the label budget: preference queries answered over the whole run"""
    segment_length: int | None = None
    """steps per query segment; default 1.5 s of the task, from rl-teacher's per-env table"""
    ensemble_size: int = 3
    """reward predictors in the ensemble, each fitted to its own bootstrap resample (1 turns the ensemble off)"""
    reward_dropout: float = 0.0
    """dropout probability in the reward predictors; the paper uses dropout "in some domains" (Sec. 2.2.3): Atari"""
    reward_l2: float = 1e-3
    """initial L2 coefficient, adapted within L2_RANGE times it to keep val loss in [1.1, 1.5] x train loss (0: off)"""
    label_noise: float = 0.1
    """assumed chance that the teacher answers uniformly at random: P' = (1 - noise) P + noise / 2 (0 turns it off)"""
    query_selection: Literal["disagreement", "random", "diverse"] = "disagreement"
    """`disagreement`: the pairs the ensemble disputes most; `random`: any; `diverse`: disputed and spread (k-center)"""
    candidate_multiplier: int = 10
    """candidate pairs sampled per query asked, for the disagreement and diverse pickers"""
    initial_label_fraction: float = 0.25
    """share of the budget labelled on rollouts of the randomly initialised policy, before RL starts"""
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
    teacher: Literal["oracle", "stoc", "mistake", "skip", "equal", "myopic", "human"] = "oracle"
    """the paper's oracle (the higher true return wins), a B-Pref preset (prefrl_utils/teachers), or you, on a page"""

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


# Segment lengths (steps) of the 1.5 s clips of rl-teacher (github.com/nottombrown/rl-teacher), its rl_teacher/envs.py.
SEGMENT_LENGTH = dict(Hopper=60, Walker2d=45, HalfCheetah=30, Swimmer=60, Ant=30)
SEGMENT_LENGTH |= dict.fromkeys(["Reacher", "InvertedPendulum", "InvertedDoublePendulum"], 15)
# The tasks whose reward is learned in the paper's fixed-horizon episodes (App. A) unless --fixed-horizon says. An
# episode's end is an absorbing state worth 0 (SegmentPool.add), so where living pays less, ending is what r̂ teaches.
# A random Ant earns about -1.1 a step, and its episodes end in a bounce, the torso above healthy_z_range (38 of 40):
# PrefPPO learned to bounce on purpose (1400 labels: 77, against PPO's 535; hidden, 775). Hopper and Walker2d end
# when they tilt past their angle range (40 of 40 each), and with a fixed horizon a fallen Hopper lies on the ground
# for most of its 1000 steps (PrefPPO 38-49, PPO 572 against 2853; NOTEBOOK). HalfCheetah, Swimmer, Reacher never end.
FIXED_HORIZON_TASKS = ("Ant",)


def fill_in_runtime_args(args: Args) -> None:
    """CleanRL's fields computed in runtime, the task's segment length and whether its episodes have a fixed horizon."""
    dt = check_env(args.env_id)
    task = args.env_id.split("-")[0]
    args.batch_size = int(args.num_envs * args.num_steps)
    args.minibatch_size = int(args.batch_size // args.num_minibatches)
    args.num_iterations = args.total_timesteps // args.batch_size
    if args.fixed_horizon is None:  # PPO on the true reward keeps the standard env's ends: the published baseline
        args.fixed_horizon = args.reward_source == "pref" and task in FIXED_HORIZON_TASKS
    if args.reward_source == "pref":
        if args.segment_length is None:
            args.segment_length = SEGMENT_LENGTH.get(task, min(60, round(1.5 / dt)))
        # enough random-policy steps that the initial labels' segments need not overlap: two segments per label
        initial_steps = 2 * args.segment_length * math.ceil(args.initial_label_fraction * args.num_labels)
        args.pool_rollouts = max(1, math.ceil(initial_steps / args.batch_size))
        args.num_random_iterations = 0 if args.offline_dataset else args.pool_rollouts  # a dataset replaces them


# Environment and the oracle's reward
# The oracle judges by the standard env's reward, control costs included (a rater sees a limb thrash); for the
# pendulums, rl-teacher's terms for what a rater sees of a balancing pole (its rl_teacher/envs.py).
TEACHER_REWARD = {
    "InvertedPendulum": lambda sim: -(sim.data.qpos[1] ** 2),  # the pole's tilt, on steps the env pays 1 each
    "InvertedDoublePendulum": lambda sim: 10 * (sim.data.site_xpos[0, 2] - 1),  # the tip's height above the end's
}


class OracleReward(gym.Wrapper):
    """With `oracle_reward`, pays the reward the oracle judges by: the env's, less an unhealthy state's healthy bonus
    (falling is worse than the absorbing state's 0), plus what a rater sees of a pendulum. Each episode reports the
    standard env's return up to where it ends (a fixed horizon runs past it), for comparison with published PPO
    numbers, and the return the learner was paid."""

    def __init__(self, env: gym.Env, oracle_reward: bool):
        super().__init__(env)
        self.oracle_reward = oracle_reward
        self.visible_terms = TEACHER_REWARD.get(env.spec.name, lambda sim: 0.0)
        # the bonus of the envs that end when unhealthy (Hopper, Walker2d, Ant); the pendulums' reward includes theirs
        self.healthy_reward = env.unwrapped._healthy_reward if hasattr(env.unwrapped, "is_healthy") else 0.0

    def reset(self, **kwargs):
        self.standard_return, self.standard_length, self.training_return = 0.0, 0, 0.0
        self.standard_done = False
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        healthy = getattr(self.env.unwrapped, "is_healthy", True)  # known with terminate_when_unhealthy=False too
        if not self.standard_done:
            self.standard_return += float(reward)
            self.standard_length += 1
            self.standard_done = terminated or not healthy
        if self.oracle_reward:
            reward = float(reward) + self.visible_terms(self.env.unwrapped) - (0.0 if healthy else self.healthy_reward)
        self.training_return += float(reward)
        if terminated or truncated:
            info["standard_return"] = self.standard_return
            info["standard_length"] = self.standard_length
            info["training_return"] = self.training_return
        return obs, reward, terminated, truncated, info


def make_unending(env_id: str, **kwargs) -> gym.Env:
    """The env, kept running when unhealthy where it has that switch."""
    try:
        return gym.make(env_id, terminate_when_unhealthy=False, **kwargs)
    except TypeError:  # HalfCheetah, Swimmer, ...: nothing to switch off, FixedHorizon hides the rest
        return gym.make(env_id, **kwargs)


class FixedHorizon(gym.Wrapper):
    """Hides termination from the learner (App. A): every episode runs to the time limit."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, False, truncated, info


def make_env(env_id, idx, capture_video, run_name, fixed_horizon, oracle_reward=False):
    def thunk():
        render = dict(render_mode="rgb_array") if capture_video and idx == 0 else {}
        env = make_unending(env_id, **render) if fixed_horizon else gym.make(env_id, **render)
        env = OracleReward(env, oracle_reward or fixed_horizon)  # the fixed horizon pays the oracle's reward
        if fixed_horizon:
            env = FixedHorizon(env)
        if render:
            from prefrl_utils.render import track_agent  # a camera that follows the agent

            env = gym.wrappers.RecordVideo(track_agent(env), f"videos/{run_name}")
        return gym.wrappers.ClipAction(env)

    return thunk


# Reward ensemble (Sec. 2.2.3, App. A.1)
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
        k, d = ensemble_size, obs_dim + 2 * act_dim
        self.net = nn.Sequential(
            EnsembleLinear(k, d, 64),
            nn.LeakyReLU(0.01),
            nn.Dropout(dropout),
            EnsembleLinear(k, 64, 64),
            nn.LeakyReLU(0.01),
            nn.Dropout(dropout),
            EnsembleLinear(k, 64, 1),
        )
        for name, size in [("input", d), ("member", k), ("reward", ())]:  # normalisations, of inputs and outputs
            self.register_buffer(f"{name}_mean", torch.zeros(size))
            self.register_buffer(f"{name}_std", torch.ones(size))

    @torch.no_grad()
    def fit_input_scale(self, obs, actions):
        """Standardises each input dimension on the given steps, once (raw scales differ up to 100x, while Adam and L2
        treat every weight alike); fixed after, so that a stored segment means the same for the whole run."""
        steps = self.inputs(obs, actions).flatten(0, -2)
        steps = steps[~steps.isnan().any(-1)]
        std = steps.std(0)
        self.input_mean, self.input_std = steps.mean(0), torch.where(std > 1e-6, std, 1.0)

    @staticmethod
    def inputs(obs, actions):
        """(o, a, a²): from (o, a) alone the net learns no control cost, and the policy saturates its actions
        (benchmark/NOTEBOOK.md, Ant)."""
        return torch.cat([obs, actions, actions.square()], -1)

    def member_rewards(self, obs, actions):
        """Per-step reward of every member: (..., D) -> (K, ...). A NaN observation is a step in the absorbing state
        after the episode ended, which earns 0 (as the env's reward does): this pins the learned reward's offset."""
        alive = ~obs.isnan().any(-1)
        x = (self.inputs(obs, actions) - self.input_mean) / self.input_std
        rewards = x.new_zeros(len(self.member_mean), *x.shape[:-1])
        rewards[:, alive] = self.net(x[alive]).squeeze(-1)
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
        """Sets every member, and their mean, to mean 0 and std 1 on the given steps; returns their reward. Without
        `center`, only to a root mean square of 1: once ended segments have fixed the reward of living against the
        absorbing state's 0, a shift would change whether ending the episode pays."""
        self.eval()

        def scale(x, dim=-1):
            return (x.std(dim) if center else x.pow(2).mean(dim).sqrt()).clamp_min(1e-8)

        members = self.member_rewards(obs, actions).flatten(1)
        self.member_mean, self.member_std = members.mean(1) * center, scale(members)
        self.reward_mean.zero_()
        self.reward_std.fill_(1.0)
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


# How far from --reward-l2 adaptive L2 may go: 1000x flattened Reacher's reward (benchmark/NOTEBOOK.md)
L2_RANGE = (0.1, 10.0)


def adapt_l2(l2_coef, train_loss, val_loss, factor=1.1, bounds=(0.0, math.inf)):
    """Raises L2 where validation loss exceeds 1.5x training loss, lowers it below 1.1x (App. A), within `bounds`
    (unbounded, it flattened some members for good: benchmark/NOTEBOOK.md)."""
    ratio = val_loss / train_loss
    adapted = torch.where(ratio > 1.5, l2_coef * factor, torch.where(ratio < 1.1, l2_coef / factor, l2_coef))
    return adapted.clamp(*bounds)


class Preferences:
    """The labelled pairs D (Sec. 2.2.1), as loaded from the preference database: segments, mu = P(first preferred),
    true returns (diagnostics), an anchor's known return (NaN if unknown), and per member a Poisson(1) bootstrap
    count; a count of 0 (chance 1/e) holds the pair out for that member's validation (Sec. 2.2.3)."""

    def __init__(self, segment_length, obs_dim, act_dim, ensemble_size):
        self.obs = torch.zeros(0, 2, segment_length, obs_dim)
        self.actions = torch.zeros(0, 2, segment_length, act_dim)
        self.mu, self.true_returns, self.anchor_returns = torch.zeros(0), torch.zeros(0, 2), torch.zeros(0, 2)
        self.counts = torch.zeros(0, ensemble_size)

    def __len__(self):
        return len(self.mu)

    def add(self, obs, actions, mu, true_returns, anchor_returns=None):
        anchor_returns = torch.full_like(true_returns, math.nan) if anchor_returns is None else anchor_returns
        self.obs, self.actions = torch.cat([self.obs, obs]), torch.cat([self.actions, actions])
        self.true_returns = torch.cat([self.true_returns, true_returns])
        self.anchor_returns = torch.cat([self.anchor_returns, anchor_returns])
        self.mu = torch.cat([self.mu, mu])
        self.counts = torch.cat([self.counts, torch.poisson(torch.ones(len(mu), self.counts.shape[1]))])
        self.counts[-1, self.counts.sum(0) == 0] = 1  # every member needs at least one training pair


def train_reward_ensemble(
    ensemble, optimizer, D, l2_coef, num_updates, batch_size, label_noise, device, l2_bounds=None, target_loss=None
):
    """Minibatches shared by all members, each weighting a pair by its bootstrap count, so the pairs it holds out give
    its validation loss and accuracy; then L2 adapts (App. A). An anchor's known return stands in for its predicted
    one; `target_loss` replaces the comparisons (prefrl_utils.targets). Returns L2 and train, val loss, val accuracy."""
    l2_bounds = l2_bounds or (0.0, math.inf)
    ensemble.train()
    names = ("loss", "weight", "val_loss", "val_weight", "val_correct", "val_decided")
    totals = {name: torch.zeros(len(l2_coef), device=device) for name in names}  # over the round, per member
    for _ in range(num_updates):
        idx = torch.randint(len(D), (batch_size,))
        mu, counts = D.mu[idx].to(device), D.counts[idx].T.to(device)
        returns = ensemble.segment_returns(D.obs[idx].to(device), D.actions[idx].to(device))  # (K, B, 2)
        anchors = D.anchor_returns[idx].to(device)
        returns = torch.where(anchors.isnan(), returns, anchors)
        if target_loss is None:
            loss = preference_loss(returns, mu, label_noise)  # (K, B)
        else:
            loss = target_loss(returns, D.true_returns[idx].to(device))
        train_loss = (loss * counts).sum(1) / counts.sum(1).clamp_min(1)
        optimizer.zero_grad()
        (train_loss + l2_coef * ensemble.l2_penalty()).sum().backward()
        optimizer.step()
        with torch.no_grad():
            held_out, decided = (counts == 0).float(), (mu != 0.5).float()
            correct = ((returns[..., 0] > returns[..., 1]).float() == mu).float()
            batch = dict(loss=loss * counts, weight=counts, val_loss=loss * held_out, val_weight=held_out)
            batch.update(val_correct=correct * held_out * decided, val_decided=held_out * decided)
            for name, value in batch.items():
                totals[name] += value.sum(1)
    train_loss = totals["loss"] / totals["weight"].clamp_min(1)
    # NaN for a member that held no pair out yet (as Atari's weighted_mean): a 0 would pull the logged mean down
    val_loss = totals["val_loss"] / totals["val_weight"]
    val_accuracy = totals["val_correct"] / totals["val_decided"]
    # App. A's x1.1 per epoch's worth of pairs: a full step after a few minibatches random-walked L2
    factor = 1.1 ** min(1.0, num_updates * batch_size / len(D))
    l2_coef = torch.where(totals["val_weight"] > 0, adapt_l2(l2_coef, train_loss, val_loss, factor, l2_bounds), l2_coef)
    return l2_coef, train_loss, val_loss, val_accuracy


def learned_rewards(reward_ensemble, D, obs, actions):
    """r̂ for PPO on a rollout, (T, E). Until D holds an ended segment, which fixes the offset against the absorbing
    state's 0, r̂ is centred and scaled on the rollout (Sec. 2.2.3); after, only scaled, on the labelled segments: a
    rollout's own std collapses when the policy repeats itself, which would blow up the reward of living."""
    if not D.obs.isnan().any():
        return reward_ensemble.fit_normalization(obs, actions, center=True)
    reference = torch.arange(0, len(D), max(1, len(D) // 256))  # 256 pairs spread over D's history
    seg_obs, seg_actions = D.obs[reference].to(obs.device), D.actions[reference].to(obs.device)
    alive = ~seg_obs.isnan().any(-1)
    reward_ensemble.fit_normalization(seg_obs[alive], seg_actions[alive], center=False)
    return reward_ensemble(obs, actions)


# Segment pool and disagreement picker (Sec. 2.2.4)
Segments = namedtuple("Segments", ["obs", "actions", "rewards", "states"])  # each (n, ..., L, ...)
Rollout = namedtuple("Rollout", ["raw_obs", "actions", "rewards", "states", "start_step", "start_env", "length"])


class SegmentPool:
    """The latest rollouts, raw, from which candidate segments are cut. A segment never spans a time limit; one that
    reaches a termination goes on in the absorbing state (NaN observations and actions, reward 0), so that a clip
    that falls is compared with one that does not. Simulator states are kept for a human's clips only."""

    def __init__(self, num_rollouts: int, segment_length: int):
        self.rollouts = deque(maxlen=num_rollouts)
        self.segment_length = segment_length

    def add(self, raw_obs, actions, rewards, sim_states, episode_ends, terminations=None):
        L = self.segment_length
        terminations = torch.zeros_like(episode_ends) if terminations is None else terminations
        # each (start step, env)'s next L steps, and the first of them on which an episode ends
        ends_within = episode_ends.bool().unfold(0, L, 1)
        first_end = ends_within.int().argmax(-1)  # the first end's offset in the segment (0 if none)
        ends_early = ends_within.any(-1) & (first_end < L - 1)
        fell = terminations.bool().unfold(0, L, 1).gather(-1, first_end.unsqueeze(-1)).squeeze(-1)
        # a segment may end in a termination, which the absorbing state continues, but not in a time limit
        start_step, start_env = (~ends_early | fell).nonzero().unbind(-1)
        length = torch.where(ends_early, first_end + 1, L)[start_step, start_env]  # steps before the absorbing state
        # copies: on the CPU, .cpu() would keep the rollout buffers themselves, which every rollout overwrites
        steps = (x.to("cpu", copy=True) for x in (raw_obs, actions, rewards, sim_states, start_step, start_env, length))
        self.rollouts.append(Rollout(*steps))

    def steps(self):
        """Every step of the pool: raw obs (n, D) and executed actions (n, A)."""
        raw_obs = torch.cat([r.raw_obs.flatten(0, 1) for r in self.rollouts])
        return raw_obs, torch.cat([r.actions.flatten(0, 1) for r in self.rollouts])

    def step_rewards(self):
        """Every step's true reward (n,), in the order of `steps`: B-Pref's teachers scale their thresholds with it."""
        return torch.cat([r.rewards.flatten() for r in self.rollouts])

    def num_segments(self) -> int:
        return sum(len(r.length) for r in self.rollouts)

    def cut(self, index) -> Segments:
        """The pool's valid segments of the given indices: obs (n, L, D), actions (n, L, A), true rewards (n, L)."""

        def starts(name):  # (n, 1)
            return torch.cat([getattr(r, name) for r in self.rollouts])[index, None]

        def steps(name):  # (n, L, ...)
            return torch.stack([getattr(r, name) for r in self.rollouts])[rollout, step, env]

        rollout = torch.cat([torch.full_like(r.length, i) for i, r in enumerate(self.rollouts)])[index, None]
        start, env, length = starts("start_step"), starts("start_env"), starts("length")
        offsets = torch.arange(self.segment_length)
        step = start + offsets.minimum(length - 1)  # the absorbing state repeats the last step's simulator state
        ended = offsets >= length
        return Segments(
            obs=steps("raw_obs").masked_fill(ended.unsqueeze(-1), math.nan),
            actions=steps("actions").masked_fill(ended.unsqueeze(-1), math.nan),
            rewards=steps("rewards").masked_fill(ended, 0),
            states=steps("states"),
        )

    def sample_pairs(self, num_pairs: int) -> Segments:
        """Pairs of two different segments (one twice would be a query that says nothing): obs (n, 2, L, D), actions
        (n, 2, L, A), true rewards (n, 2, L), states (n, 2, L, S)."""
        num_segments = self.num_segments()
        first = torch.randint(num_segments, (num_pairs,))
        second = (first + torch.randint(1, max(2, num_segments), (num_pairs,))) % num_segments  # any of the others
        segments = self.cut(torch.stack([first, second], 1).flatten())
        return Segments(*(x.view(num_pairs, 2, *x.shape[1:]) for x in segments))


def pick_queries(ensemble, seg_obs, seg_actions, num_queries, query_selection, diverse_multiplier=1, asked_obs=None):
    """Indices of the candidate pairs whose predicted P[first preferred] varies most across the ensemble (Sec. 2.2.4),
    or the first ones (`random`: the candidates are drawn at random), or a disputed batch spread out (`diverse`)."""
    if query_selection == "random":
        return torch.arange(num_queries)
    ensemble.eval()
    with torch.no_grad():
        returns = ensemble.segment_returns(seg_obs, seg_actions)
        variance = torch.sigmoid(returns[..., 0] - returns[..., 1]).var(0, unbiased=False)
    if query_selection == "diverse":
        from prefrl_utils.diverse import pick_diverse

        return pick_diverse(variance, seg_obs, num_queries, diverse_multiplier, asked_obs)
    return variance.topk(num_queries).indices.cpu()


# Label schedule (App. A.1)
def labels_wanted(rl_step: int, rl_total_steps: int, num_labels: int, initial_fraction: float, horizon: float) -> int:
    """Labels the schedule wants by RL step T: the initial share at T = 0, then a rate proportional to
    horizon / (T + horizon) (App. A.1), integrated and rescaled so that the whole budget is spent at the end."""
    initial = math.ceil(initial_fraction * num_labels)
    spent = math.log1p(rl_step / horizon) / math.log1p(rl_total_steps / horizon)
    return min(num_labels, initial + math.floor((num_labels - initial) * min(1.0, spent) + 1e-9))


# Oracle teacher (Sec. 3.1)
def oracle_label(true_returns):
    """The paper's synthetic teacher: the segment of higher true return wins, equal returns give 0.5; (n, 2) -> (n,)."""
    return (torch.sign(true_returns[:, 0] - true_returns[:, 1]) + 1) / 2


def oracle_teacher(queries: Segments, pool: SegmentPool):
    """The oracle's labels of the picked pairs, by their true returns, and which pairs were answered (all); B-Pref's
    teachers (prefrl_utils.teachers) and the human's page (prefrl_utils.human_teacher) are called the same way."""
    return oracle_label(queries.rewards.sum(-1)), torch.ones(len(queries.rewards), dtype=torch.bool)


# PPO (CleanRL's ppo_continuous_action.py)
def normalize_obs(raw_obs: np.ndarray, obs_rms: RunningMeanStd) -> np.ndarray:
    """CleanRL's NormalizeObservation and clip, outside the env: the reward model gets the raw observations."""
    return np.clip((raw_obs - obs_rms.mean) / np.sqrt(obs_rms.var + 1e-8), -10, 10)


def scale_rewards(rewards, terminations, return_rms: RunningMeanStd, discounted_return: np.ndarray, gamma: float):
    """CleanRL's NormalizeReward and clip, outside the env, on a rollout's rewards (T, E), so that both reward sources
    meet the same PPO with its tuned defaults; returns them scaled, and the discounted return carried on."""
    step_rewards, step_terminations = rewards.cpu().numpy(), terminations.cpu().numpy()
    scaled_rewards = np.zeros_like(step_rewards)
    for step in range(len(step_rewards)):
        discounted_return = discounted_return * gamma * (1 - step_terminations[step]) + step_rewards[step]
        return_rms.update(discounted_return)
        scaled_rewards[step] = np.clip(step_rewards[step] / np.sqrt(return_rms.var + 1e-8), -10, 10)
    return torch.tensor(scaled_rewards, device=rewards.device), discounted_return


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
            layer_init(nn.Linear(obs_dim, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, 1), std=1.0),
        )
        self.actor_mean = nn.Sequential(
            layer_init(nn.Linear(obs_dim, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, 64)),
            nn.Tanh(),
            layer_init(nn.Linear(64, act_dim), std=0.01),
        )
        self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))

    def get_value(self, x):
        return self.critic(x)

    def get_action_and_value(self, x, action=None):
        action_mean = self.actor_mean(x)
        action_logstd = self.actor_logstd.expand_as(action_mean)
        action_std = torch.exp(action_logstd)
        probs = Normal(action_mean, action_std)
        if action is None:
            action = probs.sample()
        return action, probs.log_prob(action).sum(1), probs.entropy().sum(1), self.critic(x)


@torch.no_grad()
def truncation_values(agent, infos, terminated, truncated, obs_rms, device):
    """Per env, V of the final state of an episode that a time limit cut off, and 0 for the others: the state was not
    an end, so its value is still to come (Pardo et al. 2018, "Time Limits in Reinforcement Learning"; SB3's PPO)."""
    values = torch.zeros(len(truncated), device=device)
    cut_off = np.flatnonzero(truncated & ~terminated)
    if len(cut_off):
        final_obs = normalize_obs(np.stack(infos["final_obs"][cut_off]), obs_rms)
        final_obs = torch.tensor(final_obs, dtype=torch.float32, device=device)
        values[cut_off] = agent.get_value(final_obs).flatten()
    return values


if __name__ == "__main__":
    args = tyro.cli(Args)
    if args.resume:
        from prefrl_utils.checkpoint import load_checkpoint, restore

        checkpoint = load_checkpoint(args, Args)
        args = checkpoint["args"]
    if args.capture_video or args.teacher == "human":
        os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering; read when mujoco is first imported
    check_ranges(args, FLAG_RANGES)
    fill_in_runtime_args(args)
    check_args(args)
    if args.offline_dataset or args.save_dataset:
        from prefrl_utils import offline
    dataset = offline.load_dataset(args.offline_dataset, args.env_id) if args.offline_dataset else None
    run_dir = run_folder(args)  # runs/<run_name>: TensorBoard logs, labels, checkpoint
    run_name = os.path.basename(run_dir)
    if args.track:
        import wandb

        wandb.init(
            project=args.wandb_project_name,
            entity=args.wandb_entity,
            sync_tensorboard=True,
            config=vars(args),
            name=run_name,
            monitor_gym=True,
            save_code=True,
        )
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

    # env setup: learning the reward, the env pays the oracle's reward, which only the teacher sees. SAME_STEP autoreset
    # keeps every stored step a real transition (gymnasium 1.x defaults to NEXT_STEP).
    learn_reward = args.reward_source == "pref"  # PPO on r̂; else on the env's reward
    envs = gym.vector.SyncVectorEnv(
        [
            make_env(args.env_id, i, args.capture_video, run_name, args.fixed_horizon, learn_reward)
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
    num_asked = 0  # queries put to the teacher (skipped ones count, as in B-Pref)
    human = None  # the labeling page of --teacher human
    if learn_reward:
        reward_ensemble = RewardEnsemble(obs_dim, act_dim, args.ensemble_size, args.reward_dropout).to(device)
        reward_optimizer = optim.Adam(reward_ensemble.parameters(), lr=args.reward_learning_rate)
        l2_coef = torch.full((args.ensemble_size,), args.reward_l2, device=device)
        train_loss = val_loss = val_accuracy = torch.full((args.ensemble_size,), math.nan)
        fitting = dict(batch_size=args.reward_batch_size, label_noise=args.label_noise, device=device)
        fitting["l2_bounds"] = tuple(f * args.reward_l2 for f in L2_RANGE)
        if args.reward_loss == "regression":
            from prefrl_utils.targets import regression_loss

            fitting["target_loss"] = regression_loss
        fit_reward = functools.partial(train_reward_ensemble, reward_ensemble, reward_optimizer, **fitting)
        L, db_path = args.segment_length, f"{run_dir}/preferences.sqlite"
        # every label on disk before it counts: a killed run keeps them all; a resumed run has --preferences' already
        store = mujoco_preference_store(db_path, L, obs_dim, act_dim, None if args.resume else args.preferences)
        D = Preferences(L, obs_dim, act_dim, args.ensemble_size)
        try:
            num_asked = store.sync(D)
        except ValueError as e:
            fail(f"{args.resume or args.preferences} holds damaged labels: {e}")
        pool = SegmentPool(args.pool_rollouts, L)
        initial_pool = pool  # where the initial labels are asked: the random policy's rollouts, or a dataset's
        if dataset is not None:
            initial_pool = offline.initial_pool(dataset, L, args.anchor_fraction, SegmentPool)
        label_queries = oracle_teacher
        if args.teacher != "oracle" or uses_bpref(args):  # B-Pref's simulated teachers, or a human's page
            from prefrl_utils import human_teacher, teachers

            label_queries, human = teachers.chosen_teacher(args, store, clips=lambda queries: queries.states)

    # ALGO Logic: Storage setup
    obs = torch.zeros((args.num_steps, args.num_envs, obs_dim)).to(device)
    raw_obs = torch.zeros((args.num_steps, args.num_envs, obs_dim)).to(device)  # what the reward model sees
    actions = torch.zeros((args.num_steps, args.num_envs, act_dim)).to(device)
    logprobs = torch.zeros((args.num_steps, args.num_envs)).to(device)
    rewards = torch.zeros((args.num_steps, args.num_envs)).to(device)  # the env's; learning the reward, the oracle's
    dones = torch.zeros((args.num_steps, args.num_envs)).to(device)
    values = torch.zeros((args.num_steps, args.num_envs)).to(device)
    terminations = torch.zeros((args.num_steps, args.num_envs)).to(device)
    episode_ends = torch.zeros((args.num_steps, args.num_envs)).to(device)
    cut_off_values = torch.zeros((args.num_steps, args.num_envs)).to(device)  # V where a time limit cut an episode
    state_dim = envs.call("state_vector")[0].shape[0] if human is not None else 0
    sim_states = torch.zeros((args.num_steps, args.num_envs, state_dim))  # what a human's clips are drawn from
    discounted_return, learned_return = np.zeros(args.num_envs), np.zeros(args.num_envs)
    recorder = offline.Recorder(args.save_dataset) if args.save_dataset else None

    def run_state():
        """What a checkpoint saves and --resume restores, besides the iteration and the episodes in progress."""
        state = dict(agent=agent, optimizer=optimizer, global_step=global_step, num_asked=num_asked)
        state.update(obs_rms=obs_rms, return_rms=return_rms, discounted=discounted_return, learned=learned_return)
        if learn_reward:  # the bootstrap counts too: redrawn, a member would validate on pairs it trained on
            state.update(reward_ensemble=reward_ensemble, reward_optimizer=reward_optimizer)
            state.update(l2_coef=l2_coef, bootstrap_counts=D.counts, pool=[r._asdict() for r in pool.rollouts])
        return state

    # TRY NOT TO MODIFY: start the game
    global_step, start_iteration = 0, 0
    if args.resume:
        restore(checkpoint, **run_state())  # the networks, optimizers and tensors, in place
        start_iteration, global_step = checkpoint["iteration"], checkpoint["global_step"]
        obs_rms, return_rms = checkpoint["obs_rms"], checkpoint["return_rms"]
        discounted_return, num_asked = checkpoint["discounted"], max(checkpoint.get("num_asked", 0), num_asked)
        learned_return = checkpoint.get("learned", learned_return)
        if learn_reward:
            pool.rollouts.extend(Rollout(**rollout) for rollout in checkpoint.get("pool", []))
        print(f"resumed {run_dir} at global_step={global_step}" + (f" with {len(D)} labels" if learn_reward else ""))
    start_time, start_step = time.time(), global_step
    next_raw_obs, _ = envs.reset(seed=args.seed + start_iteration)
    envs.action_space.seed(args.seed + start_iteration)
    next_done = torch.zeros(args.num_envs).to(device)
    if args.resume and checkpoint.get("episodes"):  # a checkpoint before 2026-12-25 starts new episodes, new numbers
        next_raw_obs, next_done = resume_episodes(envs, checkpoint["episodes"], next_raw_obs, next_done)
    rl_total_steps = (args.num_iterations - args.num_random_iterations) * args.batch_size

    def schedule(rl_step: int) -> int:
        """The labels the schedule wants by RL step `rl_step` (App. A.1)."""
        horizon = args.label_schedule_horizon
        return labels_wanted(rl_step, rl_total_steps, args.num_labels, args.initial_label_fraction, horizon)

    initial = wanted = schedule(0)  # the labels asked before RL; those the schedule wants by now

    def save_progress(iteration: int):
        """What --resume needs, as it is after `iteration` (the labels are on disk already)."""
        episodes = episodes_in_progress(envs, next_raw_obs, next_done)  # the run goes on as it would have
        save_checkpoint(
            f"{run_dir}/checkpoint.pt", args=vars(args), iteration=iteration, episodes=episodes, **run_state()
        )

    def rollout(policy_learns: bool):
        """CleanRL's rollout; returns the actions the env executed. The random policy's states stay out of the
        policy's input statistics (narrow and falling, they would outweigh RL's long after), and its many short
        episodes out of the console."""
        global next_raw_obs, next_done, global_step
        for step in range(0, args.num_steps):
            global_step += args.num_envs
            if policy_learns:
                obs_rms.update(next_raw_obs)
            next_obs = torch.tensor(normalize_obs(next_raw_obs, obs_rms), dtype=torch.float32, device=device)
            obs[step] = next_obs
            raw_obs[step] = torch.tensor(next_raw_obs, device=device)
            dones[step] = next_done
            if state_dim:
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
            rewards[step] = torch.tensor(reward, device=device)
            terminations[step] = torch.tensor(terminated, dtype=torch.float32, device=device)
            episode_ends[step] = next_done  # what dones[step + 1] will hold, kept with this rollout for its pool
            if args.bootstrap_truncation:
                cut_off_values[step] = truncation_values(agent, infos, terminated, truncated, obs_rms, device)
            final_info = infos.get("final_info", {})
            for i in np.flatnonzero(final_info.get("_standard_return", [])):
                if policy_learns:
                    print(f"global_step={global_step}, episodic_return={final_info['standard_return'][i]:.1f}")
                writer.add_scalar("charts/episodic_return", final_info["standard_return"][i], global_step)
                writer.add_scalar("charts/episodic_length", final_info["standard_length"][i], global_step)
                writer.add_scalar("charts/training_return", final_info["training_return"][i], global_step)
        executed_actions = torch.max(torch.min(actions, action_high), action_low)
        if recorder is not None:
            recorder.add(raw_obs, executed_actions, rewards, episode_ends)
        return executed_actions

    def ask_labels(wanted: int, from_pool: SegmentPool) -> int:
        """Asks the teacher the queries the schedule wants by now, adds the answers to D ("can't tell" is dropped, Sec.
        2.2.1) and returns how many were asked. A human gets a few at a time and answers while RL goes on (Sec. 2.1)."""
        store.sync(D)  # the human's answers, which the page's thread committed since
        num_new = wanted - num_asked if human is None else human_teacher.num_new(human, wanted, store)
        if num_new <= 0:
            return 0
        # the pairs the ensemble disputes most, of --candidate-multiplier times as many drawn (Sec. 2.2.4)
        candidates = from_pool.sample_pairs(num_new * args.candidate_multiplier)
        seg_obs, seg_actions = candidates.obs.to(device), candidates.actions.to(device)
        picked = pick_queries(
            reward_ensemble, seg_obs, seg_actions, num_new, args.query_selection, args.diverse_multiplier, D.obs
        )
        queries = Segments(*(column[picked] for column in candidates))
        mu, answered = label_queries(queries, from_pool)
        if answered.any():
            labels = dict(obs=queries.obs[answered], actions=queries.actions[answered], mu=mu)
            labels["true_returns"] = queries.rewards[answered].sum(-1)
            if args.anchor_fraction and from_pool is initial_pool:  # an anchor's return, which the reward model is told
                labels["anchor_returns"] = offline.anchor_returns(labels["true_returns"])
            store.persist(args.teacher, **labels)  # on disk first, then in D
            store.sync(D)
        return num_new

    def log_reward_model(r_hat=None):
        """The labels and the last fit; with a rollout's r̂, its correlation with the oracle's reward, and the return
        under r̂ of each episode that ended."""
        global learned_return
        writer.add_scalar("reward/labels", len(D), global_step)
        writer.add_scalar("reward/queries", num_asked, global_step)
        losses = dict(train_loss=train_loss, val_loss=val_loss, val_accuracy=val_accuracy, l2_coef=l2_coef)
        for name, value in losses.items():
            writer.add_scalar(f"reward/{name}", value.nanmean().item(), global_step)
        if human is not None:
            human_teacher.update_status(human, len(D), wanted, val_accuracy.nanmean().item())
        if r_hat is None:
            return
        correlation = torch.corrcoef(torch.stack([r_hat.flatten(), rewards.flatten()]))[0, 1]
        writer.add_scalar("reward/true_reward_correlation", correlation.item(), global_step)
        for step_rewards, step_ends in zip(r_hat.cpu().numpy(), episode_ends.cpu().numpy(), strict=True):
            learned_return += step_rewards
            for i in np.flatnonzero(step_ends):
                writer.add_scalar("charts/learned_return", learned_return[i], global_step)
                learned_return[i] = 0.0

    # Random-policy phase (App. A.1): rollouts of the initial policy fill the pool the first labels are cut from
    for iteration in range(start_iteration + 1, args.num_random_iterations + 1):
        save_progress(iteration - 1)
        executed_actions = rollout(policy_learns=False)
        pool.add(raw_obs, executed_actions, rewards, sim_states, episode_ends, terminations)
        sps = int((global_step - start_step) / (time.time() - start_time))
        print(
            f"global_step={global_step}, random-policy phase: rollout {iteration} of {args.num_random_iterations}, "
            f"for the first {initial} labels, SPS={sps}"
        )

    # Initial labels (App. A.1): a quarter of the budget on the random policy's segments (or a dataset's), and epochs
    # over them before RL starts; RL waits for a human's answers. Not again in a run resumed after RL started
    if learn_reward and (not args.resume or start_iteration < args.num_random_iterations):
        reward_ensemble.fit_input_scale(*initial_pool.steps())
        num_asked += ask_labels(initial, initial_pool)
        if human is not None:
            num_asked += human_teacher.wait_for_labels(human, D, initial, lambda: ask_labels(initial, initial_pool))
        minibatches_per_epoch = math.ceil(len(D) / args.reward_batch_size)
        for _ in range(args.pretrain_epochs if len(D) else 0):  # a skipping teacher may have left D empty
            l2_coef, train_loss, val_loss, val_accuracy = fit_reward(D, l2_coef, minibatches_per_epoch)
        log_reward_model()
        print(
            f"reward pre-training: {args.pretrain_epochs} epochs over {len(D)} labels, held-out accuracy "
            f"{val_accuracy.nanmean().item():.3f}; RL starts: {rl_total_steps} steps of PPO on the learned reward, "
            f"{args.num_labels - len(D)} more labels asked over them",
            flush=True,
        )

    # RL: PPO on r̂, while the teacher is asked and r̂ refitted (three asynchronous processes in the paper, Sec. 2.1)
    for iteration in range(max(start_iteration, args.num_random_iterations) + 1, args.num_iterations + 1):
        rl_iteration = iteration - args.num_random_iterations
        save_progress(iteration - 1)
        # Annealing the rate if instructed to do so.
        if args.anneal_lr:
            frac = 1.0 - (rl_iteration - 1.0) / (args.num_iterations - args.num_random_iterations)
            lrnow = frac * args.learning_rate
            optimizer.param_groups[0]["lr"] = lrnow
        executed_actions = rollout(policy_learns=True)

        if learn_reward:
            pool.add(raw_obs, executed_actions, rewards, sim_states, episode_ends, terminations)
            # ask the queries the schedule wants by this RL step (App. A.1) and add the answers to D (Sec. 2.2.1)
            wanted = schedule(rl_iteration * args.batch_size)
            num_asked += ask_labels(wanted, pool)
            # fit the ensemble to D (Sec. 2.2.3): a few minibatches a rollout, where the paper fits it continuously
            if len(D):
                l2_coef, train_loss, val_loss, val_accuracy = fit_reward(D, l2_coef, args.reward_updates)
            # relabel the rollout with r̂: the members normalised, averaged, normalised again (Sec. 2.2.3)
            r_hat = learned_rewards(reward_ensemble, D, raw_obs, executed_actions)
            log_reward_model(r_hat)

        # Scale rewards by the running std of the discounted return, as CleanRL's NormalizeReward does
        paid = r_hat if learn_reward else rewards
        scaled_rewards, discounted_return = scale_rewards(paid, terminations, return_rms, discounted_return, args.gamma)
        # a time limit's step earns the discounted value of the state it cut off, as if the episode went on
        scaled_rewards = scaled_rewards + args.gamma * cut_off_values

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
                    v_loss_max = torch.max(v_loss_unclipped, v_loss_clipped)
                    v_loss = 0.5 * v_loss_max.mean()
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
        labels = f", labels={len(D)} (wanted now {wanted}, budget {args.num_labels}), " if learn_reward else ""
        labels += f"reward_val_accuracy={val_accuracy.nanmean().item():.3f}" if learn_reward else ""
        print(f"global_step={global_step}, SPS={sps}{labels}")
        writer.add_scalar("charts/SPS", sps, global_step)

    summary = f"done: {global_step} steps in {(time.time() - start_time) / 60:.0f} min"
    if learn_reward:
        summary += f"; {len(D)} labels of the budget's {args.num_labels} ({num_asked} asked), in {db_path}"
    if args.eval_episodes > 0:
        from prefrl_utils.evals import evaluate_agent

        eval_returns = evaluate_agent(agent, lambda raw_obs: normalize_obs(raw_obs, obs_rms), args, device, writer)
        summary += f"; final deterministic policy {np.mean(eval_returns):.1f} over {args.eval_episodes} episodes"
    if recorder is not None:
        recorder.save()
    if args.save_model:
        from prefrl_utils.checkpoint import save_model

        reward_model = dict(reward_ensemble=reward_ensemble, bootstrap_counts=D.counts) if learn_reward else {}
        summary += f"; model in {save_model(run_dir, args, agent, obs_rms, **reward_model)}"
    print(summary)
    if human is not None:
        human.close(f"The run has ended: {global_step} steps, {len(D)} labels of the budget's {args.num_labels}")
    envs.close()
    writer.close()
