"""Offline data: `--save-dataset` writes every step of a run; `--offline-dataset` asks the initial labels on a
dataset's segments instead of on random-policy rollouts; `--anchor-fraction` tells the reward model the true returns
of some of its episodes (anchor segments). The file: an .npz archive, one row per step, episodes one after another
(prefrl_utils/README.md)."""

import math

import gymnasium as gym
import numpy as np
import torch

from prefrl_utils import fail

DATASET_FIELDS = {"observations": 2, "actions": 2, "rewards": 1, "episode_ends": 1}  # name: number of dimensions


def check_args(args):
    if not 0 <= args.anchor_fraction < 1 or (args.anchor_fraction and not args.offline_dataset):
        fail(f"--anchor-fraction {args.anchor_fraction} needs --offline-dataset and must be in [0, 1)")
    if args.teacher == "human" and args.offline_dataset:
        fail("--teacher human needs clips, drawn from simulator states that an --offline-dataset does not hold")


class Recorder:
    """`--save-dataset`: keeps the run's rollouts, then writes them."""

    def __init__(self, path: str):
        self.path, self.rollouts = path, []

    def add(self, raw_obs, actions, rewards, episode_ends):
        self.rollouts.append([x.cpu().clone() for x in (raw_obs, actions, rewards, episode_ends)])

    def save(self):
        raw_obs, actions, rewards, episode_ends = (torch.cat(column) for column in zip(*self.rollouts, strict=True))
        save_dataset(self.path, raw_obs, actions, rewards, episode_ends)
        print(f"dataset of {raw_obs.shape[:2].numel()} steps saved to {self.path}")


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


def offline_pools(dataset, segment_length: int, anchor_fraction: float, make_pool):
    """The dataset's segments, as a pool of segments to learn about and one of anchors (`make_pool(num_rollouts,
    segment_length)` makes an empty one): a random anchor_fraction of the episodes whose rewards are all known.
    Episodes with a NaN reward are left out: a synthetic teacher needs it."""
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
        steps, pool = chosen[episode], make_pool(1, segment_length)
        if steps.sum() >= segment_length:
            obs, actions, rewards, ends = (dataset[name][steps].unsqueeze(1) for name in DATASET_FIELDS)
            pool.add(obs, actions, rewards, torch.zeros(len(obs), 1, 0), ends)  # no simulator states: no clips
        pools.append(pool if pool.num_segments() else None)
    if pools[0] is None or (anchor_fraction > 0 and pools[1] is None):
        fail(f"no episode of known reward in the dataset is {segment_length} steps long (--segment-length)")
    return pools


def initial_pool(dataset, segment_length: int, anchor_fraction: float, make_pool):
    """Where the initial labels are asked instead of the random policy's rollouts: the dataset's segments, each paired
    with an anchor where `anchor_fraction` is given."""
    pool, anchor_pool = offline_pools(dataset, segment_length, anchor_fraction, make_pool)
    return pool if anchor_pool is None else AnchoredPool(pool, anchor_pool)


class AnchoredPool:
    """The dataset's pool whose pairs are `anchored_pairs`, drawn as a SegmentPool's are; the script tells the reward
    model their `anchor_returns`."""

    def __init__(self, pool, anchor_pool):
        self.pool, self.anchor_pool = pool, anchor_pool

    def __getattr__(self, name):  # steps, step_rewards, segment_length: the dataset pool's
        return getattr(self.pool, name)

    def sample_pairs(self, num_pairs: int):
        return anchored_pairs(self.pool, self.anchor_pool, num_pairs)


def sample_segments(pool, num: int):
    """Uniform over the pool's valid segments."""
    return pool.cut(torch.randint(pool.num_segments(), (num,)))


def anchored_pairs(pool, anchor_pool, num_pairs: int):
    """Candidate pairs whose second segment is an anchor: a segment of the pool against one of known return."""
    segments, anchors = sample_segments(pool, num_pairs), sample_segments(anchor_pool, num_pairs)
    return type(segments)(*(torch.stack(pair, 1) for pair in zip(segments, anchors, strict=True)))


def anchor_returns(true_returns):
    """The returns the reward model is told, (n, 2): the second segment's of each anchored pair, NaN the first's."""
    known = torch.full_like(true_returns, math.nan)
    known[:, 1] = true_returns[:, 1]
    return known
