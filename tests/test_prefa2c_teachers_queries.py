"""Tests of the B-Pref teachers, the diversity-constrained picker and the Sec. 3.3 ablations of prefa2c_atari.py
(issue 6). The teachers mirror prefppo_continuous.py's, tested in full in test_prefppo_teachers_queries.py."""

import math

import pytest
import torch
from conftest import assert_one_line_error, scalars

from prefa2c_atari import SegmentPool, oracle_label, oracle_rewards, pick_queries
from prefrl_utils.diverse import frame_pair_features
from prefrl_utils.teachers import bpref_label

ORACLE = dict(beta=math.inf, gamma=1.0, eps=0.0, skip=0.0, equal=0.0)


def test_oracle_parameters_give_the_paper_oracle_on_the_oracle_rewards():
    torch.manual_seed(0)
    rewards, ends = torch.randint(0, 3, (500, 2, 25)).float(), torch.rand(500, 2, 25) < 0.01
    seg_rewards = oracle_rewards(rewards, ends, 10_000.0)
    state = torch.get_rng_state()
    mu, answered = bpref_label(seg_rewards, 5.0, **ORACLE)
    assert torch.equal(torch.get_rng_state(), state) and answered.all()
    assert torch.equal(mu, oracle_label(rewards.sum(-1) - 10_000.0 * ends.sum(-1)))


def test_mistake_teacher_flips_a_tenth_of_the_labels():
    torch.manual_seed(0)
    seg_rewards = torch.zeros(10_000, 2, 25)
    seg_rewards[:, 0, 0] = 1.0  # the first segment scores a point
    mu, _ = bpref_label(seg_rewards, 5.0, **{**ORACLE, "eps": 0.1})
    assert (mu == 0).float().mean().item() == pytest.approx(0.1, abs=0.01)


def test_diverse_picker_spreads_the_batch_where_disagreement_picks_a_cluster():
    """A pool of 300 constructed frames: a bright block at rows 20-40 in steps 0-99, at rows (step - 100) / 200 x 70
    in steps 100-299. Candidate pairs (length-1 segments): 20 with the largest disagreement in the fixed-block part,
    20 disputed a little less in the moving-block part, 20 undisputed there."""
    torch.manual_seed(0)
    steps = 300
    frames = torch.zeros(steps, 84, 84, dtype=torch.uint8)
    for t in range(steps):
        row = 20 if t < 100 else (t - 100) * 70 // 200
        frames[t, row : row + 14, 30:50] = 255
        frames[t, 0, 0] = (255 if t < 100 else 200) if t % 2 == 0 else 0  # what the members disagree on
    pool = SegmentPool(pool_size=steps, num_envs=1, segment_length=1, ensemble_size=2)
    stacks = frames.view(steps, 1, 1, 84, 84).expand(-1, -1, 4, -1, -1)
    # two members that disagree by the pixel (0, 0): rewards +x and -x for a step whose pixel is 255 x
    x = frames[:, 0, 0].float().view(steps, 1) / 255.0
    member_rewards = torch.stack([x, -x])  # (2, steps, 1), as A2C computed them when the steps were played
    pool.add(
        stacks, torch.zeros(steps, 1, dtype=torch.long), torch.zeros(steps, 1), torch.zeros(steps, 1), member_rewards
    )
    cluster = torch.stack([torch.arange(10, 50, 2), torch.arange(11, 51, 2)], 1)  # even vs odd: 255 vs 0
    spread = torch.stack([torch.arange(100, 300, 10), torch.arange(101, 301, 10)], 1)  # 200 vs 0
    calm = torch.stack([torch.arange(102, 302, 10), torch.arange(104, 304, 10)], 1)  # 200 vs 200
    candidates = torch.stack([torch.cat([cluster, spread, calm]), torch.zeros(60, 2, dtype=torch.long)], -1)

    disagreement = pick_queries(pool, candidates, 5, "disagreement", 16)
    diverse = pick_queries(pool, candidates, 5, "diverse", 16, diverse_multiplier=8)
    assert (disagreement < 20).all()  # five pairs of the fixed block
    assert (diverse < 40).all() and (diverse < 20).sum() == 1  # all disputed, one of the cluster, four spread
    rows = (candidates[diverse[diverse >= 20], 0, 0] - 100) * 70 // 200
    assert (rows.sort().values.diff() >= 10).all(), rows  # the four blocks at least 10 rows apart (of 70)


def test_frame_pair_features_tell_where_the_segments_are():
    frames = torch.zeros(3, 2, 4, 84, 84, dtype=torch.uint8)
    frames[0, :, :, 0:8, 0:8] = 255
    frames[1, :, :, 0:8, 0:8] = 255  # the same as pair 0
    frames[2, :, :, 40:48, 40:48] = 255  # the same block elsewhere
    features = frame_pair_features(frames)
    assert features.shape == (3, 2 * 21 * 21)
    # an 8x8 block is 2x2 pooled cells of 1 per segment: moved, 2 x 8 cells differ by 1, a distance of 4
    assert torch.cdist(features, features)[0].tolist() == pytest.approx([0.0, 0.0, 4.0])


# the teachers and pickers run in the A2C process either way: fitted in it, no trainer process is started (10 s each)
TINY = ["--env-id", "BreakoutNoFrameskip-v4", "--num-envs", "2", "--total-timesteps", "2000", "--log-interval", "40",
        "--label-buffer-size", "8", "--pretrain-epochs", "3", "--pool-size", "400", "--reward-batch-size", "4",
        "--reward-norm-steps", "8", "--reward-pairs-per-step", "0.05", "--no-async-reward"]  # fmt: skip
SHORT = ["--total-timesteps", "500"]


def test_ablations_teachers_and_diverse_queries_run(run_script, tmp_path):
    """No online queries (every label before RL), the "target" regression, length-1 segments, diverse queries."""
    ablations = ["--reward-loss", "regression", "--segment-length", "1", "--query-selection", "diverse"]
    run_script("prefa2c_atari.py", *TINY, *SHORT, "--num-labels", "6", "--initial-labels", "6", *ablations,
               "--exp-name", "ablations")  # fmt: skip
    logged = scalars(next((tmp_path / "runs").glob("*ablations*")))
    assert logged["reward/labels"] == [6.0] and logged["reward/queries"] == [6.0]  # one round, before RL
    run_script("prefa2c_atari.py", *TINY, *SHORT, "--num-labels", "10", "--initial-labels", "4", "--teacher", "mistake",
               "--exp-name", "mistake")  # fmt: skip
    logged = scalars(next((tmp_path / "runs").glob("*mistake*")))
    assert logged["reward/queries"][-1] == 10 and logged["reward/labels"][-1] == 10  # a mistaken label is a label
    # B-Pref's skip threshold scales with the pool's score per step, not with the oracle's end penalty, which made it
    # negative wherever a game had ended (a threshold <= 0 skips nothing): 9 of 10 labelled then. Random Qbert scores
    # often and its games end within 2,000 steps; the pool holds them all. Random picks: which pairs the disagreement
    # picker takes from an untrained ensemble varies with the CPU's rounding (8 of 10 labelled on CI's, 6 here)
    qbert = ["--env-id", "QbertNoFrameskip-v4", "--pool-size", "2000", "--num-labels", "10", "--initial-labels", "4"]
    skip = ["--teacher", "skip", "--teacher-skip", "0.5", "--query-selection", "random"]
    run_script("prefa2c_atari.py", *TINY, *qbert, *skip, "--exp-name", "skip")
    logged = scalars(next((tmp_path / "runs").glob("*__skip__*")))  # "*skip*" also finds any "NoFrameskip" run
    assert logged["reward/queries"][-1] == 10 and 0 < logged["reward/labels"][-1] <= 7


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--teacher-eps", "2"], "--teacher-eps"),
        (["--reward-loss", "regression", "--teacher", "myopic"], "only the oracle"),
        (["--query-selection", "diverse", "--diverse-multiplier", "0"], "--diverse-multiplier"),
    ],
)
def test_bad_teacher_and_query_flags_give_one_line_error(run_script, flags, message):
    assert_one_line_error(run_script("prefa2c_atari.py", *flags, check=False, timeout=120), message)
