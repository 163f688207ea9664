"""What a saved PrefA2C reward model says where the game scores: the saved policy plays `--num-envs` games for
`--steps` agent steps (hidden episode ends, as in training); every step is scored by r̂ as A2C gets it (normalised
by the model's saved statistics, before the 0.05 scale). Prints r̂ around the points won and lost, the correlation
of r̂ with the score per step and per 25-step segment, and the accuracy of r̂ on random pairs of those segments
whose scores differ. A per-step correlation near 0 can hide a reward that ranks segments well: Pong's score changes
on 1 step in about 60, and r̂ may give the credit a few steps early."""

import dataclasses
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
import tyro

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import prefa2c_atari as prefa2c  # noqa: E402


@dataclasses.dataclass
class Args:
    model: str
    """a `prefa2c_atari.cleanrl_model` of a preference run (--save-model)"""
    steps: int = 1500
    """agent steps per game"""
    num_envs: int = 4
    """games played side by side"""
    windows: tuple[int, ...] = (1, 5, 10, 25)
    """steps up to a point over which r̂ is averaged"""
    seed: int = 7
    """seed of the games"""


def reward_at_points(args: Args) -> dict:
    torch.set_num_threads(1)
    model = torch.load(args.model, weights_only=False)
    fields = {field.name for field in dataclasses.fields(prefa2c.Args)}
    run_args = prefa2c.Args(**{name: value for name, value in model["args"].items() if name in fields})
    envs = gym.vector.SyncVectorEnv(
        [prefa2c.make_env(run_args.env_id, i, False, "", True) for i in range(args.num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    agent = prefa2c.Agent(envs)
    agent.load_state_dict(model["agent"])
    reward_ensemble = prefa2c.RewardEnsemble(run_args.ensemble_size, run_args.reward_dropout)
    reward_ensemble.load_state_dict(model["reward_ensemble"])
    reward_ensemble.eval()

    next_obs, _ = envs.reset(seed=args.seed)
    learned, scores = [], []
    for _ in range(args.steps):
        obs = torch.tensor(next_obs)
        with torch.no_grad():
            action, _, _, _ = agent.get_action_and_value(obs)
            learned.append(reward_ensemble(obs).numpy())
        next_obs, score, _, _, _ = envs.step(action.numpy())
        scores.append(score)
    learned, scores = np.array(learned), np.array(scores)  # (T, E)

    result = {"points_won": int((scores > 0).sum()), "points_lost": int((scores < 0).sum())}
    result["step_correlation"] = np.corrcoef(learned.ravel(), scores.ravel())[0, 1]
    print(f"{args.steps * args.num_envs} steps, points won {result['points_won']}, lost {result['points_lost']}")
    print(
        f"r̂ per step: mean {learned.mean():+.3f}, std {learned.std():.3f}; correlation with the score per step "
        f"{result['step_correlation']:.3f}"
    )
    for window in args.windows:
        step, env = np.nonzero(scores)
        keep = step >= window
        before = np.array(
            [learned[t - window + 1 : t + 1, e].mean() for t, e in zip(step[keep], env[keep], strict=True)]
        )
        won = scores[step[keep], env[keep]] > 0
        result[f"won_{window}"], result[f"lost_{window}"] = before[won].mean(), before[~won].mean()
        print(f"mean r̂ over the {window} steps up to a point: won {result[f'won_{window}']:+.3f}, ", end="")
        print(f"lost {result[f'lost_{window}']:+.3f}")

    length = run_args.segment_length
    starts = [(t, e) for e in range(args.num_envs) for t in range(0, args.steps - length, 5)]
    segment_learned = np.array([learned[t : t + length, e].sum() for t, e in starts])
    segment_scores = np.array([scores[t : t + length, e].sum() for t, e in starts])
    result["segment_correlation"] = np.corrcoef(segment_learned, segment_scores)[0, 1]
    first, second = np.random.default_rng(args.seed).integers(len(starts), size=(2, 20000))
    decided = segment_scores[first] != segment_scores[second]
    agree = (segment_learned[first] > segment_learned[second]) == (segment_scores[first] > segment_scores[second])
    result["pair_accuracy"] = agree[decided].mean()
    print(
        f"{length}-step segments: correlation {result['segment_correlation']:.3f}; accuracy on pairs whose scores "
        f"differ {result['pair_accuracy']:.3f} ({decided.mean():.0%} of pairs)"
    )
    return result


if __name__ == "__main__":
    reward_at_points(tyro.cli(Args))
