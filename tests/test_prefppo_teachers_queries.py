"""Tests of the B-Pref teachers, the diversity-constrained picker and the Sec. 3.3 ablations of prefppo_continuous.py
(issue 6), each against values known in advance."""

import math

import pytest
import torch
from conftest import assert_one_line_error

from prefppo_continuous import TEACHERS, Args, bpref_label, check_args, oracle_label

ORACLE = dict(beta=math.inf, gamma=1.0, eps=0.0, skip=0.0, equal=0.0)


def flat_segments(returns, length=4):
    """Pairs of segments (n, 2, L) whose per-step rewards are spread evenly, so that they sum to `returns` (n, 2)."""
    return returns.unsqueeze(-1).expand(*returns.shape, length) / length


def test_oracle_parameters_give_the_paper_oracle_and_draw_no_random_numbers():
    returns = torch.randn(1000, 2)
    returns[:10, 1] = returns[:10, 0]  # ties give 0.5
    state = torch.get_rng_state()
    mu, answered = bpref_label(flat_segments(returns), 10.0, **ORACLE)
    assert torch.equal(torch.get_rng_state(), state)  # default runs stay exactly as before
    assert answered.all()
    assert torch.equal(mu, oracle_label(flat_segments(returns).sum(-1)))
    assert (mu[:10] == 0.5).all()


def test_mistake_teacher_flips_a_tenth_of_the_labels():
    torch.manual_seed(0)
    returns = torch.stack([torch.arange(10_000.0), torch.zeros(10_000) - 1], 1)  # the first always better
    mu, answered = bpref_label(flat_segments(returns), 10.0, **{**ORACLE, "eps": 0.1})
    flipped = (mu == 0).float().mean().item()
    assert answered.all() and set(mu.tolist()) == {0.0, 1.0}
    assert flipped == pytest.approx(0.1, abs=0.01), flipped  # binomial std 0.003


def test_stochastic_teacher_follows_bradley_terry():
    torch.manual_seed(0)
    gap = torch.tensor([0.0, 1.0, 3.0]).repeat_interleave(10_000)
    mu, _ = bpref_label(flat_segments(torch.stack([gap, torch.zeros_like(gap)], 1)), 10.0, **{**ORACLE, "beta": 1.0})
    first_wins = mu.view(3, -1).mean(1)
    expected = torch.sigmoid(torch.tensor([0.0, 1.0, 3.0]))  # 0.5, 0.731, 0.953
    assert first_wins.tolist() == pytest.approx(expected.tolist(), abs=0.015)
    # rationality 10: nearly the oracle at a gap of 1
    mu, _ = bpref_label(flat_segments(torch.tensor([[1.0, 0.0]] * 10_000)), 10.0, **{**ORACLE, "beta": 10.0})
    assert mu.mean().item() > 0.999


def test_skip_teacher_drops_pairs_where_both_segments_are_bad():
    # typical segment return 20, skip 0.1: queries whose better segment returns no more than 2 are dropped
    returns = torch.tensor([[0.5, 1.9], [0.5, 2.1], [-5.0, 3.0], [-5.0, -4.0], [30.0, 1.0]])
    mu, answered = bpref_label(flat_segments(returns), 20.0, **{**ORACLE, "skip": 0.1})
    assert answered.tolist() == [False, True, True, False, True]
    assert mu.tolist() == [0.0, 0.0, 1.0]
    # a typical return <= 0 gives a threshold <= 0: B-Pref then skips nothing
    _, answered = bpref_label(flat_segments(returns), -20.0, **{**ORACLE, "skip": 0.1})
    assert answered.all()


def test_equal_teacher_says_equal_when_returns_are_close():
    # typical segment return 20, equal 0.1: returns closer than 2 are equally good
    returns = torch.tensor([[0.0, 1.9], [0.0, 2.1], [5.0, 3.5], [-5.0, 5.0]])
    mu, answered = bpref_label(flat_segments(returns), 20.0, **{**ORACLE, "equal": 0.1})
    assert answered.all()
    assert mu.tolist() == [0.5, 0.0, 0.5, 0.0]


def test_equal_labels_are_never_flipped_by_mistakes():
    torch.manual_seed(0)
    returns = torch.tensor([[1.0, 1.05]] * 1000)
    mu, _ = bpref_label(flat_segments(returns), 20.0, **{**ORACLE, "equal": 0.1, "eps": 0.5})
    assert (mu == 0.5).all()


def test_myopic_teacher_weighs_the_last_steps_most():
    length = 10
    seg_rewards = torch.zeros(1, 2, length)
    seg_rewards[0, 0, 0] = 1.0  # the first segment earns 1 on its first step
    seg_rewards[0, 1, -1] = 0.5  # the second earns 0.5 on its last
    assert bpref_label(seg_rewards, 10.0, **ORACLE)[0].tolist() == [1.0]
    # gamma 0.9: 1 x 0.9^9 = 0.387 < 0.5 x 0.9^0
    assert bpref_label(seg_rewards, 10.0, **{**ORACLE, "gamma": 0.9})[0].tolist() == [0.0]
    seg_rewards[0, 1, -1] = 0.38
    assert bpref_label(seg_rewards, 10.0, **{**ORACLE, "gamma": 0.9})[0].tolist() == [1.0]


@pytest.mark.parametrize(
    "preset, changed",
    [("oracle", {}), ("stoc", {"beta": 1.0}), ("mistake", {"eps": 0.1}), ("skip", {"skip": 0.1}),
     ("equal", {"equal": 0.1}), ("myopic", {"gamma": 0.9})],
)  # fmt: skip
def test_presets_are_b_prefs_and_flags_override_them(preset, changed):
    args = Args(env_id="HalfCheetah-v5", teacher=preset)
    check_args(args)
    assert {name: getattr(args, f"teacher_{name}") for name in ORACLE} == {**ORACLE, **changed}
    assert TEACHERS[preset] == {**ORACLE, **changed}
    args = Args(env_id="HalfCheetah-v5", teacher=preset, teacher_eps=0.2)
    check_args(args)
    assert args.teacher_eps == 0.2


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--teacher-eps", "1.5"], "--teacher-eps"),
        (["--teacher-gamma", "0"], "--teacher-gamma"),
        (["--teacher-skip", "-1"], "--teacher-skip"),
    ],
)
def test_bad_teacher_flags_give_one_line_error(run_script, flags, message):
    assert_one_line_error(run_script("prefppo_continuous.py", *flags, check=False, timeout=120), message)
