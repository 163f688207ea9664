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
from action_noise_cost import load_model, play  # noqa: E402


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
    torch.manual_seed(args.seed)  # the policies' action noise
    run_args, _, reward_ensemble, _ = load_model(args.reward_model)
    env = gym.make(run_args.env_id)
    scores = {}
    for path in args.policies:
        _, agent, _, obs_rms = load_model(path)
        steps = list(play(env, agent, obs_rms, args.episodes, args.seed))
        raw_obs_seen, actions_seen = [step["raw_obs"] for step in steps], [step["action"] for step in steps]
        true_rewards = [step["reward"] for step in steps]
        with torch.no_grad():
            obs = torch.tensor(np.array(raw_obs_seen), dtype=torch.float32)
            learned = reward_ensemble(obs, torch.tensor(np.array(actions_seen), dtype=torch.float32)).mean().item()
        scores[path] = (float(np.mean(true_rewards)), learned)
        print(f"{path}: true reward {np.mean(true_rewards):.4f} a step, r̂ {learned:+.3f} a step")
    return scores


if __name__ == "__main__":
    cross_policy_reward(tyro.cli(Args))
