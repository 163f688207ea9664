"""Does a PrefPPO run's r̂ know a better policy when it sees one? Scores the steps of other runs' final stochastic
policies (their --save-model files, `--policies`) with one preference run's reward ensemble (`--reward-model`, its
saved normalisation), beside their true reward. If r̂ ranks a better policy (PPO's) above the run's own, the run's
shortfall is not in its reward but in what PPO made of it (issue 22: Swimmer)."""

import dataclasses
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from action_noise_cost import load_model  # noqa: E402

import prefppo_continuous as prefppo  # noqa: E402


@dataclasses.dataclass
class Args:
    reward_model: str
    """the `prefppo_continuous.cleanrl_model` of the preference run whose r̂ scores"""
    policies: tuple[str, ...]
    """`prefppo_continuous.cleanrl_model` files of the same env whose final policies play"""
    episodes: int = 3
    """episodes per policy"""
    seed: int = 200
    """seed of the episodes"""


def cross_policy_reward(args: Args) -> dict[str, tuple[float, float]]:
    """Per policy: the true reward and r̂ per step, averaged over its episodes."""
    torch.set_num_threads(1)
    run_args, _, reward_ensemble, _ = load_model(args.reward_model)
    env = gym.make(run_args.env_id)
    low, high = env.action_space.low, env.action_space.high
    scores = {}
    for path in args.policies:
        _, agent, _, obs_rms = load_model(path)
        raw_obs_seen, actions_seen, true_rewards = [], [], []
        for episode in range(args.episodes):
            raw_obs, _ = env.reset(seed=args.seed + episode)
            done = False
            while not done:
                obs = torch.tensor(prefppo.normalize_obs(raw_obs, obs_rms), dtype=torch.float32)[None]
                with torch.no_grad():
                    action = np.clip(agent.get_action_and_value(obs)[0][0].numpy(), low, high)
                raw_obs_seen.append(raw_obs)
                actions_seen.append(action)
                raw_obs, reward, terminated, truncated, _ = env.step(action)
                true_rewards.append(reward)
                done = terminated or truncated
        with torch.no_grad():
            steps = torch.tensor(np.array(raw_obs_seen), dtype=torch.float32)
            learned = reward_ensemble(steps, torch.tensor(np.array(actions_seen), dtype=torch.float32)).mean().item()
        scores[path] = (float(np.mean(true_rewards)), learned)
        print(f"{path}: true reward {np.mean(true_rewards):.4f} a step, r̂ {learned:+.3f} a step")
    return scores


if __name__ == "__main__":
    cross_policy_reward(tyro.cli(Args))
