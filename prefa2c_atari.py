# A2C on Atari with a reward learned from preferences: Christiano et al., "Deep reinforcement learning from human
# preferences", NeurIPS 2017 (arXiv:1706.03741), App. A.2. The policy is CleanRL's ppo_atari.py Agent (the Nature
# CNN), trained by synchronous A2C with OpenAI baselines' settings, as in the paper. Mirrors prefppo_continuous.py; the
# optional machinery (human teacher, B-Pref teachers, the diverse picker, checkpoints) lives in prefrl_utils/.
import copy
import math
import os
import random
import time
from collections import namedtuple
from dataclasses import dataclass
from functools import partial
from typing import Literal

import ale_py
import gymnasium as gym
import numpy as np
import torch
import tyro
from torch import nn, optim
from torch.distributions.categorical import Categorical
from torch.utils.tensorboard import SummaryWriter

from prefrl_utils import fail
from prefrl_utils.checkpoint import run_folder, save_checkpoint
from prefrl_utils.checks import ATARI_FLAG_RANGES, check_atari_args, check_atari_env, check_ranges
from prefrl_utils.options import AtariOptionalArgs, uses_bpref
from prefrl_utils.preference_db import PreferenceDB
from prefrl_utils.reward_trainer import RewardTrainerProcess, orphaned

gym.register_envs(ale_py)


@dataclass
class Args(AtariOptionalArgs):  # the optional features' flags (--resume, --teacher-beta, ...): prefrl_utils/options.py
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
    wandb_project_name: str = "prefa2c"
    """the wandb's project name"""
    wandb_entity: str | None = None
    """the entity (team) of wandb's project"""
    capture_video: bool = False
    """whether to capture videos of the agent's performance (check out `videos` folder)"""
    save_model: bool = False
    """whether to save the final policy and reward ensemble into `runs/{run_name}` (labels, checkpoints: always)"""

    # Algorithm specific arguments (App. A.2)
    env_id: str = "PongNoFrameskip-v4"
    """the id of the Atari game (ALE); one of the games of SCORE_ROWS, whose score area is blanked"""
    total_timesteps: int = 50000000
    """total agent steps (4 frames each), the random-policy phase of preference learning included (the paper: 50M)"""
    learning_rate: float = 7e-4
    """the learning rate of the optimizer"""
    num_envs: int = 16
    """the number of parallel game environments"""
    num_steps: int = 5
    """the number of steps to run in each environment per policy rollout (A2C's n)"""
    anneal_lr: bool = True
    """Toggle learning rate annealing for policy and value networks"""
    anneal_lr_timesteps: int = 80000000
    """RL step at which the linearly annealed learning rate reaches zero, or the end of the run if later (paper: 80M)"""
    gamma: float = 0.99
    """the discount factor gamma"""
    gae_lambda: float = 1.0
    """the lambda for the general advantage estimation; 1 gives A2C's n-step returns"""
    ent_coef: float = 0.01
    """coefficient of the entropy"""
    vf_coef: float = 0.5
    """coefficient of the value function (its loss is the mean squared error, as in baselines' A2C)"""
    max_grad_norm: float = 0.5
    """the maximum norm for the gradient clipping"""
    rmsprop_alpha: float = 0.99
    """the smoothing constant of RMSProp"""
    rmsprop_eps: float = 1e-5
    """added to RMSProp's root mean square, outside it as torch does (baselines' TF adds 1e-5 inside: `1e-5**0.5`)"""
    log_interval: int = 100
    """rollouts between two logs of the losses and the progress line"""

    # Preference learning arguments (Sec. 2.2 and App. A.2 of the paper)
    reward_source: Literal["pref", "env"] = "pref"
    """`pref`: A2C on the reward learned from preferences; `env`: plain A2C on the clipped game score (the baseline)"""
    num_labels: int = 3300
    """the label budget: preference queries answered over the whole run (the paper: 3.3k, 5.5k or 10k)"""
    segment_length: int = 25
    """steps per query segment (App. A.2: 25, 1.7 s at 15 fps)"""
    ensemble_size: int = 3
    """reward predictors in the ensemble, each fitted to its own bootstrap resample (1 turns the ensemble off)"""
    reward_dropout: float = 0.5
    """dropout probability after every conv layer of the reward predictors (App. A.2: 0.5)"""
    reward_l2: float = 1e-3
    """initial L2 coefficient, adapted within L2_RANGE times it to keep val loss in [1.1, 1.5] x train loss (0: off)"""
    label_noise: float = 0.1
    """assumed chance that the teacher answers uniformly at random: P' = (1 - noise) P + noise / 2 (0 turns it off)"""
    query_selection: Literal["disagreement", "random", "diverse"] = "disagreement"
    """`disagreement`: the pairs the ensemble disputes most; `random`: any; `diverse`: disputed and spread (k-center)"""
    candidate_multiplier: int = 10
    """candidate pairs sampled per query asked, for the disagreement and diverse pickers"""
    initial_labels: int = 500
    """labels asked on rollouts of the randomly initialised policy, before RL starts (App. A.2: 500)"""
    label_schedule_horizon: float = 5e6
    """T0 of the label rate, proportional to T0 / (T + T0) after T frames of RL, 4 a step (App. A.2: 5e6 frames)"""
    label_buffer_size: int = 3000
    """labels trained on, the latest (App. A.2: 3,000), 2 x 28 uint8 84x84 frames each: 1.1 GiB (all kept on disk)"""
    pretrain_epochs: int = 200
    """epochs over the initial labels before RL starts"""
    async_reward: bool = True
    """fit the reward model in a process of its own while A2C runs (Sec. 2.1); off: between rollouts (repeatable)"""
    reward_pairs_per_step: float = 0.1
    """without --async-reward: labelled pairs the reward model trains on per RL step (App. A.2: about 1 per 10)"""
    reward_publish_every: int = 8
    """minibatches the reward model fits between two versions of it that A2C takes up (renormalised on the pool)"""
    reward_batch_size: int = 16
    """labelled pairs per reward-model minibatch"""
    reward_learning_rate: float = 3e-4
    """Adam learning rate of the reward ensemble"""
    reward_std: float = 0.05
    """std of the learned reward given to A2C (App. A.2: 0.05, so that A2C's usual settings fit)"""
    reward_norm_steps: int = 256
    """pool steps, drawn independently, on which each version of the learned reward is normalised"""
    pool_size: int = 25000
    """steps kept to cut queries from (a frame, 7 bytes, 4 a member): 7,075 bytes with 3 members, 169 MiB for 25,000"""
    episode_end_penalty: float = 10000.0
    """points the oracle takes off a clip in which the game ends, in all games but Pong (App. A); > any clip's score"""
    teacher: Literal["oracle", "stoc", "mistake", "skip", "equal", "myopic", "human"] = "oracle"
    """the paper's oracle (the higher score wins), a B-Pref preset (prefrl_utils/teachers), or you, on a page"""

    # to be filled in runtime
    batch_size: int = 0
    """the batch size (computed in runtime)"""
    num_iterations: int = 0
    """the number of iterations (computed in runtime)"""
    num_random_iterations: int = 0
    """rollouts of the initial policy before RL starts (computed in runtime)"""


# Rows [start, stop) of the 84x84 frame that show the score (App. A.2), set to 0 in what the policy and the reward
# model see; also BeamRider's enemy counter (rows 12-15) and Enduro's dashboard (odometer, day, cars to pass).
# Measured on frames of random play: the rows whose pixels change when the score does, checked by eye (see tests).
# Whole rows go: Breakout's lives digit too, and Q*bert's head when he stands on the top cube (rows 4-5).
SCORE_ROWS = dict(pong=(0, 9), breakout=(0, 6), beam_rider=(0, 16), enduro=(64, 77), seaquest=(0, 7))
SCORE_ROWS |= dict(qbert=(0, 6), space_invaders=(0, 8))
FRAME_SIZE, FRAME_STACK, FRAME_SKIP = 84, 4, 4


def fill_in_runtime_args(args: Args) -> None:
    """CleanRL's fields computed in runtime, and the random-policy phase's length."""
    check_atari_env(args.env_id, SCORE_ROWS)
    args.batch_size = int(args.num_envs * args.num_steps)
    args.num_iterations = args.total_timesteps // args.batch_size
    if args.reward_source == "pref":
        # enough random-policy steps that the initial labels' segments need not overlap: two segments per label
        initial_steps = 2 * args.segment_length * min(args.initial_labels, args.num_labels)
        steps_per_env = max(math.ceil(initial_steps / args.num_envs), args.segment_length)
        args.num_random_iterations = math.ceil(steps_per_env / args.num_steps)


# Environment and the oracle's reward (App. A.2)
class ContinuousEpisode(gym.Wrapper):
    """Hides every episode end from the learner and the reward model (App. A: "we do not send life loss or episode
    end signals to the agent"): the game is reset here, so the vector env never sees a done. Life losses never end
    an episode in either mode (AtariPreprocessing's terminal_on_life_loss is off)."""

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if terminated or truncated:  # RecordEpisodeStatistics, inside, has put the finished game into `info`
            obs, _ = self.env.reset()
        return obs, reward, False, False, info


def blank_score(frame: np.ndarray, rows: tuple[int, int]) -> np.ndarray:
    """The 84x84 frame with the score rows set to 0 (App. A.2: the score would give the reward away)."""
    frame = frame.copy()
    frame[rows[0] : rows[1]] = 0
    return frame


def make_env(env_id, idx, capture_video, run_name, hide_episode_ends):
    def thunk():
        if capture_video and idx == 0:
            env = gym.make(env_id, frameskip=1, render_mode="rgb_array")
            env = gym.wrappers.RecordVideo(env, f"videos/{run_name}")
        else:
            env = gym.make(env_id, frameskip=1)
        env = gym.wrappers.RecordEpisodeStatistics(env)  # the true game score, before anything clips or hides it
        # Mnih et al. (2015): 1-30 no-ops, max over the last 2 of 4 skipped frames, 84x84 gray; no life-loss ends
        env = gym.wrappers.AtariPreprocessing(env, noop_max=30, frame_skip=FRAME_SKIP, screen_size=FRAME_SIZE)
        blank = partial(blank_score, rows=SCORE_ROWS[gym.spec(env_id).kwargs["game"]])
        env = gym.wrappers.TransformObservation(env, blank, env.observation_space)
        env = gym.wrappers.FrameStackObservation(env, FRAME_STACK)
        return ContinuousEpisode(env) if hide_episode_ends else env

    return thunk


def oracle_end_penalty(env_id: str, penalty: float) -> float:
    """The oracle replaces episode ends by a penalty in every game but Pong (App. A)."""
    return 0.0 if gym.spec(env_id).kwargs["game"] == "pong" else penalty


def oracle_rewards(true_rewards, episode_ends, end_penalty):
    """What the oracle judges a step by: its game score, less `end_penalty` where the game ends."""
    return true_rewards - end_penalty * episode_ends.float()


# Reward ensemble (Sec. 2.2.3, App. A.2)
def stack_frames(seg_frames):
    """A segment's observations from its L + 3 frames: (..., L + 3, 84, 84) -> (..., L, 4, 84, 84)."""
    return seg_frames.unfold(-3, FRAME_STACK, 1).movedim(-1, -3)


class RewardEnsemble(nn.Module):
    """K predictors r(o) of the 84x84x4 observation alone, no action (App. A.2): 4 conv layers of 16 filters (7x7
    stride 3, 5x5 stride 2, 3x3, 3x3), each with batch norm, leaky ReLU 0.01 and dropout, then FC 64 and a scalar."""

    def __init__(self, ensemble_size: int, dropout: float):
        super().__init__()
        # channels-last convolutions: 1.5x faster on CPU, the same maths (measured: benchmark/NOTEBOOK.md)
        members = nn.ModuleList(self.member(dropout) for _ in range(ensemble_size))
        self.members = members.to(memory_format=torch.channels_last)
        for name, size in [("member", ensemble_size), ("reward", ())]:  # the normalisations of the outputs
            self.register_buffer(f"{name}_mean", torch.zeros(size))
            self.register_buffer(f"{name}_std", torch.ones(size))

    @staticmethod
    def member(dropout):
        layers, channels = [], FRAME_STACK
        for kernel, stride in [(7, 3), (5, 2), (3, 1), (3, 1)]:  # 84 -> 26 -> 11 -> 9 -> 7
            layers += [
                nn.Conv2d(channels, 16, kernel, stride),
                nn.BatchNorm2d(16),
                nn.LeakyReLU(0.01),
                nn.Dropout(dropout),
            ]
            channels = 16
        return nn.Sequential(*layers, nn.Flatten(), nn.Linear(16 * 7 * 7, 64), nn.LeakyReLU(0.01), nn.Linear(64, 1))

    def member_rewards(self, obs):
        """Per-step reward of every member: uint8 (..., 4, 84, 84) -> (K, ...)."""
        x = (obs.reshape(-1, *obs.shape[-3:]).float() / 255.0).contiguous(memory_format=torch.channels_last)
        return torch.stack([member(x).squeeze(-1) for member in self.members]).reshape(-1, *obs.shape[:-3])

    def segment_returns(self, seg_frames):
        """Summed, undiscounted reward of each segment per member (Eq. 1): (..., L + 3, 84, 84) -> (K, ...)."""
        return self.member_rewards(stack_frames(seg_frames)).sum(-1)

    def forward(self, obs):
        """The reward given to A2C: members normalised on their own, averaged, normalised again (Sec. 2.2.3)."""
        return self.normalize(self.member_rewards(obs))

    def normalize(self, members):
        members = members.movedim(0, -1)
        return (((members - self.member_mean) / self.member_std).mean(-1) - self.reward_mean) / self.reward_std

    @torch.no_grad()
    def fit_normalization(self, obs):
        """Sets every member, and their mean, to zero mean and unit std on the given steps."""
        self.eval()
        members = self.member_rewards(obs).flatten(1)  # computed once: a convnet pass is not free
        self.member_mean, self.member_std = members.mean(1), members.std(1).clamp_min(1e-8)
        self.reward_mean.zero_()
        self.reward_std.fill_(1.0)
        reward = self.normalize(members)
        self.reward_mean, self.reward_std = reward.mean(), reward.std().clamp_min(1e-8)

    def l2_penalty(self):
        """Sum of squared weights of the conv and linear layers, per member: (K,)."""
        weights = [[p for name, p in m.named_parameters() if name.endswith("weight")] for m in self.members]
        return torch.stack([sum(w.pow(2).sum() for w in member if w.dim() > 1) for member in weights])  # not batch norm


def preference_loss(returns, mu, label_noise):
    """Bradley-Terry cross-entropy (Eq. 1-2) with the label-noise mixture P' = (1 - e) P + e / 2 (Sec. 2.2.3).
    returns: (..., 2) summed rewards of the two segments; mu: (...) probability that the first is preferred."""
    logit = returns[..., 0] - returns[..., 1]
    log_keep = math.log1p(-label_noise)
    log_random = torch.full_like(logit, math.log(label_noise / 2) if label_noise > 0 else -math.inf)
    log_p_first = torch.logaddexp(log_keep + nn.functional.logsigmoid(logit), log_random)
    log_p_second = torch.logaddexp(log_keep + nn.functional.logsigmoid(-logit), log_random)
    return -(mu * log_p_first + (1 - mu) * log_p_second)


# How far from --reward-l2 adaptive L2 may go: wider than MuJoCo's 10x, whose cap is for a few hundred labels on
# standardised inputs; in the Pong runs L2 stayed at its floor, so the cap is untested here (benchmark/NOTEBOOK.md)
L2_RANGE = (0.1, 1000.0)


def adapt_l2(l2_coef, train_loss, val_loss, factor=1.1, bounds=(0.0, math.inf)):
    """Raises L2 where validation loss exceeds 1.5x training loss, lowers it below 1.1x (App. A), within `bounds`:
    a member whose held-out pairs are harder than its training pairs never gets into the band, and unbounded, its L2
    grew until it flattened the member to a constant for good (3 of PrefPPO's 72 Hopper members; 0.001 to 3,500)."""
    ratio = val_loss / train_loss
    adapted = torch.where(ratio > 1.5, l2_coef * factor, torch.where(ratio < 1.1, l2_coef / factor, l2_coef))
    return adapted.clamp(*bounds)


class Preferences:
    """The labelled pairs D (Sec. 2.2.1): both segments' uint8 frames, mu = P(first preferred), true returns
    (diagnostics), and per member a Poisson(1) bootstrap count; a count of 0 (chance 1/e) holds the pair out for that
    member's validation (Sec. 2.2.3). A label is on disk (`store`, prefrl_utils.preference_db) before it counts, and
    `sync` loads what was committed since, by anyone (the human's page, the A2C process), into a ring of the latest
    `capacity` (App. A.2: the last 3,000, so that new labels weigh enough)."""

    def __init__(self, capacity, segment_length, ensemble_size, store: PreferenceDB):
        frames = (capacity, 2, segment_length + FRAME_STACK - 1, FRAME_SIZE, FRAME_SIZE)
        self.frames = torch.empty(frames, dtype=torch.uint8)  # unwritten pages take no memory
        self.mu, self.true_returns = torch.zeros(capacity), torch.zeros(capacity, 2)
        self.counts = torch.zeros(capacity, ensemble_size)
        self.size, self.num_added = 0, 0  # num_added: every label on disk, kept or not
        self.store = store

    def __len__(self):
        return self.size

    def add(self, obs, actions, mu, true_returns, teacher="oracle"):
        labels = dict(obs=obs.numpy(), actions=actions.numpy(), true_returns=true_returns.numpy())
        self.store.persist(teacher, mu.numpy(), **labels)  # on disk first, then in D
        self.sync()

    def sync(self) -> int:
        """Loads the rows committed since the last call, the newest `capacity` of them; returns how many. Raises
        ValueError for a row that does not hold a pair of this shape."""
        num_new, rows = self.store.unread_rows(limit=len(self.mu), blobs=["true_returns", "obs"])
        if num_new == 0:
            return 0
        capacity, kept = len(self.mu), len(rows)
        new = (self.num_added + num_new - kept + torch.arange(kept)) % capacity  # overwrites the oldest
        for slot, (row_id, mu, true_returns, obs) in zip(new.tolist(), rows, strict=True):
            # one row at a time, straight into the ring: 3,000 labels are 1.1 GiB
            self.frames.numpy()[slot] = self.store.decode("obs", obs, row_id)
            self.true_returns.numpy()[slot] = self.store.decode("true_returns", true_returns, row_id)
            self.mu[slot] = float(mu)
        self.counts[new] = torch.poisson(torch.ones(kept, self.counts.shape[1]))
        self.num_added += num_new
        self.size = min(self.size + num_new, capacity)
        self.counts[new[-1], self.counts[: self.size].sum(0) == 0] = 1  # every member needs at least one training pair
        return num_new

    def oldest_first(self):
        """Ring positions of the kept labels, oldest first: the database's last len(self) rows, in order."""
        return (self.num_added + torch.arange(self.size)) % max(self.size, 1)


def preference_store(path: str, segment_length: int, game: str, copy_from=None) -> PreferenceDB:
    """The database of D's rows on disk: both segments' uint8 frames, zlib-compressed (395 KB -> 4-21 KB a label by
    game, measured on random play), and actions, their true returns."""
    frames = (2, segment_length + FRAME_STACK - 1, FRAME_SIZE, FRAME_SIZE)
    blobs = dict(true_returns=(2,), obs=frames, actions=(2, segment_length))
    shape = dict(game=game, segment_length=segment_length, frame_size=FRAME_SIZE, frame_stack=FRAME_STACK)
    uint8 = dict(obs=np.uint8, actions=np.uint8)
    return PreferenceDB.open(path, shape, blobs, copy_from, dtypes=uint8, compressed=["obs"])


# Pairs of D scored again without dropout after each epoch, for the losses that steer L2 and the held-out accuracy
EVAL_PAIRS = 256
COUNTERS = ("epochs", "minibatches", "pairs_trained", "version")  # of the fitter, kept by --resume


def weighted_mean(values, weights):
    """Per member: (K, n) values and weights -> (K,); NaN for a member with no weight (no held-out pair yet)."""
    return (values * weights).sum(1) / weights.sum(1)


class RewardFitter:
    """Fits the reward ensemble to D (Sec. 2.2.3) one minibatch at a time, so that the caller decides how much work
    goes where: an epoch visits every kept label once, in a random order, each member weighting a pair by its
    bootstrap count (0 holds it out). After each epoch, up to EVAL_PAIRS pairs are scored again without dropout,
    batch norm on its running statistics: each member's loss on its own pairs and on its held-out pairs steers its
    L2 (App. A), with the held-out accuracy. `regression` fits the true segment returns instead (Sec. 3.3)."""

    def __init__(self, D, args, device):
        self.D, self.device, self.batch_size, self.label_noise = D, device, args.reward_batch_size, args.label_noise
        self.regression = args.reward_loss == "regression"
        self.reward_ensemble = RewardEnsemble(args.ensemble_size, args.reward_dropout).to(device)
        self.optimizer = optim.Adam(self.reward_ensemble.parameters(), lr=args.reward_learning_rate)
        self.l2_coef = torch.full((args.ensemble_size,), args.reward_l2, device=device)
        self.l2_bounds = tuple(f * args.reward_l2 for f in L2_RANGE)
        self.epoch_left = torch.zeros(0, dtype=torch.long)  # this epoch's ring slots, not trained on yet
        self.epochs, self.minibatches, self.pairs_trained, self.version = 0, 0, 0, 0
        self.published_time, self.published_pairs = time.time(), 0  # at the latest version
        nan = torch.full((args.ensemble_size,), math.nan)
        self.stats = {"train_loss": nan, "val_loss": nan, "val_accuracy": nan}

    def pair_losses(self, idx):
        """Loss of each member on the pairs at ring slots idx, (K, n), with what the statistics need."""
        mu, counts = self.D.mu[idx].to(self.device), self.D.counts[idx].T.to(self.device)
        returns = self.reward_ensemble.segment_returns(self.D.frames[idx].to(self.device))  # (K, n, 2)
        if self.regression:
            from prefrl_utils.targets import regression_loss

            loss = regression_loss(returns, self.D.true_returns[idx].to(self.device))
        else:
            loss = preference_loss(returns, mu, self.label_noise)
        correct = ((returns[..., 0] > returns[..., 1]).float() == mu).float()
        return loss, correct, counts, (mu != 0.5).float().expand_as(loss)

    def train_minibatch(self) -> bool:
        """One Adam step on the epoch's next minibatch; False, and nothing done, while D is empty."""
        if len(self.D) == 0:
            return False
        if len(self.epoch_left) == 0:
            self.epoch_left = torch.randperm(len(self.D))
        idx, self.epoch_left = self.epoch_left[: self.batch_size], self.epoch_left[self.batch_size :]
        self.reward_ensemble.train()
        loss, _, counts, _ = self.pair_losses(idx)
        train_loss = (loss * counts).sum(1) / counts.sum(1).clamp_min(1)
        self.optimizer.zero_grad()
        (train_loss + self.l2_coef * self.reward_ensemble.l2_penalty()).sum().backward()
        self.optimizer.step()
        self.minibatches += 1
        self.pairs_trained += len(idx)
        if len(self.epoch_left) == 0:
            self.end_epoch()
        return True

    def train_epoch(self):
        while self.train_minibatch() and len(self.epoch_left) > 0 and not orphaned():
            pass

    @torch.no_grad()
    def end_epoch(self):
        self.reward_ensemble.eval()
        scored = [self.pair_losses(batch) for batch in torch.randperm(len(self.D))[:EVAL_PAIRS].split(self.batch_size)]
        loss, correct, counts, decided = (torch.cat(column, 1) for column in zip(*scored, strict=True))
        held_out = (counts == 0).float()
        self.stats = {
            "train_loss": weighted_mean(loss, counts),
            "val_loss": weighted_mean(loss, held_out),
            "val_accuracy": weighted_mean(correct, held_out * decided),  # "equal" labels have no right answer
        }
        adapted = adapt_l2(self.l2_coef, self.stats["train_loss"], self.stats["val_loss"], bounds=self.l2_bounds)
        self.l2_coef = torch.where(held_out.sum(1) > 0, adapted, self.l2_coef)
        self.epochs += 1

    def state_dict(self):
        """What --resume needs, and what the A2C process receives: the weights are in `reward_ensemble`."""
        nets = dict(reward_ensemble=self.reward_ensemble.state_dict(), optimizer=self.optimizer.state_dict())
        labels = dict(labels=self.D.num_added, bootstrap_counts=self.D.counts[self.D.oldest_first()])
        counters = {name: getattr(self, name) for name in COUNTERS}
        return nets | dict(l2_coef=self.l2_coef, stats=self.stats) | counters | labels

    def load_state_dict(self, state):
        self.reward_ensemble.load_state_dict(state["reward_ensemble"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.l2_coef, self.stats = state["l2_coef"].to(self.device), state["stats"]
        for name in COUNTERS:
            setattr(self, name, state[name])
        self.published_pairs = self.pairs_trained
        # the bootstrap counts of the labels it had, where D still keeps them: redrawn on --resume, a member would
        # validate on pairs it trained on. `bootstrap_counts` are of the database's rows up to `labels`, oldest first
        saved, first_kept = state["bootstrap_counts"], self.D.num_added - len(self.D)
        first_saved = state["labels"] - len(saved)
        start, stop = max(first_saved, first_kept), min(state["labels"], self.D.num_added)
        if stop > start:
            slots = self.D.oldest_first()[start - first_kept : stop - first_kept]
            self.D.counts[slots] = saved[start - first_saved : stop - first_saved].to(self.D.counts)

    def publish(self) -> dict:
        """A new version of the ensemble for A2C: a copy of the fitter's state (the live one trains on, and a checkpoint
        must hold one moment's weights and counters), and its pace since the previous version."""
        now, self.version = time.time(), self.version + 1
        pairs_per_second = (self.pairs_trained - self.published_pairs) / max(now - self.published_time, 1e-9)
        self.published_time, self.published_pairs = now, self.pairs_trained
        state = copy.deepcopy(self.state_dict())
        return {"version": self.version, "pairs_per_second": pairs_per_second, "fitter": state}


def pretrain_reward(fitter: RewardFitter, epochs: int):
    """Epochs over the initial labels before RL starts (App. A.2: 200); a line every 10, or every minute."""
    printed = time.time()
    for epoch in range(1, epochs + 1):
        fitter.train_epoch()
        if orphaned():
            return
        if epoch % 10 == 0 or epoch == epochs or time.time() - printed > 60:
            accuracy = fitter.stats["val_accuracy"].nanmean()
            progress = f"epoch {epoch}/{epochs} over {len(fitter.D)} labels, val_accuracy={accuracy:.3f}"
            print(f"reward pre-training: {progress}", flush=True)  # from the trainer's process too, at once
            printed = time.time()


def reward_fitter(args, db_path, device) -> RewardFitter:
    """What the reward trainer's process fits (prefrl_utils/reward_trainer.py): its own D, read from the database."""
    store = preference_store(db_path, args.segment_length, gym.spec(args.env_id).kwargs["game"])
    D = Preferences(args.label_buffer_size, args.segment_length, args.ensemble_size, store)
    D.sync()
    return RewardFitter(D, args, device)


def learned_rewards(reward_ensemble, obs, reward_std):
    """r̂ for A2C on a rollout, (T, E), by the version in use (Sec. 2.2.1), and each member's reward, (K, T, E)."""
    reward_ensemble.eval()
    with torch.no_grad():
        member_rewards = reward_ensemble.member_rewards(obs)
        return reward_std * reward_ensemble.normalize(member_rewards), member_rewards


# Segment pool and disagreement picker (Sec. 2.2.4)
# obs: uint8 frames (..., L + 3, 84, 84), each step's newest frame and the 3 before the first; the others (..., L)
Segments = namedtuple("Segments", ["obs", "actions", "rewards", "episode_ends"])


class SegmentPool:
    """The latest steps of every env, a fixed-size ring buffer, from which candidate segments are cut; a segment
    never spans an episode end. Each step keeps only the newest frame of its stack and how far back (0-3 steps) the
    stack reaches inside its episode: FrameStackObservation pads an episode's first stacks with its first frame.
    It also keeps each member's reward for the step, as computed for A2C when the step was played, so that the
    disagreement picker needs no convnet pass of its own (it was 17% of the A2C process's time, NOTEBOOK)."""

    def __init__(self, pool_size: int, num_envs: int, segment_length: int, ensemble_size: int):
        self.capacity, self.segment_length = pool_size // num_envs, segment_length  # steps per env
        self.frames = torch.empty(self.capacity, num_envs, FRAME_SIZE, FRAME_SIZE, dtype=torch.uint8)  # lazily
        self.depth = torch.zeros(self.capacity, num_envs, dtype=torch.uint8)
        self.actions = torch.zeros(self.capacity, num_envs, dtype=torch.uint8)  # ALE has 18 actions at most
        self.true_rewards = torch.zeros(self.capacity, num_envs)
        self.episode_ends = torch.zeros(self.capacity, num_envs, dtype=torch.bool)
        self.member_rewards = torch.zeros(self.capacity, num_envs, ensemble_size)
        self.steps = 0  # added per env, ever
        self.next_depth = torch.zeros(num_envs, dtype=torch.uint8)  # the first observation follows a reset

    def add(self, obs, actions, true_rewards, episode_ends, member_rewards):
        """One rollout: uint8 stacks (T, E, 4, 84, 84), actions, true rewards and episode ends (T, E), and each
        member's reward (K, T, E)."""
        for t in range(len(obs)):
            pos = self.steps % self.capacity
            self.frames[pos], self.true_rewards[pos] = obs[t, :, -1].cpu(), true_rewards[t].cpu()
            self.actions[pos], self.member_rewards[pos] = actions[t].cpu(), member_rewards[:, t].T.cpu()
            self.depth[pos], self.episode_ends[pos] = self.next_depth, episode_ends[t].cpu().bool()
            self.next_depth = torch.where(self.episode_ends[pos], 0, (self.next_depth + 1).clamp_max(FRAME_STACK - 1))
            self.steps += 1

    def step_rewards(self):
        """Every step's score (n, E), without the oracle's end penalty: B-Pref's teachers scale their thresholds with
        it, which rare game ends would outweigh."""
        return self.true_rewards[: self.steps]

    def valid_starts(self, length=None):
        """Every (step, env) a segment of `length` steps (default: the segment length) can start at, (m, 2), step
        counted since the first add; maybe none, as in the first rollouts of a resumed run, whose pool starts empty."""
        oldest, L = max(0, self.steps - self.capacity), length or self.segment_length
        ring = torch.arange(oldest, self.steps) % self.capacity  # oldest first
        if len(ring) < L:
            return torch.zeros(0, 2, dtype=torch.long)
        ends = self.episode_ends[ring].int()
        ends_before = torch.cat([torch.zeros_like(ends[:1]), ends.cumsum(0)])  # (n+1, E)
        # start t is valid when no episode ends on steps t .. t+L-2 (it may end on the segment's last step) and
        # the frames its first stack reaches back to are still kept
        ends_inside = ends_before[L - 1 : len(ring)] - ends_before[: len(ring) - L + 1]
        history = torch.arange(len(ring) - L + 1).unsqueeze(1) >= self.depth[ring[: len(ring) - L + 1]]
        starts = ((ends_inside == 0) & history).nonzero()  # (m, 2): step, env
        starts[:, 0] += oldest
        return starts

    def sample_pairs(self, num_pairs: int):
        """Pairs of two different valid segment starts (one twice would be a query that says nothing), the first
        uniform, the second uniform over the others, as the MuJoCo script's pool draws them: (num_pairs, 2, 2) of
        (step, env). A pool with a single segment gives it twice."""
        starts = self.valid_starts()
        first = torch.randint(len(starts), (num_pairs,))
        second = (first + torch.randint(1, max(2, len(starts)), (num_pairs,))) % len(starts)  # any of the others
        return starts[torch.stack([first, second], 1)]

    def sample_steps(self, num_steps: int):
        """Observations of steps drawn uniformly from the pool, independently: uint8 (num_steps, 4, 84, 84)."""
        starts = self.valid_starts(length=1)
        segments = self.cut(starts[torch.randint(len(starts), (num_steps,))], length=1)
        return stack_frames(segments.obs)[:, 0]

    def member_returns(self, starts):
        """Each member's return of the segments at `starts` (..., 2), from the rewards it gave when A2C played
        them: (K, ...)."""
        step, env = starts[..., :1], starts[..., 1:]
        steps = (step + torch.arange(self.segment_length)) % self.capacity
        return self.member_rewards[steps, env].sum(-2).movedim(-1, 0)

    def cut(self, starts, length=None) -> Segments:
        """The segments of `length` steps (default: the segment length) at `starts` (..., 2): uint8 frames
        (..., L + 3, 84, 84), actions, true rewards and episode ends (..., L)."""
        step, env = starts[..., :1], starts[..., 1:]
        depth = self.depth[step % self.capacity, env].long()
        lags = torch.arange(FRAME_STACK - 1, 0, -1)  # the first stack's older frames, clamped at the episode start
        segment_steps = step + torch.arange(length or self.segment_length)
        frame_steps = torch.cat([step - torch.minimum(lags, depth), segment_steps], -1)
        steps = segment_steps % self.capacity
        frames = self.frames[frame_steps % self.capacity, env]
        return Segments(frames, self.actions[steps, env], self.true_rewards[steps, env], self.episode_ends[steps, env])


def pick_queries(pool, candidates, num_queries, query_selection, batch_size, diverse_multiplier=1):
    """Indices of the candidate pairs (their (step, env) starts in the pool) whose predicted P[first preferred] varies
    most across the ensemble (Sec. 2.2.4), or the first ones (`random`: the candidates are drawn at random), or a
    disputed batch spread out (`diverse`). The members' returns are those of the rewards they gave when A2C played the
    steps (`SegmentPool.member_returns`): the versions of the last pool-size steps."""
    if query_selection == "random":
        return torch.arange(num_queries)
    returns = pool.member_returns(candidates)  # (K, n, 2)
    variance = torch.sigmoid(returns[..., 0] - returns[..., 1]).var(0, unbiased=False)
    if query_selection == "diverse":
        from prefrl_utils.diverse import pick_diverse_frames

        return pick_diverse_frames(variance, pool, candidates, num_queries, diverse_multiplier, batch_size)
    return variance.topk(num_queries).indices


# Label schedule (App. A.2)
def labels_wanted(rl_frames: int, rl_total_frames: int, num_labels: int, initial_labels: int, horizon: float) -> int:
    """Labels the schedule wants after T frames of RL: the initial labels at T = 0, then a rate proportional to
    horizon / (T + horizon) (App. A.2 counts frames; 4 a step), integrated and rescaled so the whole budget is
    spent at the end."""
    initial = min(initial_labels, num_labels)
    spent = math.log1p(rl_frames / horizon) / math.log1p(rl_total_frames / horizon)
    return min(num_labels, initial + math.floor((num_labels - initial) * min(1.0, spent) + 1e-9))


# Oracle teacher (Sec. 3.1)
def oracle_label(true_returns):
    """The paper's synthetic teacher: the segment of higher true return wins, equal returns give 0.5; (n, 2) -> (n,)."""
    return (torch.sign(true_returns[:, 0] - true_returns[:, 1]) + 1) / 2


def oracle_teacher(queries: Segments, pool: SegmentPool):
    """The oracle's labels of the picked pairs, by their true returns, as `D.add`'s mu; and which pairs were answered
    (all). A B-Pref teacher (prefrl_utils.teachers) and the human's page (prefrl_utils.human_teacher) are called the
    same way."""
    return oracle_label(queries.rewards.sum(-1)), torch.ones(len(queries.rewards), dtype=torch.bool)


# A2C (CleanRL's ppo_atari.py Agent, OpenAI baselines' A2C update)
def layer_init(layer, std=2**0.5, bias_const=0.0):
    torch.nn.init.orthogonal_(layer.weight, std)
    torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class Agent(nn.Module):
    def __init__(self, envs):
        super().__init__()
        self.network = nn.Sequential(
            layer_init(nn.Conv2d(FRAME_STACK, 32, 8, stride=4)),
            nn.ReLU(),
            layer_init(nn.Conv2d(32, 64, 4, stride=2)),
            nn.ReLU(),
            layer_init(nn.Conv2d(64, 64, 3, stride=1)),
            nn.ReLU(),
            nn.Flatten(),
            layer_init(nn.Linear(64 * 7 * 7, 512)),
            nn.ReLU(),
        )
        self.actor = layer_init(nn.Linear(512, envs.single_action_space.n), std=0.01)
        self.critic = layer_init(nn.Linear(512, 1), std=1)

    def get_value(self, x):
        return self.critic(self.network(x / 255.0))

    def get_action_and_value(self, x, action=None):
        hidden = self.network(x / 255.0)
        probs = Categorical(logits=self.actor(hidden))
        if action is None:
            action = probs.sample()
        return action, probs.log_prob(action), probs.entropy(), self.critic(hidden)


if __name__ == "__main__":
    args = tyro.cli(Args)
    if args.resume:
        from prefrl_utils.checkpoint import load_checkpoint, restore

        # a longer --total-timesteps continues a finished run: the learning rate anneals over --anneal-lr-timesteps,
        # not the run, and the label schedule becomes the longer run's (its labels so far stay)
        checkpoint = load_checkpoint(args, Args, continuable=("total_timesteps",))
        args = checkpoint["args"]
    check_ranges(args, ATARI_FLAG_RANGES)
    fill_in_runtime_args(args)
    check_atari_args(args, FRAME_STACK)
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

    # the preference database and the labeling page first: a bad --preferences or --label-port fails before ALE starts
    learn_reward = args.reward_source == "pref"  # A2C on r̂; else on the clipped score
    num_asked = 0  # queries put to the teacher: the budget counts skipped ones too (B-Pref)
    human, trainer = None, None  # a human's labeling page; with --async-reward, the reward trainer's process
    if learn_reward:
        L, db_path = args.segment_length, f"{run_dir}/preferences.sqlite"
        # every label on disk before it counts: a killed run keeps them all; a resumed run has --preferences' already
        game = gym.spec(args.env_id).kwargs["game"]
        store = preference_store(db_path, L, game, copy_from=None if args.resume else args.preferences)
        # with --async-reward the trainer's process keeps the labels trained on; this one only writes and counts
        D = Preferences(1 if args.async_reward else args.label_buffer_size, L, args.ensemble_size, store)
        try:
            num_asked = D.sync()
        except ValueError as e:
            fail(f"{args.resume or args.preferences} holds damaged labels: {e}")
        label_queries = oracle_teacher
        if args.teacher != "oracle" or uses_bpref(args):  # B-Pref's simulated teachers, or a human's page
            from prefrl_utils import human_teacher, teachers
            from prefrl_utils.render import frames_clip

            label_queries, human = teachers.chosen_teacher(
                args,
                store,
                clips=lambda queries: queries.obs,
                make_renderer=lambda: partial(frames_clip, frame_stack=FRAME_STACK, frame_skip=FRAME_SKIP),
            )

    # env setup: one endless episode per env for preference learning (App. A), the standard env for the baseline.
    # SAME_STEP autoreset keeps every stored step a real transition (gymnasium 1.x defaults to NEXT_STEP).
    envs = gym.vector.SyncVectorEnv(
        [make_env(args.env_id, i, args.capture_video, run_name, learn_reward) for i in range(args.num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    obs_shape = envs.single_observation_space.shape

    agent = Agent(envs).to(device)
    # torch's eps, outside the root: baselines' TF floor (--rmsprop-eps 0.00316) left Pong's policy uniform for 1.7M
    # agent steps, where this one scores by 1.3M; it also let a Pong run's network die at 15.3M frames (NOTEBOOK.md)
    optimizer = optim.RMSprop(agent.parameters(), lr=args.learning_rate, alpha=args.rmsprop_alpha, eps=args.rmsprop_eps)
    if learn_reward:
        # what A2C's rewards come from: the latest version of the fitted ensemble, normalised on the pool
        reward_ensemble = RewardEnsemble(args.ensemble_size, args.reward_dropout).to(device)
        fitter = None if args.async_reward else RewardFitter(D, args, device)
        fitter_state = None  # the fitter's state at the version in use, for the checkpoint
        in_use = dict(version=0, trainer_pairs_per_second=math.nan, val_accuracy=math.nan)  # that version's statistics
        pool = SegmentPool(args.pool_size, args.num_envs, L, args.ensemble_size)
        end_penalty = oracle_end_penalty(args.env_id, args.episode_end_penalty)
        reward_credit = 0.0  # without --async-reward: pairs the reward model may train on, at reward_pairs_per_step
        logged_rewards = []  # learned and true rewards since the last correlation logged

    # ALGO Logic: Storage setup
    obs = torch.zeros((args.num_steps, args.num_envs) + obs_shape, dtype=torch.uint8).to(device)
    actions = torch.zeros((args.num_steps, args.num_envs), dtype=torch.long).to(device)
    rewards = torch.zeros((args.num_steps, args.num_envs)).to(device)  # the game's score
    dones = torch.zeros((args.num_steps, args.num_envs)).to(device)
    values = torch.zeros((args.num_steps, args.num_envs)).to(device)
    episode_ends = torch.zeros((args.num_steps, args.num_envs)).to(device)
    learned_return = np.zeros(args.num_envs)

    def run_state():
        """What a checkpoint saves and --resume restores, besides the counters."""
        return dict(agent=agent, optimizer=optimizer) | (dict(reward_ensemble=reward_ensemble) if learn_reward else {})

    # TRY NOT TO MODIFY: start the game
    global_step, start_iteration, seed = 0, 0, args.seed
    if args.resume:
        restore(checkpoint, **run_state())
        start_iteration, global_step = checkpoint["iteration"], checkpoint["global_step"]
        if learn_reward:
            fitter_state, reward_credit = checkpoint["reward_fitter"], checkpoint["reward_credit"]
            if fitter is not None and fitter_state is not None:
                fitter.load_state_dict(fitter_state)
            num_asked = max(checkpoint.get("num_asked", 0), D.num_added)
        # new random numbers, or a run resumed before RL would replay its random-policy phase exactly and ask the
        # rater the pairs answered already; the same point with the same labels gives the same ones
        seed += start_iteration + (D.num_added if learn_reward else 0)
        random.seed(seed)
        np.random.seed(seed)
        torch.manual_seed(seed)
        labels = f" with {D.num_added} labels" if learn_reward else ""
        replay = ", the random-policy phase again (nothing learnt yet)" if start_iteration == 0 and learn_reward else ""
        print(f"resumed {run_dir} at global_step={global_step}{labels}{replay}")
    start_time, start_step, checkpoint_time = time.time(), global_step, time.time()
    rl_start_time, rl_start_step = start_time, start_step  # preference learning resets them when RL starts
    next_obs, _ = envs.reset(seed=seed)
    next_obs = torch.tensor(next_obs, device=device)
    envs.action_space.seed(seed)
    next_done = torch.zeros(args.num_envs).to(device)
    rl_total_steps = (args.num_iterations - args.num_random_iterations) * args.batch_size

    def schedule(rl_step: int) -> int:
        """The labels the schedule wants by RL step `rl_step`, counted in frames as App. A.2 counts them."""
        budget = dict(num_labels=args.num_labels, initial_labels=args.initial_labels)
        rl_frames, rl_total_frames = FRAME_SKIP * rl_step, FRAME_SKIP * rl_total_steps
        return labels_wanted(rl_frames, rl_total_frames, horizon=args.label_schedule_horizon, **budget)

    initial = schedule(0)  # the labels asked before RL
    wanted = D.num_added if learn_reward else 0  # labels the schedule wants by now, until the first rollout says

    def save_progress(iteration: int):
        """What --resume needs, as it is after `iteration` (the labels are on disk already)."""
        progress = dict(args=vars(args), iteration=iteration, global_step=global_step, **run_state())
        if learn_reward:
            progress.update(reward_fitter=fitter_state, reward_credit=reward_credit, num_asked=num_asked)
        save_checkpoint(f"{run_dir}/checkpoint.pt", **progress)

    def rollout(policy_learns: bool):
        """CleanRL's rollout; the random policy's games stay out of the console (they would hide its phase's lines)."""
        global next_obs, next_done, global_step
        for step in range(0, args.num_steps):
            global_step += args.num_envs
            obs[step] = next_obs
            dones[step] = next_done

            # ALGO LOGIC: action logic
            with torch.no_grad():
                action, _, _, value = agent.get_action_and_value(next_obs)
                values[step] = value.flatten()
            actions[step] = action

            # TRY NOT TO MODIFY: execute the game and log data.
            next_obs, reward, terminated, truncated, infos = envs.step(action.cpu().numpy())
            next_obs = torch.tensor(next_obs, device=device)
            # always 0 in preference mode: ContinuousEpisode hides every end, and life losses never are one
            next_done = torch.tensor(np.logical_or(terminated, truncated), dtype=torch.float32, device=device)
            rewards[step] = torch.tensor(reward, device=device)
            final_info = infos.get("final_info", infos)  # SAME_STEP autoreset moves a finished game's info here
            ended = final_info.get("_episode", np.zeros(args.num_envs, dtype=bool))
            episode_ends[step] = torch.tensor(ended, dtype=torch.float32, device=device)
            for i in np.flatnonzero(ended):
                if policy_learns:
                    print(f"global_step={global_step}, episodic_return={final_info['episode']['r'][i]:.1f}")
                writer.add_scalar("charts/episodic_return", final_info["episode"]["r"][i], global_step)
                writer.add_scalar("charts/episodic_length", final_info["episode"]["l"][i], global_step)  # frames

    def ask_labels(wanted: int) -> int:
        """Asks the teacher the queries the schedule wants by now and adds the answers to D ("can't tell" is dropped,
        Sec. 2.2.1); returns how many were asked. A human gets a few at a time, and answers while RL goes on (Sec.
        2.1). The teacher judges by the oracle's rewards, game ends penalised."""
        D.sync()  # the human's answers, which the page's thread committed since
        num_new = wanted - num_asked if human is None else human_teacher.num_new(human, wanted, store)
        if num_new <= 0:
            return 0
        # the pairs the ensemble disputes most, of --candidate-multiplier times as many drawn (Sec. 2.2.4)
        candidates = pool.sample_pairs(num_new * args.candidate_multiplier)
        picker = dict(query_selection=args.query_selection, diverse_multiplier=args.diverse_multiplier)
        picked = pick_queries(pool, candidates, num_new, batch_size=args.reward_batch_size, **picker)
        queries = pool.cut(candidates[picked])
        queries = queries._replace(rewards=oracle_rewards(queries.rewards, queries.episode_ends, end_penalty))
        mu, answered = label_queries(queries, pool)
        if answered.any():
            labels = dict(obs=queries.obs[answered], actions=queries.actions[answered], mu=mu)
            D.add(**labels, true_returns=queries.rewards[answered].sum(-1), teacher=args.teacher)
        return num_new

    def fit_reward(pretraining: bool):
        """Fits the reward model to D (Sec. 2.2.3), in a process of its own (Sec. 2.1) or here: the pre-training on the
        initial labels (App. A.2), then a few minibatches a rollout. Returns the newest version, or None."""
        global trainer, reward_credit
        if args.async_reward:
            if trainer is None:  # at the start of RL, or of a resumed run
                trainer = RewardTrainerProcess(reward_fitter, pretrain_reward, args, db_path, fitter_state)
                torch.set_num_threads(1)  # one thread a process during RL
                print(f"reward trainer: process {trainer.process.pid}", flush=True)
            death = f"every label is in {db_path}; --resume {run_dir} continues the run from its last checkpoint"
            return trainer.latest(wait=pretraining, death_message=death)
        if pretraining:
            pretrain_reward(fitter, args.pretrain_epochs)
            return fitter.publish()
        update, reward_credit = None, reward_credit + args.batch_size * args.reward_pairs_per_step
        while reward_credit >= args.reward_batch_size and fitter.train_minibatch():
            reward_credit -= args.reward_batch_size
            if fitter.minibatches % args.reward_publish_every == 0:
                update = fitter.publish()
        return update

    def take_up(update):
        """A2C's reward from now on: the new version, normalised on steps of the pool (Sec. 2.2.1); its statistics."""
        global fitter_state
        fitter_state = update["fitter"]
        reward_ensemble.load_state_dict(fitter_state["reward_ensemble"])
        reward_ensemble.fit_normalization(pool.sample_steps(args.reward_norm_steps).to(device))
        in_use.update({name: value.nanmean().item() for name, value in fitter_state["stats"].items()})
        in_use.update(l2_coef=fitter_state["l2_coef"].mean().item(), epochs=fitter_state["epochs"])
        in_use.update(version=update["version"], trainer_pairs_per_second=update["pairs_per_second"])
        for name, value in in_use.items():
            writer.add_scalar(f"reward/{name}", value, global_step)

    def log_labels():
        """The labels and queries so far, logged when they change (a version's fit statistics: `take_up`)."""
        writer.add_scalar("reward/labels", D.num_added, global_step)
        writer.add_scalar("reward/queries", num_asked, global_step)

    def log_reward_model(r_hat, log_now: bool):
        """A rollout's r̂: the return under r̂ of each game that ended and, every --log-interval rollouts, r̂'s
        correlation with the game's score over the rollouts since."""
        global learned_return, logged_rewards
        logged_rewards.append(torch.stack([r_hat.flatten(), rewards.flatten()]))  # learned, true
        if log_now:
            learned_and_true = torch.cat(logged_rewards, 1)
            if learned_and_true[1].std() > 0:  # undefined while the score stands still
                correlation = torch.corrcoef(learned_and_true)[0, 1].item()
                writer.add_scalar("reward/true_reward_correlation", correlation, global_step)
                logged_rewards = []
        for step_rewards, step_ends in zip(r_hat.cpu().numpy(), episode_ends.cpu().numpy(), strict=True):
            learned_return += step_rewards
            for i in np.flatnonzero(step_ends):
                writer.add_scalar("charts/learned_return", learned_return[i], global_step)
                learned_return[i] = 0.0

    # Random-policy phase (App. A.2): rollouts of the initial policy fill the pool the first labels are cut from
    for iteration in range(start_iteration + 1, args.num_random_iterations + 1):
        if iteration == 1:  # nothing is learnt before RL: a run stopped now runs this phase again, labels kept
            save_progress(0)
        rollout(policy_learns=False)
        _, member_rewards = learned_rewards(reward_ensemble, obs, args.reward_std)  # for the disagreement picker
        pool.add(obs, actions, rewards, episode_ends, member_rewards)
        if iteration % args.log_interval == 0 or iteration == args.num_random_iterations:
            sps = int((global_step - start_step) / (time.time() - start_time))
            print(
                f"global_step={global_step}, random-policy phase: rollout {iteration} of {args.num_random_iterations}, "
                f"for the first {initial} labels, SPS={sps}"
            )

    # Initial labels (App. A.2): asked on the random policy's segments, and epochs over them before RL starts; RL waits
    # for a human's answers
    if learn_reward and start_iteration < args.num_random_iterations:
        wanted = initial
        num_asked += ask_labels(wanted)
        if human is not None:
            num_asked += human_teacher.wait_for_labels(human, store, wanted, lambda: ask_labels(wanted))
            D.sync()
        log_labels()
        take_up(fit_reward(pretraining=True))
        rl_start_time, rl_start_step = time.time(), global_step
        print(
            f"RL starts: {rl_total_steps} steps of A2C on the learned reward, "
            f"{args.num_labels - D.num_added} more labels asked over them",
            flush=True,
        )
        if human is not None:
            human_teacher.update_status(human, D.num_added, wanted, in_use["val_accuracy"])

    # RL: A2C on r̂, while the teacher is asked and r̂ refitted (three asynchronous processes in the paper, Sec. 2.1)
    for iteration in range(max(start_iteration, args.num_random_iterations) + 1, args.num_iterations + 1):
        # A2C iterations take milliseconds: a checkpoint when RL starts, then every --checkpoint-interval seconds
        rl_iteration = iteration - args.num_random_iterations
        if rl_iteration == 1 or time.time() - checkpoint_time >= args.checkpoint_interval:
            save_progress(iteration - 1)
            checkpoint_time = time.time()
        log_now = iteration % args.log_interval == 0 or iteration == args.num_iterations
        # Annealing the rate if instructed to do so.
        if args.anneal_lr:
            frac = 1.0 - (rl_iteration - 1.0) * args.batch_size / max(args.anneal_lr_timesteps, rl_total_steps)
            optimizer.param_groups[0]["lr"] = frac * args.learning_rate
        rollout(policy_learns=True)

        if learn_reward:
            # relabel the rollout with r̂ by the version in use (Sec. 2.2.1); the pool keeps each member's reward too
            r_hat, member_rewards = learned_rewards(reward_ensemble, obs, args.reward_std)
            pool.add(obs, actions, rewards, episode_ends, member_rewards)
            if len(pool.valid_starts()) > 0:  # a resumed run's pool starts empty: it asks once it holds a segment
                # ask the queries the schedule wants by this RL step (App. A.2) and add the answers to D (Sec. 2.2.1)
                counts_before = (D.num_added, num_asked)  # a skipping teacher asks without adding a label
                wanted = schedule(rl_iteration * args.batch_size)
                num_asked += ask_labels(wanted)
                if (D.num_added, num_asked) != counts_before:
                    log_labels()
                # fit the ensemble to D (Sec. 2.2.3) and take up its newest version
                update = fit_reward(pretraining=False)
                if update is not None:
                    take_up(update)
                if human is not None:
                    human_teacher.update_status(human, D.num_added, wanted, in_use["val_accuracy"])
            log_reward_model(r_hat, log_now)

        paid = r_hat if learn_reward else torch.sign(rewards)  # the baseline: the clipped score, as Mnih et al. (2015)

        # bootstrap value if not done
        with torch.no_grad():
            next_value = agent.get_value(next_obs).reshape(1, -1)
            advantages = torch.zeros_like(paid).to(device)
            lastgaelam = 0
            for t in reversed(range(args.num_steps)):
                if t == args.num_steps - 1:
                    nextnonterminal = 1.0 - next_done
                    nextvalues = next_value
                else:
                    nextnonterminal = 1.0 - dones[t + 1]
                    nextvalues = values[t + 1]
                delta = paid[t] + args.gamma * nextvalues * nextnonterminal - values[t]
                advantages[t] = lastgaelam = delta + args.gamma * args.gae_lambda * nextnonterminal * lastgaelam
            returns = advantages + values

        # flatten the batch
        b_obs = obs.reshape((-1,) + obs_shape)
        b_actions = actions.reshape(-1)
        b_advantages = advantages.reshape(-1)
        b_returns = returns.reshape(-1)
        b_values = values.reshape(-1)

        # Optimizing the policy and value network: one A2C step on the whole rollout
        _, newlogprob, entropy, newvalue = agent.get_action_and_value(b_obs, b_actions)
        pg_loss = -(b_advantages * newlogprob).mean()
        v_loss = ((newvalue.view(-1) - b_returns) ** 2).mean()
        entropy_loss = entropy.mean()
        loss = pg_loss - args.ent_coef * entropy_loss + v_loss * args.vf_coef

        optimizer.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
        optimizer.step()

        if not log_now:
            continue
        y_pred, y_true = b_values.cpu().numpy(), b_returns.cpu().numpy()
        var_y = np.var(y_true)
        explained_var = np.nan if var_y == 0 else 1 - np.var(y_true - y_pred) / var_y

        # TRY NOT TO MODIFY: record rewards for plotting purposes
        writer.add_scalar("charts/learning_rate", optimizer.param_groups[0]["lr"], global_step)
        writer.add_scalar("losses/value_loss", v_loss.item(), global_step)
        writer.add_scalar("losses/policy_loss", pg_loss.item(), global_step)
        writer.add_scalar("losses/entropy", entropy_loss.item(), global_step)
        writer.add_scalar("losses/explained_variance", explained_var, global_step)
        sps = int((global_step - rl_start_step) / (time.time() - rl_start_time))  # RL's pace, not pre-training's
        labels = f", labels={D.num_added} (wanted now {wanted}, budget {args.num_labels}), " if learn_reward else ""
        if learn_reward:
            labels += f"reward v{in_use['version']} ({in_use['trainer_pairs_per_second']:.1f} pairs/s), "
            labels += f"reward_val_accuracy={in_use['val_accuracy']:.3f}"
        print(f"global_step={global_step}, SPS={sps}{labels}")
        writer.add_scalar("charts/SPS", sps, global_step)

    summary = f"done: {global_step} steps in {(time.time() - start_time) / 60:.0f} min"
    if learn_reward:
        summary += f"; {D.num_added} labels of the budget's {args.num_labels} ({num_asked} asked), in {db_path}"
    if args.save_model:
        from prefrl_utils.checkpoint import save_model

        reward_model = {}
        if learn_reward:  # fitted to the database's first `reward_labels` rows; the last (--label-buffer-size at most)
            # had these bootstrap counts
            reward_model = dict(reward_ensemble=reward_ensemble, reward_labels=fitter_state["labels"])
            reward_model["bootstrap_counts"] = fitter_state["bootstrap_counts"]
        summary += f"; model in {save_model(run_dir, args, agent, **reward_model)}"
    print(summary)
    if human is not None:
        human.close(f"The run has ended: {global_step} steps, {D.num_added} labels of the budget's {args.num_labels}")
    if trainer is not None:
        trainer.process.terminate()
    envs.close()
    writer.close()
