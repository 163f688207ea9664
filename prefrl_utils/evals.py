"""The final policy's evaluation (`--eval-episodes`), as cleanrl_utils.evals: true returns on the standard env, with
its own termination, so that the numbers compare with published PPO tables."""

import gymnasium as gym
import numpy as np
import torch


def evaluate(policy, env_id: str, episodes: int, seed: int) -> list[float]:
    """Returns of `policy` (raw observation -> action, deterministic) over `episodes` episodes."""
    env = gym.wrappers.ClipAction(gym.make(env_id))
    returns = []
    for episode in range(episodes):
        raw_obs, _ = env.reset(seed=seed + episode)
        episode_return, done = 0.0, False
        while not done:
            raw_obs, reward, terminated, truncated, _ = env.step(policy(raw_obs))
            episode_return += float(reward)
            done = terminated or truncated
        returns.append(episode_return)
    env.close()
    return returns


def evaluate_agent(agent, normalize, args, device, writer) -> list[float]:
    """The final deterministic policy (the action's mean) over `--eval-episodes` episodes, printed and logged as
    `eval/episodic_return`; their returns."""

    def policy(raw_obs):
        with torch.no_grad():
            obs = torch.tensor(normalize(raw_obs), dtype=torch.float32, device=device)
            return agent.actor_mean(obs[None])[0].cpu().numpy()

    eval_returns = evaluate(policy, args.env_id, args.eval_episodes, args.seed + 10_000)
    print(
        f"eval: true return over {args.eval_episodes} episodes of the standard env, "
        f"mean={np.mean(eval_returns):.1f} std={np.std(eval_returns):.1f}"
    )
    for episode, episode_return in enumerate(eval_returns):
        writer.add_scalar("eval/episodic_return", episode_return, episode)
    return eval_returns
