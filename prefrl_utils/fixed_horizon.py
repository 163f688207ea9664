"""`--fixed-horizon`: the paper's fixed-horizon episodes (App. A: a done signal leaks reward information). The env
keeps running when unhealthy, termination is hidden, and each episode reports the standard env's return, up to where
that env would have ended, for comparison with published PPO numbers. Not the default: it cost PPO itself most of
Hopper's return, 572 against 2853 (benchmark/NOTEBOOK.md)."""

import gymnasium as gym


def make_unending(env_id: str, **kwargs) -> gym.Env:
    """The env, kept running when unhealthy where it has that switch."""
    try:
        return gym.make(env_id, terminate_when_unhealthy=False, **kwargs)
    except TypeError:  # HalfCheetah, Swimmer, ...: nothing to switch off, FixedHorizon hides the rest
        return gym.make(env_id, **kwargs)


class FixedHorizon(gym.Wrapper):
    """Hides termination; at the time limit, reports the standard env's return and length in `info`."""

    def reset(self, **kwargs):
        self.standard_return, self.standard_length, self.standard_done = 0.0, 0, False
        return self.env.reset(**kwargs)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if not self.standard_done:
            self.standard_return += float(reward)
            self.standard_length += 1
            self.standard_done = terminated or not getattr(self.env.unwrapped, "is_healthy", True)
        if truncated:
            info["standard_return"], info["standard_length"] = self.standard_return, self.standard_length
        return obs, reward, False, truncated, info
