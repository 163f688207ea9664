"""What the policy's action noise costs under the learned reward and under the true reward, for a PrefPPO model saved
with --save-model (issue 22, item 5: does r̂ punish exploration more than the task does, so that PrefPPO's policy
shrinks its noise?). The final stochastic policy plays `--episodes` episodes; at `--states` of the visited states the
mean action's step is compared with noisy steps (mu + s * eps, `--draws` draws per noise level s), under r̂(o, a)
and under the true reward of the same transition, replayed from the saved simulator state. Each change is in units
of that reward's std over the visited steps (r̂ is normalised; the true reward is not)."""

import dataclasses
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from final_reward import saved_obs_rms, saved_reward_ensemble  # noqa: E402

import prefppo_continuous as prefppo  # noqa: E402


@dataclasses.dataclass
class Args:
    model: str
    """a `prefppo_continuous.cleanrl_model` of a preference run (--save-model)"""
    episodes: int = 2
    """episodes of the final stochastic policy whose states are scored"""
    states: int = 1000
    """visited states at which noisy actions are replayed"""
    draws: int = 16
    """noisy actions per state and noise level"""
    noise: tuple[float, ...] = (0.1, 0.2, 0.43, 0.7)
    """the noise levels s (PPO's final action std on Swimmer is about 0.43)"""
    seed: int = 100
    """seed of the episodes and the draws"""


def load_model(path: str):
    """A --save-model file of prefppo_continuous.py: its arguments, policy, reward ensemble (None for PPO's) and the
    policy's observation statistics."""
    model = torch.load(path, weights_only=False)
    fields = {field.name for field in dataclasses.fields(prefppo.Args)}
    run_args = prefppo.Args(**{name: value for name, value in model["args"].items() if name in fields})
    envs = gym.vector.SyncVectorEnv([lambda: gym.make(run_args.env_id)])
    obs_dim, act_dim = envs.single_observation_space.shape[0], envs.single_action_space.shape[0]
    agent = prefppo.Agent(envs)
    agent.load_state_dict(model["agent"])
    reward_ensemble = saved_reward_ensemble(model, obs_dim, act_dim) if "reward_ensemble" in model else None
    return run_args, agent, reward_ensemble, saved_obs_rms(model["obs_rms"])


def play(env, agent, obs_rms, episodes: int, seed: int):
    """The stochastic policy's steps over whole episodes: raw obs, mean and executed action, true reward, and the
    simulator state the step starts from."""
    sim, low, high = env.unwrapped, env.action_space.low, env.action_space.high
    for episode in range(episodes):
        raw_obs, _ = env.reset(seed=seed + episode)
        done = False
        while not done:
            obs = torch.tensor(prefppo.normalize_obs(raw_obs, obs_rms), dtype=torch.float32)[None]
            with torch.no_grad():
                action = agent.get_action_and_value(obs)[0][0].numpy()
                mean_action = agent.actor_mean(obs)[0].numpy()
            step = dict(raw_obs=raw_obs.copy(), mean_action=np.clip(mean_action, low, high), qpos=sim.data.qpos.copy())
            step.update(qvel=sim.data.qvel.copy(), action=np.clip(action, low, high))
            raw_obs, reward, terminated, truncated, _ = env.step(step["action"])
            done = terminated or truncated
            yield step | dict(reward=reward)


def noise_cost(args: Args) -> dict[float, tuple[float, float]]:
    """For each noise level: the mean change of r̂ and of the true reward, each in std of its reward."""
    torch.manual_seed(args.seed)  # the policy's action noise
    run_args, agent, reward_ensemble, obs_rms = load_model(args.model)
    env = gym.make(run_args.env_id)
    sim = env.unwrapped
    low, high = env.action_space.low, env.action_space.high
    rng = np.random.default_rng(args.seed)

    visited = [  # raw obs, mean action, simulator state
        (step["raw_obs"], step["mean_action"], step["qpos"], step["qvel"])
        for step in play(env, agent, obs_rms, args.episodes, args.seed)
    ]

    def true_reward(state, action):
        sim.set_state(state[2], state[3])
        return env.step(np.clip(action, low, high))[1]

    def learned_reward(raw_obs, actions):
        with torch.no_grad():
            return reward_ensemble(torch.tensor(raw_obs, dtype=torch.float32), torch.tensor(actions)).numpy()

    picked = [visited[i] for i in rng.choice(len(visited), size=min(args.states, len(visited)), replace=False)]
    raw_obs, mean_actions = np.stack([v[0] for v in picked]), np.stack([v[1] for v in picked]).astype(np.float32)
    learned_std = learned_reward(np.stack([v[0] for v in visited]), np.stack([v[1] for v in visited])).std()
    learned_base = learned_reward(raw_obs, mean_actions)
    true_base = np.array([true_reward(state, state[1]) for state in picked])
    costs = {}
    for noise in args.noise:
        learned_change, true_change = [], []
        for _ in range(args.draws):
            actions = np.clip(mean_actions + noise * rng.standard_normal(mean_actions.shape), low, high)
            learned_change.append((learned_reward(raw_obs, actions.astype(np.float32)) - learned_base).mean())
            true_rewards = [true_reward(state, action) for state, action in zip(picked, actions, strict=True)]
            true_change.append(np.mean(true_rewards) - true_base.mean())
        costs[noise] = (np.mean(learned_change) / learned_std, np.mean(true_change) / true_base.std())
    print(f"{args.model}: {len(visited)} steps, final action std {agent.actor_logstd.exp().mean().item():.3f}")
    for noise, (learned, true) in costs.items():
        print(f"noise {noise:.2f}: r̂ {learned:+.3f} std, true reward {true:+.3f} std")
    return costs


if __name__ == "__main__":
    noise_cost(tyro.cli(Args))
