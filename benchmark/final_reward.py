"""Diagnostic behind the README's Results: what a finished Hopper run's final policy earns, and what its reward
ensemble pays it. Rolls out the stochastic policy of a run's last checkpoint (written before each iteration: one
iteration, 2,048 steps by default, before the end) and fits r̂ ≈ slope · (oracle + offset) over the steps where the
Hopper is alive; `1 + offset` is r̂'s reward of living in the oracle's units (the oracle pays +1 a step while
healthy), which decides whether ending the episode pays against the absorbing state's 0. Also prints what r̂ pays
for the policy's own action noise (`noise_bonus`): the oracle pays nothing for it. With `--episodes N` it also plays
N whole episodes of the standard env with the stochastic policy (`stochastic_return`): the issue's measure, the
true return of training episodes, from more episodes than the last 10 of a run; `--action-std` replaces the
policy's own noise. PPO's checkpoints (`--reward-source env`) have no reward ensemble: only the episodes are played.

    python benchmark/final_reward.py benchmark/work/rerun/Hopper-v5__pref1400__1/runs/*/checkpoint.pt
    python benchmark/final_reward.py benchmark/work/rerun/Hopper-v5__*/runs/*/checkpoint.pt --steps 0 --episodes 50
"""

import dataclasses
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import tyro
from gymnasium.wrappers.utils import RunningMeanStd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import prefppo_continuous as prefppo  # noqa: E402
from prefrl_utils import fail  # noqa: E402
from prefrl_utils.checks import check_ranges  # noqa: E402


def saved_obs_rms(obs_rms) -> RunningMeanStd:
    """The policy's observation statistics of a checkpoint or --save-model file; a file of before 2026-12-18 keeps
    them as a dict."""
    if not isinstance(obs_rms, dict):
        return obs_rms
    statistics = RunningMeanStd(shape=obs_rms["mean"].shape)
    statistics.mean, statistics.var, statistics.count = (obs_rms[k] for k in ("mean", "var", "count"))
    return statistics


def saved_reward_ensemble(model: dict, obs_dim: int, act_dim: int) -> prefppo.RewardEnsemble:
    """The reward ensemble of a checkpoint or --save-model file, in eval mode, its last normalisation included. One
    saved before the reward model saw the squared actions (commit e53840f) does not fit it: a one-line error."""
    if len(model["reward_ensemble"]["input_mean"]) == obs_dim + act_dim:  # (o, a), not (o, a, a²)
        sys.exit(
            "this reward model saw (o, a), before commit e53840f gave it a² too: read it with the scripts of that "
            "commit's parent (git worktree add /tmp/oa e53840f~1)"
        )
    reward_ensemble = prefppo.RewardEnsemble(obs_dim, act_dim, model["args"]["ensemble_size"], 0.0)
    reward_ensemble.load_state_dict(model["reward_ensemble"])
    return reward_ensemble.eval()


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


def stochastic_return(agent, obs_rms, env_id: str, episodes: int, action_std=None, seed: int = 0):
    """True returns and lengths of whole standard-env episodes played by the stochastic policy, as in training:
    actions μ + σε with the policy's σ (or `action_std`), clipped by the env's ClipAction."""
    env = prefppo.make_env(env_id, 0, False, "final_reward", False)()
    log_std = (
        agent.actor_logstd.detach() if action_std is None else torch.full_like(agent.actor_logstd, action_std).log()
    )
    torch.manual_seed(seed)
    returns, lengths = [], []
    for episode in range(episodes):
        raw_obs, _ = env.reset(seed=seed + episode)
        total, length, done = 0.0, 0, False
        while not done:
            with torch.no_grad():
                policy_obs = torch.tensor(prefppo.normalize_obs(raw_obs[None], obs_rms), dtype=torch.float32)
                mean_action = agent.actor_mean(policy_obs)
                action = mean_action + log_std.exp() * torch.randn_like(mean_action)
            raw_obs, reward, terminated, truncated, _ = env.step(action[0].numpy())
            total, length, done = total + float(reward), length + 1, terminated or truncated
        returns.append(total)
        lengths.append(length)
    env.close()
    return np.array(returns), np.array(lengths)


@dataclasses.dataclass
class Args:
    checkpoints: tyro.conf.Positional[tuple[Path, ...]]
    """runs' runs/<run>/checkpoint.pt, or the final <run>/*.cleanrl_model"""
    steps: int = 8000
    """steps of the final policy to fit r̂ on (0: none)"""
    episodes: int = 0
    """whole standard-env episodes to play (0: none)"""
    action_std: float | None = None
    """the episodes' action std (default: the policy's)"""


if __name__ == "__main__":
    options = tyro.cli(Args, description=__doc__.split("\n\n")[0])
    if not options.checkpoints:
        fail("give one or more runs' runs/<run>/checkpoint.pt or <run>/*.cleanrl_model files")
    check_ranges(options, {"steps": "[0, inf)", "episodes": "[0, inf)", "action_std": "(0, inf)"})
    if missing := [str(path) for path in options.checkpoints if not path.is_file()]:
        fail(f"no such checkpoint: {', '.join(missing)}")
    torch.set_num_threads(1)
    for path in options.checkpoints:
        checkpoint = torch.load(path, weights_only=False, map_location="cpu")
        checkpoint["obs_rms"] = saved_obs_rms(checkpoint["obs_rms"])
        env_id = checkpoint["args"]["env_id"]
        envs = gym.vector.SyncVectorEnv(
            [prefppo.make_env(env_id, 0, False, "final_reward", False, oracle_reward=True)],
            autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
        )
        agent = prefppo.Agent(envs)
        agent.load_state_dict(checkpoint["agent"])
        action_std = agent.actor_logstd.detach().exp()
        if options.episodes:
            returns, lengths = stochastic_return(
                agent, checkpoint["obs_rms"], env_id, options.episodes, options.action_std
            )
            played_at = "" if options.action_std is None else f", played at {options.action_std}"
            print(f"{path}: {options.episodes} episodes of the stochastic policy (action std "
                  f"{action_std.mean():.2f}{played_at}): "
                  f"true return {returns.mean():.0f} ± {returns.std(ddof=1) / np.sqrt(len(returns)):.0f}, "
                  f"{(lengths < 200).sum()} end within 200 steps")  # fmt: skip
        if not options.steps or "reward_ensemble" not in checkpoint:
            continue
        obs_dim, act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
        reward_ensemble = saved_reward_ensemble(checkpoint, obs_dim, act_dim)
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
        bonus = noise_bonus(reward_ensemble, obs[~fell], torch.tensor(mean_actions[~fell]), action_std) / slope
        print(f"{path}: {fell.sum()} falls in {options.steps} steps; alive steps: correlation "
              f"{correlation:.3f}, r̂ = {slope:.3f} × (oracle {offset:+.2f}), "
              f"living worth {1 + offset:.2f} a step (the oracle's: 1); action std {action_std.mean():.2f}, "
              f"r̂ pays its noise {bonus:+.4f} a step (the oracle's: 0)")  # fmt: skip
