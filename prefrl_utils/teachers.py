"""B-Pref's simulated teachers (Lee et al. 2021, Sec. 3.2): noisy synthetic raters for `--teacher`, applied to the
true per-step rewards of the queried pairs. With the oracle's parameters they are the paper's oracle."""

import math

import torch

from prefrl_utils import fail
from prefrl_utils.options import uses_bpref

# the parameters of `bpref_label`: rationality beta (inf: deterministic), myopia gamma, mistake eps, and the skip and
# equal thresholds as fractions of a typical segment return
ORACLE = {"beta": math.inf, "gamma": 1.0, "eps": 0.0, "skip": 0.0, "equal": 0.0}
TEACHERS = {
    "oracle": ORACLE,
    "stoc": {**ORACLE, "beta": 1.0},
    "mistake": {**ORACLE, "eps": 0.1},
    "skip": {**ORACLE, "skip": 0.1},
    "equal": {**ORACLE, "equal": 0.1},
    "myopic": {**ORACLE, "gamma": 0.9},
}


def teacher_params(args) -> dict[str, float]:
    """The preset of `--teacher`, overridden by the `--teacher-*` flags given."""
    preset = TEACHERS.get(args.teacher, ORACLE)
    given = {name: getattr(args, f"teacher_{name}") for name in ORACLE}
    return {name: preset[name] if value is None else value for name, value in given.items()}


def typical_return(step_rewards, segment_length: int) -> float:
    """A segment's true return at the mean of `step_rewards`, a pool's true rewards per step: B-Pref's scale of its
    teachers' thresholds (its mean episode return x L / episode length)."""
    return step_rewards.mean().item() * segment_length


def bpref_teacher(args):
    """The teacher of `--teacher` and the `--teacher-*` flags, called as the scripts' `oracle_teacher` is: on the
    picked pairs' true per-step rewards and the pool, whose `step_rewards()` scale its thresholds."""

    def label(queries, pool):
        typical = typical_return(pool.step_rewards(), pool.segment_length)
        return bpref_label(queries.rewards, typical, **teacher_params(args))

    return label


def chosen_teacher(args, store, clips, make_renderer=None):
    """The teacher of `--teacher` where it is not the paper's oracle, called as the scripts' `oracle_teacher` is, and
    the human's labeling page (None for a simulated teacher): a B-Pref preset, or the human, whose clips are drawn
    from what `clips(queries)` gives by what `make_renderer()` makes (`human_teacher.start`) and whose answers go to
    the preference database `store`."""
    if args.teacher != "human":
        return bpref_teacher(args), None
    from prefrl_utils import human_teacher

    human = human_teacher.start(args, store, make_renderer)
    return human_teacher.page_teacher(human, clips), human


def check_args(args):
    """A one-line error for what only the oracle can do (the parameters' ranges: checks.FLAG_RANGES, the presets'
    values are in them)."""
    if args.reward_loss == "regression" and (args.teacher != "oracle" or uses_bpref(args)):
        fail("--reward-loss regression fits the true segment returns, which only the oracle teacher gives")


def bpref_label(seg_rewards, typical_return, beta, gamma, eps, skip, equal):
    """B-Pref's simulated teacher on the true per-step rewards of the pairs, (n, 2, L), in its order: skip, equal,
    myopia, rationality, mistake. With the oracle's parameters it is the paper's oracle and draws no random numbers.
    Returns mu = P(first preferred) of the answered queries, and which of the n were answered (not skipped)."""
    returns = seg_rewards.sum(-1)
    # B-Pref's thresholds: the fraction times a typical segment's return; a threshold <= 0 skips nothing
    skip_threshold, equal_threshold = skip * typical_return, equal * typical_return
    answered = returns.max(1).values > skip_threshold if skip_threshold > 0 else torch.ones(len(returns), dtype=bool)
    equally_good = (returns[:, 0] - returns[:, 1]).abs() < equal_threshold  # on the undiscounted returns, as B-Pref
    if gamma < 1:  # the myopic teacher weighs recent steps more: the last step 1, the first gamma^(L-1)
        steps = seg_rewards.shape[-1]
        returns = (seg_rewards * gamma ** torch.arange(steps - 1, -1, -1, dtype=seg_rewards.dtype)).sum(-1)
    first_ahead = returns[:, 0] - returns[:, 1]
    if math.isinf(beta):  # the oracle: the higher return wins, equal returns give 0.5
        mu = (torch.sign(first_ahead) + 1) / 2
    else:  # a Bradley-Terry rater: the better segment wins more often the larger the gap
        mu = torch.bernoulli(torch.sigmoid(beta * first_ahead))
    if eps > 0:
        mu = torch.where(torch.rand(len(mu)) < eps, 1 - mu, mu)
    mu = torch.where(equally_good, 0.5, mu)
    return mu[answered], answered
