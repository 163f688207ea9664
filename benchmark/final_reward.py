"""Diagnostic behind the README's "One session, one install": what a finished Hopper run's reward ensemble pays its
final policy. Rolls out the stochastic policy of a run's last checkpoint (written before each iteration: one
iteration, 2,048 steps by default, before the end) and fits r̂ ≈ slope · (oracle + offset) over the steps where the
Hopper is alive; `1 + offset` is r̂'s reward of living in the oracle's units (the oracle pays +1 a step while
healthy), which decides whether ending the episode pays against the absorbing state's 0. Also prints what r̂ pays
for the policy's own action noise (`noise_bonus`): the oracle pays nothing for it.

    python benchmark/final_reward.py benchmark/work/rerun/Hopper-v5__pref1400__1/runs/*/checkpoint.pt
"""

import argparse
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import prefppo_continuous as prefppo  # noqa: E402


def affine_fit(oracle: np.ndarray, r_hat: np.ndarray) -> tuple[float, float, float]:
    """Least squares r̂ ≈ slope · (oracle + offset): slope, offset (in the oracle's units) and the correlation."""
    slope = np.cov(oracle, r_hat, bias=True)[0, 1] / oracle.var()
    offset = (r_hat.mean() - slope * oracle.mean()) / slope
    return float(slope), float(offset), float(np.corrcoef(oracle, r_hat)[0, 1])


def noise_bonus(reward_fn, obs, mean_actions, action_std, draws=16):
    """Mean over the steps of E[r̂(s, clip(μ + σε))] − r̂(s, clip(μ)), ε ~ N(0, 1): what r̂ pays for acting noisily."""
    noisy_actions = (mean_actions + action_std * torch.randn(draws, *mean_actions.shape)).clamp(-1, 1)
    with torch.no_grad():
        noisy = reward_fn(obs.expand(draws, *obs.shape), noisy_actions).mean(0)  # all draws in one batched call
        return float((noisy - reward_fn(obs, mean_actions.clamp(-1, 1))).mean())


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", nargs="+", type=Path, help="runs' runs/<run>/checkpoint.pt")
    parser.add_argument("--steps", type=int, default=8000, help="steps of the final policy to look at")
    options = parser.parse_args()
    torch.set_num_threads(1)
    for path in options.checkpoints:
        checkpoint = torch.load(path, weights_only=False, map_location="cpu")
        env_id = checkpoint["args"]["env_id"]
        envs = gym.vector.SyncVectorEnv(
            [prefppo.make_env(env_id, 0, False, "final_reward", False, oracle_reward=True)],
            autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
        )
        agent = prefppo.Agent(envs)
        agent.load_state_dict(checkpoint["agent"])
        obs_dim, act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
        reward_ensemble = prefppo.RewardEnsemble(obs_dim, act_dim, checkpoint["args"]["ensemble_size"], 0.0).eval()
        reward_ensemble.load_state_dict(checkpoint["reward_ensemble"])  # its last normalisation included
        torch.manual_seed(0)
        raw_obs, _ = envs.reset(seed=12345)
        steps = []
        for _ in range(options.steps):
            with torch.no_grad():
                policy_obs = torch.tensor(prefppo.normalize_obs(raw_obs, checkpoint["obs_rms"]), dtype=torch.float32)
                action = agent.get_action_and_value(policy_obs)[0].clamp(-1, 1)  # what the env's ClipAction executes
                mean_action = agent.actor_mean(policy_obs)
            next_raw_obs, oracle, terminated, _, _ = envs.step(action.numpy())
            steps.append((raw_obs[0], action[0].numpy(), mean_action[0].numpy(), oracle[0], terminated[0]))
            raw_obs = next_raw_obs
        obs, actions, mean_actions, oracle, fell = (np.array(x) for x in zip(*steps, strict=True))
        obs = torch.tensor(obs, dtype=torch.float32)
        with torch.no_grad():
            r_hat = reward_ensemble(obs, torch.tensor(actions)).numpy()
        slope, offset, correlation = affine_fit(oracle[~fell], r_hat[~fell])
        action_std = agent.actor_logstd.detach().exp()
        bonus = noise_bonus(reward_ensemble, obs[~fell], torch.tensor(mean_actions[~fell]), action_std) / slope
        print(f"{path}: {fell.sum()} falls in {options.steps} steps; alive steps: correlation "
              f"{correlation:.3f}, r̂ = {slope:.3f} × (oracle {offset:+.2f}), "
              f"living worth {1 + offset:.2f} a step (the oracle's: 1); action std {action_std.mean():.2f}, "
              f"r̂ pays its noise {bonus:+.4f} a step (the oracle's: 0)")  # fmt: skip
