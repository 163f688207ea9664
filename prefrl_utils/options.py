"""The flags of the optional features, which each script's `Args` inherits, so that `--help` lists them all:
`OptionalArgs` prefppo_continuous.py's, `AtariOptionalArgs` prefa2c_atari.py's, both with the flags they share."""

from dataclasses import dataclass
from typing import Literal


@dataclass
class SharedOptionalArgs:
    resume: str | None = None
    """continue a stopped or killed run from its folder `runs/<run_name>`, with that run's arguments"""
    diverse_multiplier: int = 5
    """with `diverse`: the top-variance pairs kept per query asked, from which k-center picks (B-Pref: half of them)"""
    reward_loss: Literal["comparison", "regression"] = "comparison"
    """`comparison`: Bradley-Terry on the labels; `regression`: MSE to the segments' true returns (Sec. 3.3 "target")"""

    # Simulated teachers of B-Pref (Lee et al. 2021): overrides of the --teacher preset's parameters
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


@dataclass
class OptionalArgs(SharedOptionalArgs):
    eval_episodes: int = 10
    """episodes of the standard env run with the final deterministic policy (0 skips the evaluation)"""

    # Offline data: queries cut from recorded trajectories, some of known reward (format in prefrl_utils/README.md)
    offline_dataset: str | None = None
    """npz file of trajectories: the initial labels are asked on its segments instead of on random-policy rollouts"""
    anchor_fraction: float = 0.0
    """with --offline-dataset: share of its episodes whose true rewards the reward model is told (anchor segments)"""
    save_dataset: str | None = None
    """write every step of this run (raw obs, executed actions, reward paid, episode ends) to this npz file"""


@dataclass
class AtariOptionalArgs(SharedOptionalArgs):
    checkpoint_interval: float = 60.0
    """seconds between two checkpoints for `--resume` during RL (an A2C iteration takes milliseconds)"""


def uses_bpref(args) -> bool:
    """Whether a B-Pref teacher answers: a preset other than the paper's oracle, or one of its parameters given."""
    given = [args.teacher_beta, args.teacher_gamma, args.teacher_eps, args.teacher_skip, args.teacher_equal]
    return args.teacher not in ("oracle", "human") or any(value is not None for value in given)
