"""How many pre-training epochs the Atari reward model needs: the script's own pieces (env, pool, oracle, RewardFitter)
on random-policy play, held-out accuracy per epoch and the accuracy on fresh pairs, with the time per epoch.

    OMP_NUM_THREADS=1 python benchmark/atari_pretraining.py --env-id PongNoFrameskip-v4 --labels 500 --epochs 40
"""

import sys
import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
from prefa2c_atari import (  # noqa: E402
    Args,
    Preferences,
    RewardFitter,
    SegmentPool,
    make_env,
    oracle_end_penalty,
    oracle_label,
    oracle_rewards,
    preference_store,
)


@dataclass
class Options:
    env_id: str = "PongNoFrameskip-v4"
    """the Atari game"""
    labels: int = 500
    """oracle labels on random-policy segments (App. A.2: 500)"""
    epochs: int = 40
    """pre-training epochs to run"""
    fresh_pairs: int = 500
    """fresh random-policy pairs, never trained on, for the accuracy of each epoch's model"""
    seed: int = 0
    """seed"""
    db: str = "/tmp/atari_pretraining.sqlite"
    """where the labels go (overwritten)"""


def random_play(env_id, num_envs, steps_per_env, pool, seed):
    envs = gym.vector.SyncVectorEnv([make_env(env_id, i, False, "pretraining", True) for i in range(num_envs)],
                                    autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)  # fmt: skip
    obs, _ = envs.reset(seed=seed)
    envs.action_space.seed(seed)
    for _ in range(steps_per_env // 5):
        rollout = {"obs": [], "actions": [], "rewards": [], "ends": []}
        for _ in range(5):
            actions = envs.action_space.sample()
            rollout["obs"].append(obs)
            rollout["actions"].append(actions)
            obs, reward, _, _, infos = envs.step(actions)
            final_info = infos.get("final_info", infos)
            rollout["rewards"].append(reward)
            rollout["ends"].append(final_info.get("_episode", np.zeros(num_envs, dtype=bool)))
        pool.add(*(torch.tensor(np.array(rollout[k])) for k in ["obs", "actions", "rewards", "ends"]),
                 torch.zeros(1, 5, num_envs))  # fmt: skip
    envs.close()


if __name__ == "__main__":
    options = tyro.cli(Options)
    torch.manual_seed(options.seed)
    args = Args(env_id=options.env_id)
    game = gym.spec(args.env_id).kwargs["game"]
    penalty = oracle_end_penalty(args.env_id, args.episode_end_penalty)
    total_pairs = options.labels + options.fresh_pairs
    pool = SegmentPool(4 * total_pairs * args.segment_length, args.num_envs, args.segment_length, 1)
    random_play(args.env_id, args.num_envs, pool.capacity, pool, options.seed)
    frames, actions, rewards, ends = pool.cut(pool.sample_pairs(total_pairs))
    returns = oracle_rewards(rewards, ends, penalty).sum(-1)
    mu = oracle_label(returns)
    Path(options.db).unlink(missing_ok=True)
    store = preference_store(options.db, args.segment_length, game)
    db = Preferences(args.label_buffer_size, args.segment_length, args.ensemble_size, store)
    train = slice(0, options.labels)
    db.add(frames[train], actions[train], mu[train], returns[train])
    fresh_frames, fresh_mu = frames[options.labels :], mu[options.labels :]
    decided = fresh_mu != 0.5
    print(f"{options.env_id}: {options.labels} labels, {(mu[train] != 0.5).float().mean():.2f} of them decided; "
          f"{int(decided.sum())} decided fresh pairs", flush=True)  # fmt: skip
    fitter = RewardFitter(db, args, "cpu")
    for epoch in range(1, options.epochs + 1):
        start = time.time()
        fitter.train_epoch()
        seconds = time.time() - start
        fitter.reward_ensemble.eval()
        with torch.no_grad():
            ensemble = fitter.reward_ensemble
            fresh = torch.cat([ensemble.segment_returns(batch).mean(0) for batch in fresh_frames.split(16)])
        fresh_accuracy = ((fresh[:, 0] > fresh[:, 1]).float() == fresh_mu)[decided].float().mean()
        print(f"epoch {epoch}: held-out accuracy {fitter.stats['val_accuracy'].nanmean():.3f}, fresh pairs "
              f"{fresh_accuracy:.3f}, val/train loss {fitter.stats['val_loss'].mean():.3f}/"
              f"{fitter.stats['train_loss'].mean():.3f}, {seconds:.0f} s", flush=True)  # fmt: skip
