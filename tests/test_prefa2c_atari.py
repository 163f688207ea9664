"""Tests of prefa2c_atari.py on real ALE games: what the agent and the reward model see, the pool, the schedule,
the oracle, smoke runs of both reward sources and the one-line errors."""

import dataclasses
import os
import re
import signal
import sqlite3
import subprocess
import sys
import time

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import REPO, assert_one_line_error, load_benchmark, numeric_kind, outside, scalars

from prefa2c_atari import (
    FRAME_STACK,
    L2_RANGE,
    SCORE_ROWS,
    Agent,
    Args,
    Preferences,
    RewardEnsemble,
    RewardFitter,
    SegmentPool,
    adapt_l2,
    fill_in_runtime_args,
    labels_wanted,
    learned_rewards,
    make_env,
    oracle_end_penalty,
    oracle_label,
    oracle_rewards,
    preference_loss,
    preference_store,
    stack_frames,
)
from prefrl_utils.checks import ATARI_FLAG_RANGES, check_atari_args, check_ranges

GAMES = {"pong": "Pong", "breakout": "Breakout", "beam_rider": "BeamRider", "enduro": "Enduro",
         "seaquest": "Seaquest", "qbert": "Qbert", "space_invaders": "SpaceInvaders"}  # fmt: skip
# Where the digits are in the 84x84 frame (rows, columns), read off frames of random play: score, and BeamRider's
# enemy counter, Enduro's odometer and cars-to-pass counter.
DIGITS = {"pong": (1, 9, 10, 68), "breakout": (2, 6, 18, 60), "beam_rider": (4, 16, 10, 57),
          "enduro": (65, 75, 38, 54), "seaquest": (3, 7, 40, 57), "qbert": (2, 6, 17, 39),
          "space_invaders": (4, 8, 0, 83)}  # fmt: skip


def vector_env(env_id, num_envs, hide_episode_ends, seed=0):
    envs = gym.vector.SyncVectorEnv(
        [make_env(env_id, i, False, "test", hide_episode_ends) for i in range(num_envs)],
        autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
    )
    obs, _ = envs.reset(seed=seed)
    envs.action_space.seed(seed)
    return envs, obs


def play(envs, obs, num_steps):
    """Random play as the script's rollout loop sees it: stacks before each step, actions, rewards, dones, game ends."""
    stacks, actions, rewards, dones, ends, lives = [], [], [], [], [], []
    for _ in range(num_steps):
        stacks.append(obs)
        actions.append(envs.action_space.sample())
        obs, reward, terminated, truncated, infos = envs.step(actions[-1])
        final_info = infos.get("final_info", infos)
        rewards.append(reward)
        dones.append(terminated | truncated)
        lives.append(infos["lives"])
        ends.append(final_info.get("_episode", np.zeros(envs.num_envs, dtype=bool)))
    return obs, *(np.array(x) for x in (stacks, actions, rewards, dones, ends, lives))


@pytest.mark.parametrize("game", list(SCORE_ROWS))
def test_score_rows_are_blanked_and_nothing_else(game):
    env_id = f"{GAMES[game]}NoFrameskip-v4"
    start, stop = SCORE_ROWS[game]
    top, bottom, left, right = DIGITS[game]
    assert start <= top and bottom <= stop
    plain = gym.wrappers.AtariPreprocessing(gym.make(env_id, frameskip=1), noop_max=30, frame_skip=4)
    blanked = make_env(env_id, 1, False, "test", hide_episode_ends=False)()
    raw, _ = plain.reset(seed=3)
    obs, _ = blanked.reset(seed=3)
    rng = np.random.default_rng(0)
    digits = raw[top:bottom, left:right]
    lit, score_changed = False, []
    for _ in range(400):
        frame = obs[-1]
        assert (frame[start:stop] == 0).all()
        assert np.array_equal(frame[:start], raw[:start]) and np.array_equal(frame[stop:], raw[stop:])
        lit |= raw[top:bottom, left:right].any()
        if game == "pong":
            assert raw[1:9, 12:26].any() and raw[1:9, 62:67].any()  # both players' score digits
        action = rng.integers(plain.action_space.n)
        raw, reward, terminated, truncated, _ = plain.step(action)
        obs, *_ = blanked.step(action)
        if reward:
            score_changed.append(not np.array_equal(raw[top:bottom, left:right], digits))
            digits = raw[top:bottom, left:right]
        if terminated or truncated or len(score_changed) == 3:
            break
    assert lit  # there are digits to blank
    if game != "enduro":  # random play scores within 400 steps
        assert score_changed
    if game != "qbert":  # Q*bert shows its score late, and blinks it
        assert all(score_changed)  # the digits change when the score does


def test_no_life_loss_or_game_over_reaches_the_learner_in_preference_mode():
    envs, obs = vector_env("BreakoutNoFrameskip-v4", 2, hide_episode_ends=True)
    _, stacks, _, _, dones, ends, lives = play(envs, obs, 600)
    assert not dones.any()
    assert ends.sum() >= 2  # games did end, and were reset ...
    assert (np.diff(lives, axis=0) < 0).sum() >= 8  # ... after lives were lost
    for step, env in zip(*np.nonzero(ends[:-1]), strict=True):
        fresh = stacks[step + 1, env]
        assert (fresh == fresh[:1]).all()  # a new game's first stack: its first frame, 4 times
        assert lives[step + 1, env] == 5

    # the baseline does see game overs, but still no life loss
    envs, obs = vector_env("BreakoutNoFrameskip-v4", 2, hide_episode_ends=False)
    _, _, _, _, dones, ends, lives = play(envs, obs, 600)
    assert dones.any() and np.array_equal(dones, ends)
    life_lost = np.diff(np.concatenate([np.full((1, 2), 5), lives]), axis=0) < 0
    assert (life_lost & ~dones).sum() >= 4


def test_network_shapes():
    ensemble = RewardEnsemble(ensemble_size=3, dropout=0.5)
    obs = torch.randint(0, 256, (5, 2, 4, 84, 84), dtype=torch.uint8)
    assert ensemble.member_rewards(obs).shape == (3, 5, 2)
    assert ensemble.segment_returns(torch.randint(0, 256, (6, 2, 28, 84, 84), dtype=torch.uint8)).shape == (3, 6, 2)
    ensemble.eval()
    assert ensemble(obs).shape == (5, 2)
    convs = [layer for layer in ensemble.members[0] if isinstance(layer, torch.nn.Conv2d)]
    assert [(c.kernel_size[0], c.stride[0], c.out_channels) for c in convs] == [(7, 3, 16), (5, 2, 16), (3, 1, 16),
                                                                                (3, 1, 16)]  # fmt: skip
    assert sum(isinstance(layer, torch.nn.BatchNorm2d) for layer in ensemble.members[0]) == 4
    assert [layer.p for layer in ensemble.members[0] if isinstance(layer, torch.nn.Dropout)] == [0.5] * 4
    assert ensemble.members[0][:16](obs[0].float()).shape == (2, 16, 7, 7)
    assert ensemble.l2_penalty().shape == (3,)

    envs, obs = vector_env("SeaquestNoFrameskip-v4", 2, hide_episode_ends=True)
    agent = Agent(envs)
    action, logprob, entropy, value = agent.get_action_and_value(torch.tensor(obs))
    assert agent.actor(agent.network(torch.tensor(obs) / 255.0)).shape == (2, 18)
    assert action.shape == logprob.shape == entropy.shape == (2,) and value.shape == (2, 1)


def rmsprop_moves(eps: float, gradient: float = 1e-6, updates: int = 100) -> float:
    """How far torch's RMSprop with the script's lr and alpha moves a weight whose gradient is always `gradient`."""
    args = Args()
    weight = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.RMSprop([weight], lr=args.learning_rate, alpha=args.rmsprop_alpha, eps=eps)
    for _ in range(updates):
        weight.grad = torch.full((1,), gradient)
        optimizer.step()
    return abs(weight.item())


def test_rmsprop_eps_of_sqrt_1e5_moves_a_weight_of_tiny_gradient_as_baselines_tf_rmsprop_does():
    # baselines' TF RMSProp: step = lr g / sqrt(v + 1e-5). torch's with eps=1e-5 (the default), step = lr g / (sqrt(v) +
    # 1e-5), moves a weight whose gradient is 1e-6 by lr / 11 an update; --rmsprop-eps 1e-5**0.5 is TF's floor
    args = Args()
    v, tf_moved = 0.0, 0.0
    for _ in range(100):
        v = args.rmsprop_alpha * v + (1 - args.rmsprop_alpha) * 1e-12
        tf_moved += args.learning_rate * 1e-6 / np.sqrt(v + 1e-5)
    assert rmsprop_moves(eps=1e-5**0.5) < 2 * tf_moved  # with eps=1e-5: 300x as far
    assert rmsprop_moves(eps=1e-5**0.5) < 1e-3 * 100 * args.learning_rate
    # the default: torch's eps, the speed that learns Pong in 10M frames
    assert rmsprop_moves(eps=args.rmsprop_eps) > 100 * tf_moved


def test_a2c_reward_is_one_affine_map_of_the_members_fitted_on_other_steps_with_the_reward_std():
    """learned_rewards: each member standardised by its own mean and std, their mean standardised again, times
    --reward-std (Sec. 2.2.3, App. A.2), all four statistics of the steps the version was normalised on. Checked on
    fresh steps too: on the fitted steps alone, a reward standardised on whatever steps it is given looks the same."""
    torch.manual_seed(0)
    ensemble = RewardEnsemble(ensemble_size=3, dropout=0.5)
    with torch.no_grad():  # members of very different scales and offsets, so that the per-member step matters
        for member, scale, offset in zip(ensemble.members, [1.0, 20.0, 0.2], [0.0, 5.0, -3.0], strict=True):
            member[-1].weight.mul_(scale)
            member[-1].bias.add_(offset)
    fitted = torch.randint(0, 256, (64, 2, 4, 84, 84), dtype=torch.uint8)  # (steps, envs, ...), as a rollout
    fresh = torch.randint(128, 256, (32, 2, 4, 84, 84), dtype=torch.uint8)  # other, brighter steps
    ensemble.fit_normalization(fitted)
    reward_std = Args().reward_std
    assert reward_std == 0.05  # App. A.2

    def raw_members(obs):  # each member's reward without dropout, (3, steps, envs)
        ensemble.eval()
        with torch.no_grad():
            return ensemble.member_rewards(obs)

    # each member's statistics and those of their standardised mean, on the fitted steps, by hand
    members = raw_members(fitted).flatten(1)  # (3, 128)
    member_mean, member_std = members.mean(1, keepdim=True), members.std(1, keepdim=True)
    assert not member_std.flatten().tolist() == pytest.approx([member_std[0].item()] * 3, rel=0.5)  # far apart
    average = ((members - member_mean) / member_std).mean(0)
    average_mean, average_std = average.mean(), average.std()

    for obs in (fitted, fresh):
        ensemble.train()  # as after a version is loaded: learned_rewards scores without dropout all the same
        rewards, member_rewards = learned_rewards(ensemble, obs, reward_std)
        members = raw_members(obs)
        assert rewards.shape == obs.shape[:2] and torch.allclose(member_rewards, members, atol=1e-6)
        with torch.no_grad():  # the ensemble's forward is the same map, unscaled
            assert torch.allclose(reward_std * ensemble(obs), rewards, atol=1e-6)
        members = members.flatten(1)
        expected = reward_std * (((members - member_mean) / member_std).mean(0) - average_mean) / average_std
        assert rewards.flatten().tolist() == pytest.approx(expected.tolist(), abs=1e-5)
        if obs is fitted:  # A2C's reward has mean 0 and std --reward-std on the steps it was normalised on
            assert rewards.mean().item() == pytest.approx(0.0, abs=1e-6)
            assert rewards.std().item() == pytest.approx(reward_std, rel=1e-4)
        else:  # and the same map elsewhere, where it need not have either (here -0.024)
            assert abs(rewards.mean().item()) > reward_std / 10


# a pool step: frame, stack depth, action, true reward, episode end; then 4 bytes per ensemble member
POOL_BYTES_PER_STEP = 84 * 84 + 1 + 1 + 4 + 1


def pool_nbytes(pool: SegmentPool) -> int:
    tensors = (pool.frames, pool.depth, pool.actions, pool.true_rewards, pool.episode_ends, pool.member_rewards)
    return sum(t.nbytes for t in tensors)


def test_pool_rebuilds_the_stacks_never_crosses_a_game_end_and_keeps_its_memory_bound():
    envs, obs = vector_env("BreakoutNoFrameskip-v4", 2, hide_episode_ends=True, seed=1)
    length, pool_size = 25, 400  # 200 steps per env, fewer than played
    pool = SegmentPool(pool_size, 2, length, 3)
    nbytes = pool_nbytes(pool)
    assert nbytes <= pool_size * (POOL_BYTES_PER_STEP + 4 * 3)
    assert len(pool.valid_starts()) == 0  # nothing to cut from an empty pool, as after --resume
    stacks, actions, ends, member_rewards = [], [], [], []
    for _ in range(120):
        obs, rollout, rollout_actions, rewards, _, rollout_ends, _ = play(envs, obs, 5)
        member_rewards.append(torch.randn(3, 5, 2))  # as the three members scored the rollout for A2C
        pool.add(
            torch.tensor(rollout),
            torch.tensor(rollout_actions),
            torch.tensor(rewards),
            torch.tensor(rollout_ends),
            member_rewards[-1],
        )
        stacks.append(rollout)
        actions.append(rollout_actions)
        ends.append(rollout_ends)
        assert pool_nbytes(pool) == nbytes
        assert (len(pool.valid_starts()) > 0) == (pool.steps >= length)  # a whole segment from 25 steps on
    stacks, actions, ends = np.concatenate(stacks), np.concatenate(actions), np.concatenate(ends)
    assert ends[-pool.capacity :].sum() >= 1  # the kept steps hold a game end

    starts = pool.sample_pairs(300).view(-1, 2)
    frames, seg_actions, _, seg_ends = pool.cut(starts)
    assert (starts[:, 0] >= len(stacks) - pool.capacity).all()
    assert not seg_ends[:, :-1].any()  # a game may end on a segment's last step only
    rebuilt = stack_frames(frames)
    member_rewards, member_returns = torch.cat(member_rewards, 1), pool.member_returns(starts)  # (3, steps, 2), (3, n)
    pieces = zip(starts.tolist(), rebuilt, seg_actions, strict=True)
    for i, ((step, env), segment, segment_actions) in enumerate(pieces):
        assert np.array_equal(segment.numpy(), stacks[step : step + length, env])
        assert np.array_equal(segment_actions.numpy(), actions[step : step + length, env])
        # what the disagreement picker reads: each member's reward summed over the segment's steps
        assert member_returns[:, i] == pytest.approx(member_rewards[:, step : step + length, env].sum(1), abs=1e-5)
    # segments that start on a new game's first steps, whose stacks repeat that game's first frame, were drawn too
    assert any(ends[step - 3 : step, env].any() for step, env in starts.tolist() if step >= 3)

    help_text = subprocess.run([sys.executable, str(REPO / "prefa2c_atari.py"), "--help"], capture_output=True,
                               text=True, env=dict(os.environ, COLUMNS="400"), check=True).stdout  # fmt: skip
    step_bytes = POOL_BYTES_PER_STEP + 4 * Args.ensemble_size
    assert step_bytes == 7075 and "7,075 bytes with 3 members" in help_text
    assert round(Args.pool_size * step_bytes / 2**20) == 169 and "169 MiB" in help_text
    db_bytes = Args.label_buffer_size * 2 * (Args.segment_length + 3) * 84 * 84
    assert round(db_bytes / 2**30, 1) == 1.1 and "1.1 GiB" in help_text


def filled_pool(pool_size, num_envs, segment_length, num_steps):
    """A pool given `num_steps` blank steps per env, no game ends: which starts are valid is up to the ring alone."""
    pool = SegmentPool(pool_size, num_envs, segment_length, 1)
    blank = torch.zeros(num_steps, num_envs)
    pool.add(torch.zeros(num_steps, num_envs, 4, 84, 84, dtype=torch.uint8), blank.long(), blank, blank,
             torch.zeros(1, num_steps, num_envs))  # fmt: skip
    return pool


def test_pairs_are_two_different_valid_segments_drawn_uniformly():
    # Few valid starts, as in a small pool: 10 steps kept per env of the 14 played, segments of 6 steps, and a first
    # stack reaching 3 steps back: steps 7 and 8 of each of the 3 envs. Drawn independently, 1 pair in 6 would be one
    # segment twice, a query that says nothing.
    pool = filled_pool(30, 3, 6, 14)
    starts = pool.valid_starts()
    assert sorted(map(tuple, starts.tolist())) == [(step, env) for step in (7, 8) for env in range(3)]
    torch.manual_seed(0)
    num_pairs = 3000
    pairs = pool.sample_pairs(num_pairs)
    assert pairs.shape == (num_pairs, 2, 2)
    first, second = ([tuple(start) for start in pairs[:, i].tolist()] for i in range(2))
    duplicates = sum(a == b for a, b in zip(first, second, strict=True))
    assert duplicates == 0, f"{duplicates} of {num_pairs} pairs are one segment twice"
    # each segment a valid start, the first uniform over them and the second uniform over the others: each of the 6
    # starts first about 500 times, each of the 6 x 5 ordered pairs about 100 times (sd 10)
    valid = set(map(tuple, starts.tolist()))
    assert set(first) | set(second) <= valid
    for drawn in (first, second):
        assert all(abs(drawn.count(start) - num_pairs / 6) < 100 for start in valid), drawn
    ordered = [(a, b) for a in valid for b in valid if a != b]
    assert all(abs(sum(pair == p for pair in zip(first, second, strict=True)) - 100) < 50 for p in ordered)
    # a pool with a single segment still gives pairs (of it twice) rather than failing
    single = filled_pool(10, 1, 6, 6)
    assert single.valid_starts().tolist() == [[0, 0]]
    assert single.sample_pairs(4).tolist() == [[[0, 0], [0, 0]]] * 4


def test_schedule_and_the_kept_labels(tmp_path):
    args = Args()
    assert (args.num_labels, args.initial_labels, args.label_buffer_size, args.label_schedule_horizon) == (
        3300, 500, 3000, 5e6)  # fmt: skip
    assert (args.segment_length, args.pretrain_epochs, args.reward_std, args.num_envs, args.num_steps) == (
        25, 200, 0.05, 16, 5)  # fmt: skip
    total = 50_000_000
    wanted = [labels_wanted(t, total, 3300, 500, 5e6) for t in range(0, total + 1, 100_000)]
    assert wanted[0] == 500 and wanted[-1] == 3300
    assert all(a <= b for a, b in zip(wanted, wanted[1:], strict=False))
    # the rate follows 5e6 / (T + 5e6): by T = 5e6, ln 2 / ln 11 of the later labels are asked
    assert labels_wanted(5_000_000, total, 3300, 500, 5e6) == 500 + int(2800 * np.log(2) / np.log(11))
    # in between, by hand: 500 + floor(2800 ln(1 + T / 5e6) / ln 11), e.g. T = 1M: 2800 x 0.18232 / 2.39790 = 212.90,
    # 2.5M: x 0.40547 = 473.46, 12.5M: x 1.25276 = 1462.84, 25M: x 1.79176 = 2092.22; from the first rollout of RL
    # (320 frames: 0.07) to the last before the end (49,999,680: 2799.99), then the whole budget and no more
    for rl_frames, expected in [(320, 500), (1_000_000, 712), (2_500_000, 973), (12_500_000, 1962),
                                (25_000_000, 2592), (49_999_680, 3299), (total, 3300), (60_000_000, 3300)]:  # fmt: skip
        assert labels_wanted(rl_frames, total, 3300, 500, 5e6) == expected, rl_frames
    # a shorter horizon spends more early: T = 5M of 50M with T0 = 5e5, 2800 ln 11 / ln 101 = 1454.81
    assert labels_wanted(5_000_000, total, 3300, 500, 5e5) == 1954
    # initial labels beyond the budget: the budget, all asked before RL
    assert [labels_wanted(t, total, 300, 500, 5e6) for t in (0, 5_000_000, total)] == [300] * 3

    db = Preferences(3000, 1, 3, preference_store(str(tmp_path / "preferences.sqlite"), 1, "pong"))
    for first in range(0, 3300, 150):
        ids = torch.arange(first, first + 150).float()
        frames = torch.zeros(150, 2, 4, 84, 84, dtype=torch.uint8)
        db.add(frames, torch.zeros(150, 2, 1, dtype=torch.uint8), torch.ones(150), torch.stack([ids, ids], 1))
    assert len(db) == 3000 and db.num_added == 3300
    assert db.true_returns[db.oldest_first(), 0].tolist() == list(range(300, 3300))  # the last 3000, oldest first
    assert (db.counts.sum(0) > 0).all()
    # the database keeps every label; a run resumed on it trains on the latest 3000 again
    resumed = Preferences(3000, 1, 3, preference_store(str(tmp_path / "preferences.sqlite"), 1, "pong"))
    assert resumed.sync() == 3300 and len(resumed) == 3000 and resumed.num_added == 3300
    assert resumed.true_returns[resumed.oldest_first(), 0].tolist() == list(range(300, 3300))


def test_a_published_version_stays_as_it_was_while_the_fitter_trains_on(tmp_path):
    """`RewardFitter.publish`: what A2C takes up and a checkpoint saves is the fitter as it was then. Sharing storage
    with the live ensemble and Adam, a synchronous run's checkpoint held later weights beside earlier counters."""
    torch.manual_seed(0)
    db = Preferences(3000, 1, 3, preference_store(str(tmp_path / "preferences.sqlite"), 1, "pong"))
    frames = torch.randint(0, 255, (16, 2, 4, 84, 84), dtype=torch.uint8)
    db.add(frames, torch.zeros(16, 2, 1, dtype=torch.uint8), torch.ones(16), torch.zeros(16, 2))
    fitter = RewardFitter(db, Args(reward_batch_size=8, reward_learning_rate=1e-2), "cpu")
    fitter.train_minibatch()
    published = fitter.publish()["fitter"]
    weights = {name: value.clone() for name, value in published["reward_ensemble"].items()}
    minibatches = published["minibatches"]
    fitter.train_minibatch()
    assert fitter.minibatches == minibatches + 1
    assert all(torch.equal(published["reward_ensemble"][name], value) for name, value in weights.items())
    assert not all(torch.equal(fitter.reward_ensemble.state_dict()[name], value) for name, value in weights.items())


def test_reward_fitter_visits_each_label_once_an_epoch_and_steers_l2_by_the_held_out_loss(tmp_path):
    torch.manual_seed(0)
    db = Preferences(3000, 1, 3, preference_store(str(tmp_path / "preferences.sqlite"), 1, "pong"))
    frames = torch.zeros(40, 2, 4, 84, 84, dtype=torch.uint8)
    frames[:, 0, :, 20:40] = 200  # every pair: a bright first segment, a dark second one
    mu = torch.ones(40)
    mu[30:] = 0.0  # the held-out pairs say the opposite of the pairs trained on
    db.add(frames, torch.zeros(40, 2, 1, dtype=torch.uint8), mu, torch.zeros(40, 2))
    db.counts[:30], db.counts[30:] = 1.0, 0.0
    fitter = RewardFitter(db, Args(reward_batch_size=8, reward_dropout=0.5, reward_learning_rate=1e-2), "cpu")
    l2 = fitter.l2_coef.clone()
    fitter.train_minibatch()
    visited = [sorted(set(range(40)) - set(fitter.epoch_left.tolist()))]
    for _ in range(4):  # an epoch is 5 minibatches of 8: each label once, L2 untouched until its end
        assert torch.equal(fitter.l2_coef, l2) and fitter.epochs == 0
        visited.append(fitter.epoch_left[:8].tolist())
        fitter.train_minibatch()
    assert sorted(sum(visited, [])) == list(range(40)) and fitter.epochs == 1 and fitter.pairs_trained == 40

    # the statistics are of the ensemble without dropout: each member's loss on the pairs it trains on and on the
    # pairs it holds out, by hand
    ensemble = fitter.reward_ensemble.eval()
    with torch.no_grad():
        loss = preference_loss(ensemble.segment_returns(db.frames[:40]), db.mu[:40], 0.1)  # (3, 40)
    assert fitter.stats["train_loss"] == pytest.approx(loss[:, :30].mean(1), rel=1e-4)
    assert fitter.stats["val_loss"] == pytest.approx(loss[:, 30:].mean(1), rel=1e-4)
    assert fitter.stats["val_accuracy"].tolist() == (loss[:, 30:].mean(1) < loss[:, :30].mean(1)).float().tolist()

    # App. A: L2 up by 1.1 where the held-out loss is above 1.5x the training loss, down below 1.1x, within L2_RANGE
    directions = []
    for epoch in range(6):
        if epoch == 3:
            db.mu[30:] = 1.0  # now the held-out pairs are the training pairs again: the two losses are equal
        l2 = fitter.l2_coef.clone()
        fitter.train_epoch()
        ratio = fitter.stats["val_loss"] / fitter.stats["train_loss"]
        direction = torch.where(ratio > 1.5, 1.0, torch.where(ratio < 1.1, -1.0, 0.0))
        expected = (l2 * 1.1**direction).clamp(1e-3 * L2_RANGE[0], 1e-3 * L2_RANGE[1])
        assert fitter.l2_coef == pytest.approx(expected, rel=1e-6), (ratio, l2, fitter.l2_coef)
        directions += direction.tolist()
    assert directions == [1.0] * 9 + [-1.0] * 9


def test_adaptive_l2_steps_by_1_1_the_way_the_loss_ratio_says_within_l2_range():
    """App. A: L2 up where the held-out loss is above 1.5x the training loss, down below 1.1x, else kept; by the
    factor 1.1 (once an epoch, RewardFitter.end_epoch), within L2_RANGE times --reward-l2."""
    bounds = tuple(f * Args().reward_l2 for f in L2_RANGE)
    assert bounds == pytest.approx((1e-4, 1.0))
    train = torch.tensor([0.2, 0.6, 0.6, 0.6, 0.6, 0.2])
    val = torch.tensor([0.5, 0.906, 0.894, 0.666, 0.654, 0.1])  # ratios 2.5, 1.51, 1.49, 1.11, 1.09, 0.5
    l2 = torch.full((6,), 1e-3)
    assert adapt_l2(l2, train, val, bounds=bounds).tolist() == pytest.approx(
        [1.1e-3, 1.1e-3, 1e-3, 1e-3, 1e-3 / 1.1, 1e-3 / 1.1], rel=1e-6)  # fmt: skip
    # at the bounds: up from near the top stops at it, down from near the bottom too; each bound moves inwards
    l2 = torch.tensor([0.95, 1.0, 1.05e-4, 1e-4, 1.0, 1e-4])
    val = torch.tensor([0.5, 0.5, 0.1, 0.1, 0.1, 0.5])  # up, up, down, down, down, up
    train = torch.full((6,), 0.2)
    assert adapt_l2(l2, train, val, bounds=bounds).tolist() == pytest.approx(
        [1.0, 1.0, 1e-4, 1e-4, 1 / 1.1, 1.1e-4], rel=1e-6)  # fmt: skip


def test_an_epoch_whose_held_out_loss_is_far_above_the_training_loss_raises_l2(tmp_path):
    """RewardFitter.end_epoch on three members that prefer every pair's bright first segment alike, no training:
    member 0 trains on the pairs that say so and holds out those that say the opposite (held-out loss far above
    its training loss: L2 up by 1.1), member 1 the other way round (down by 1.1), member 2 holds out nothing (kept)."""
    torch.manual_seed(0)
    db = Preferences(3000, 1, 3, preference_store(str(tmp_path / "preferences.sqlite"), 1, "pong"))
    frames = torch.zeros(40, 2, 4, 84, 84, dtype=torch.uint8)
    frames[:, 0, :, 20:40] = 200
    db.add(frames, torch.zeros(40, 2, 1, dtype=torch.uint8), torch.ones(40), torch.zeros(40, 2))
    fitter = RewardFitter(db, Args(), "cpu")
    ensemble = fitter.reward_ensemble.eval()
    with torch.no_grad():
        for member in ensemble.members[1:]:  # the same preferences: the labels below are right or wrong for all
            member.load_state_dict(ensemble.members[0].state_dict())
        returns = ensemble.segment_returns(db.frames[:1])[0, 0]
        for member in ensemble.members:  # confident: segment returns 10 apart, P[bright first] near 0 or 1
            member[-1].weight.mul_(10 / (returns[0] - returns[1]).abs())
        returns = ensemble.segment_returns(db.frames[:1])[0, 0]
    assert (returns[0] - returns[1]).abs().item() == pytest.approx(10, rel=1e-3)
    agreeing = float(returns[0] > returns[1])
    db.mu[:30], db.mu[30:40] = agreeing, 1 - agreeing
    db.counts[:40] = 1.0
    db.counts[30:40, 0] = 0.0  # member 0 holds out the pairs that disagree with it
    db.counts[:30, 1] = 0.0  # member 1 holds out the pairs that agree with it
    assert fitter.l2_coef.tolist() == pytest.approx([Args().reward_l2] * 3)
    fitter.end_epoch()
    ratio = (fitter.stats["val_loss"] / fitter.stats["train_loss"]).tolist()
    assert ratio[0] > 10 and ratio[1] < 0.1 and np.isnan(ratio[2]), ratio
    assert fitter.l2_coef.tolist() == pytest.approx([1.1e-3, 1e-3 / 1.1, 1e-3], rel=1e-6)


@pytest.mark.parametrize("game, penalised", [("Breakout", True), ("Pong", False)])
def test_oracle_penalises_game_ends_except_in_pong(game, penalised):
    env_id = f"{game}NoFrameskip-v4"
    penalty = oracle_end_penalty(env_id, 10_000.0)
    assert penalty == (10_000.0 if penalised else 0.0)
    envs, obs = vector_env(env_id, 1, hide_episode_ends=True)
    length = 25
    pool = SegmentPool(2000, 1, length, 1)
    while not pool.episode_ends.any():
        obs, rollout, rollout_actions, rewards, _, rollout_ends, _ = play(envs, obs, 5)
        pool.add(
            torch.tensor(rollout),
            torch.tensor(rollout_actions),
            torch.tensor(rewards),
            torch.tensor(rollout_ends),
            torch.zeros(1, 5, 1),
        )
    end = pool.episode_ends[:, 0].nonzero().item()
    starts = torch.tensor([[[end - length + 1, 0], [end - 2 * length, 0]]])  # ends with the game, and one before
    _, _, seg_rewards, seg_ends = pool.cut(starts)
    returns = oracle_rewards(seg_rewards, seg_ends, penalty).sum(-1)
    assert returns.tolist() == [[seg_rewards[0, 0].sum().item() - penalty, seg_rewards[0, 1].sum().item()]]
    if penalised:  # a game over is worse than anything a random player scores in the other clip
        assert oracle_label(returns).item() == 0.0
    assert oracle_label(torch.tensor([[3.0, 1.0], [-2.0, 5.0], [4.0, 4.0]])).tolist() == [1.0, 0.0, 0.5]


TINY = ["--env-id", "BreakoutNoFrameskip-v4", "--num-envs", "2", "--total-timesteps", "2000", "--log-interval", "40"]


def test_preference_run_logs_and_saves(run_script, tmp_path):
    proc = run_script("prefa2c_atari.py", *TINY, "--num-labels", "10", "--initial-labels", "4", "--label-buffer-size",
                      "8", "--pretrain-epochs", "3", "--pool-size", "400", "--reward-batch-size", "4",
                      "--reward-norm-steps", "8", "--reward-pairs-per-step", "0.05", "--save-model")  # fmt: skip
    (run_dir,) = (tmp_path / "runs").iterdir()
    logged = scalars(run_dir)
    for tag in ["charts/episodic_return", "charts/learned_return", "charts/SPS", "reward/labels", "reward/train_loss",
                "reward/val_loss", "reward/val_accuracy", "reward/l2_coef", "reward/true_reward_correlation",
                "reward/version", "reward/trainer_pairs_per_second", "reward/epochs",
                "losses/value_loss", "losses/policy_loss", "losses/entropy"]:  # fmt: skip
        assert tag in logged, tag
    assert logged["reward/labels"][0] == 4 and logged["reward/labels"][-1] == 10  # 4 before RL, all by the end
    # the console tells the run's story, in order, as the MuJoCo script's does
    story = [f"run folder: runs/{run_dir.name}", "random-policy phase: rollout", "for the first 4 labels",
             "reward trainer: process", "reward pre-training: epoch 3/3 over 4 labels", "RL starts:", "(wanted now",
             "budget 10)", "pairs/s)",
             "done: 2000 steps", "10 labels of the budget's 10"]  # fmt: skip
    positions = [proc.stdout.find(line) for line in story]
    assert -1 not in positions and positions == sorted(positions), (positions, proc.stdout[-3000:])
    checkpoint = torch.load(next(run_dir.glob("*.cleanrl_model")), weights_only=False)
    assert "agent" in checkpoint and "reward_ensemble" in checkpoint and 4 <= checkpoint["reward_labels"] <= 10
    assert checkpoint["bootstrap_counts"].shape == (min(checkpoint["reward_labels"], 8), 3)
    # every label is on disk, the oracle's with the returns it judged by; the last 8 were trained on
    db = Preferences(8, 25, 3, preference_store(str(run_dir / "preferences.sqlite"), 25, "breakout"))
    assert db.sync() == 10 and len(db) == 8
    assert db.frames.shape == (8, 2, 28, 84, 84) and db.frames.dtype == torch.uint8
    first, second = db.true_returns.unbind(1)
    assert torch.equal(db.mu, (first > second) + 0.5 * (first == second))  # the higher true return wins, ties 0.5
    with sqlite3.connect(run_dir / "preferences.sqlite") as con:
        rows = con.execute("SELECT teacher, length(actions), length(obs) FROM labels").fetchall()
    assert len(rows) == 10 and {(teacher, actions) for teacher, actions, _ in rows} == {("oracle", 2 * 25)}
    assert max(size for _, _, size in rows) < 2 * 28 * 84 * 84 / 10  # compressed


def test_true_reward_baseline_run(run_script, tmp_path):
    proc = run_script("prefa2c_atari.py", *TINY, "--reward-source", "env", "--capture-video")
    (run_dir,) = (tmp_path / "runs").iterdir()
    logged = scalars(run_dir)
    assert "charts/episodic_return" in logged and "losses/value_loss" in logged and "charts/SPS" in logged
    assert not any(tag.startswith("reward/") for tag in logged)
    assert "SPS=" in proc.stdout
    assert list((tmp_path / "videos").glob("*/*.mp4"))


def test_a_finished_run_continues_to_a_larger_total_timesteps(run_script, tmp_path):
    """How a 10M-frame run goes on to 20M (issue 23): --resume with the larger --total-timesteps."""
    flags = [*TINY, "--reward-source", "env", "--checkpoint-interval", "0"]
    run_script("prefa2c_atari.py", *flags)
    (run_dir,) = (tmp_path / "runs").iterdir()
    proc = run_script("prefa2c_atari.py", "--resume", f"runs/{run_dir.name}", "--total-timesteps", "3000")
    assert re.search(r"resumed \S+ at global_step=19\d\d\b", proc.stdout), proc.stdout[-2000:]  # the last rollout
    assert "done: 3000 steps" in proc.stdout and len(list((tmp_path / "runs").iterdir())) == 1
    assert (
        max(scalars(run_dir)["charts/SPS"]) > 0
        and torch.load(run_dir / "checkpoint.pt", weights_only=False)["global_step"] > 2000
    )
    short = run_script("prefa2c_atari.py", "--resume", f"runs/{run_dir.name}", "--total-timesteps", "1000", check=False)
    assert_one_line_error(short, "less than the")


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--env-id", "Pongg-v4"], "unknown env id"),
        (["--env-id", "Hopper-v5"], "continuous actions"),
        (["--env-id", "AsteroidsNoFrameskip-v4"], "no score rows"),
        (["--num-labels", "0"], "--num-labels"),
        (["--gamma", "1.5"], "--gamma must be in [0, 1], got 1.5"),
        (["--reward-std", "nan"], "--reward-std must be in (0, inf), got nan"),
        (["--segment-length", "2000"], "--segment-length"),
        (["--total-timesteps", "20000"], "label budget too large"),
        (["--total-timesteps", "50"], "less than one rollout"),
        (["--reward-source", "env", "--teacher", "human"], "need --reward-source pref"),
        (["--ensemble-size", "1"], "--query-selection random"),  # no disagreement: it picked among ties, silently
    ],
)
def test_bad_input_gives_one_line_error(run_script, flags, message):
    assert_one_line_error(run_script("prefa2c_atari.py", *flags, check=False, timeout=120), message)


def test_every_numeric_flag_has_a_range():
    numeric = {field.name for field in dataclasses.fields(Args) if re.search(r"\b(int|float)\b", str(field.type))}
    assert numeric - set(ATARI_FLAG_RANGES) == {"batch_size", "num_iterations", "num_random_iterations"}  # filled in
    args = Args(teacher="stoc")
    check_ranges(args, ATARI_FLAG_RANGES)  # the defaults are in range, and with a preset's parameters pass the checks
    fill_in_runtime_args(args)
    check_atari_args(args, FRAME_STACK)


@pytest.mark.parametrize("name, interval", ATARI_FLAG_RANGES.items())
def test_a_flag_out_of_its_range_stops_with_a_one_line_error(name, interval):
    for value in outside(interval, numeric_kind(Args, name)):
        with pytest.raises(SystemExit, match=re.escape(f"--{name.replace('_', '-')} must be in {interval}, got")):
            check_ranges(Args(**{name: value}), ATARI_FLAG_RANGES)


# Pong, where the random policy loses points often: a reward model that is weak after one pre-training epoch and
# learns while RL runs; 60 labels before RL, 90 more in it
PONG = ["--env-id", "PongNoFrameskip-v4", "--num-envs", "2", "--log-interval", "40",
        "--num-labels", "150", "--initial-labels", "60", "--segment-length", "10", "--label-buffer-size", "200",
        "--pretrain-epochs", "1", "--pool-size", "2000", "--reward-batch-size", "8", "--reward-publish-every", "4",
        "--reward-dropout", "0", "--reward-learning-rate", "1e-3"]  # fmt: skip


def fresh_pair_accuracy(reward_ensembles, num_pairs=1000, segment_length=10, seed=12345):
    """Each ensemble's accuracy, by its members' mean, on the oracle's decided labels of the same fresh pairs of
    random Pong play, never trained on."""
    pool = SegmentPool(6000, 2, segment_length, 1)  # the pairs overlap: each step's reward is computed once, below
    load_benchmark("atari_pretraining").random_play("PongNoFrameskip-v4", 2, pool.capacity, pool, seed)
    torch.manual_seed(seed)
    pairs = pool.sample_pairs(num_pairs)
    _, _, rewards, ends = pool.cut(pairs)
    mu = oracle_label(oracle_rewards(rewards, ends, oracle_end_penalty("PongNoFrameskip-v4", None)).sum(-1))
    decided = mu != 0.5
    every_step = pool.valid_starts(length=1)
    step, env = every_step.unbind(-1)
    stacks = stack_frames(pool.cut(every_step, length=1)[0])[:, 0]
    accuracies = []
    for reward_ensemble in reward_ensembles:
        reward_ensemble.eval()
        with torch.no_grad():
            step_rewards = torch.cat([reward_ensemble.member_rewards(batch).mean(0) for batch in stacks.split(256)])
        pool.member_rewards[step % pool.capacity, env, 0] = step_rewards
        first, second = pool.member_returns(pairs)[0].unbind(-1)
        accuracies.append(((first > second).float() == mu)[decided].float().mean().item())
    return accuracies, int(decided.sum())


@pytest.mark.slow
def test_the_reward_trainer_process_sends_new_versions_and_its_held_out_accuracy_rises(tmp_path):
    command = [sys.executable, str(REPO / "prefa2c_atari.py"), "--no-cuda", *PONG, "--total-timesteps", "12000"]
    command.append("--save-model")
    proc = subprocess.Popen(command, cwd=tmp_path, env=dict(os.environ, OMP_NUM_THREADS="1"), text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT)  # fmt: skip
    published = None  # the first version the test sees: the pre-trained one, or one soon after
    while published is None and proc.poll() is None:
        published = next((tmp_path / "runs").glob("*/reward_fitter.pt"), None)
        time.sleep(0.05)
    first_version = torch.load(published, weights_only=False)
    stdout, _ = proc.communicate(timeout=600)
    assert proc.returncode == 0, stdout[-3000:]
    (run_dir,) = (tmp_path / "runs").iterdir()
    logged = scalars(run_dir)
    versions = logged["reward/version"]
    assert versions[0] == 1 and len(versions) >= 5 and versions == sorted(set(versions))  # each taken up once
    assert min(logged["reward/trainer_pairs_per_second"][1:]) > 0
    assert re.search(r"reward v\d+ \(\d+\.\d pairs/s\)", stdout)
    # Held out: fresh pairs, the same for both versions (the run's own held-out accuracy is on a few dozen pairs
    # that change as labels come, too noisy to compare versions by)
    early, last = RewardEnsemble(ensemble_size=3, dropout=0.0), RewardEnsemble(ensemble_size=3, dropout=0.0)
    early.load_state_dict(first_version["fitter"]["reward_ensemble"])
    last.load_state_dict(torch.load(next(run_dir.glob("*.cleanrl_model")), weights_only=False)["reward_ensemble"])
    (early_accuracy, last_accuracy), decided = fresh_pair_accuracy([early, last])
    # version 1 scores 0.66 on the 343 decided pairs. Over 8,000 steps the last scored 0.80, 0.89, 0.85 and 0.88 in
    # four runs here (44-48 versions), but 0.70 in CI, on a busier machine; in between, a version may dip to 0.52 on
    # the few labels it has. The run is 12,000 steps since, and the margin 0.03.
    message = (len(versions), versions[-1], early_accuracy, last_accuracy, decided)
    assert last_accuracy > early_accuracy + 0.03, message


@pytest.mark.slow
def test_a_dead_reward_trainer_ends_the_run_in_one_line_keeps_the_labels_and_resume_continues(run_script, tmp_path):
    # the checkpoint written when RL starts is the one resumed from; one every iteration would triple the test's time
    command = [sys.executable, str(REPO / "prefa2c_atari.py"), "--no-cuda", *PONG, "--total-timesteps", "3000"]
    proc = subprocess.Popen(command, cwd=tmp_path, env=dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1"),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    lines = []
    while not (lines and lines[-1].startswith("global_step=1600, SPS=")):  # in RL, a few versions taken up
        lines.append(proc.stdout.readline())
        assert lines[-1], "".join(lines)
    (trainer_pid,) = [int(line.split()[-1]) for line in lines if line.startswith("reward trainer: process")]
    os.kill(trainer_pid, signal.SIGKILL)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 1 and "Traceback" not in stderr
    error = stderr.strip().splitlines()[-1]
    assert error.startswith(f"error: the reward trainer (process {trainer_pid}) died") and "--resume runs/" in error
    (run_dir,) = (tmp_path / "runs").iterdir()
    with sqlite3.connect(run_dir / "preferences.sqlite") as con:
        assert con.execute("PRAGMA integrity_check").fetchone() == ("ok",)
        (num_labels,) = con.execute("SELECT COUNT(*) FROM labels").fetchone()
    logged = int(re.findall(r"labels=(\d+)", "".join(lines) + stdout)[-1])
    assert num_labels >= max(logged, 60)  # every label counted is on disk

    resumed = run_script("prefa2c_atari.py", "--resume", f"runs/{run_dir.name}")
    assert "reward trainer: process" in resumed.stdout and "random-policy phase" not in resumed.stdout
    assert "done: 3000 steps" in resumed.stdout and "150 labels of the budget's 150" in resumed.stdout


@pytest.mark.slow
def test_a_killed_run_takes_its_reward_trainer_with_it_even_in_pre_training(tmp_path):
    command = [sys.executable, str(REPO / "prefa2c_atari.py"), "--no-cuda", *PONG, "--total-timesteps", "8000"]
    command += ["--pretrain-epochs", "1000"]
    proc = subprocess.Popen(command, cwd=tmp_path, env=dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1"),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip
    lines = [proc.stdout.readline()]
    while not lines[-1].startswith("reward trainer: process"):
        lines.append(proc.stdout.readline())
        assert lines[-1], "".join(lines)
    trainer_pid = int(lines[-1].split()[-1])
    time.sleep(5)  # pre-training has begun
    proc.kill()  # as a session's end or `kill -9` does: the trainer, a daemon process, is not ended for it
    proc.wait()
    deadline = time.time() + 60
    while time.time() < deadline and not zombie(trainer_pid):
        time.sleep(0.5)
    assert zombie(trainer_pid), "the trainer outlived its run"


def zombie(pid: int) -> bool:
    """Whether process `pid` has ended, not yet reaped (or already gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] == "Z"
    except FileNotFoundError:
        return True


def test_resume_keeps_each_members_held_out_pairs(run_script, tmp_path):
    """A resumed run's reward trainer restores the bootstrap counts of the labels it kept (a ring of 8): redrawn, a
    member would validate on pairs it trained on."""
    flags = [*TINY, "--num-labels", "10", "--initial-labels", "4", "--label-buffer-size", "8", "--pretrain-epochs",
             "3", "--pool-size", "400", "--reward-batch-size", "4", "--reward-norm-steps", "8",
             "--reward-pairs-per-step", "0.05", "--checkpoint-interval", "0"]  # fmt: skip
    run_script("prefa2c_atari.py", *flags, "--save-model")
    (run_dir,) = (tmp_path / "runs").iterdir()

    def counts_by_row(fitted: dict) -> dict[int, list]:  # database row -> its counts, for the rows the ring kept
        first = fitted["labels"] - len(fitted["bootstrap_counts"])
        return {first + i: counts.tolist() for i, counts in enumerate(fitted["bootstrap_counts"])}

    def model() -> dict:
        saved = torch.load(next(run_dir.glob("*.cleanrl_model")), weights_only=False)
        return counts_by_row(dict(labels=saved["reward_labels"], bootstrap_counts=saved["bootstrap_counts"]))

    before = model()
    at_checkpoint = counts_by_row(torch.load(run_dir / "checkpoint.pt", weights_only=False)["reward_fitter"])
    # continued to twice the steps, so that the resumed trainer publishes versions of its own
    run_script("prefa2c_atari.py", "--resume", f"runs/{run_dir.name}", "--total-timesteps", "4000")
    after = model()
    rows = set(before) & set(at_checkpoint) & set(after)
    assert len(rows) >= 4 and all(after[row] == before[row] for row in rows), (rows, before, after)


@pytest.mark.slow
def test_synchronous_reward_fitting_repeats_bit_for_bit(run_script, tmp_path):
    flags = [*TINY, "--num-labels", "10", "--initial-labels", "4", "--label-buffer-size", "8", "--pretrain-epochs",
             "3", "--pool-size", "400", "--reward-batch-size", "4", "--reward-norm-steps", "8",
             "--reward-pairs-per-step", "0.05", "--reward-publish-every", "1", "--no-async-reward",
             "--total-timesteps", "1000"]  # fmt: skip
    for name in ["first", "second"]:
        run_script("prefa2c_atari.py", *flags, "--exp-name", name)
    first, second = (scalars(next((tmp_path / "runs").glob(f"*{name}*"))) for name in ["first", "second"])
    assert len(first["reward/version"]) >= 5  # the reward model changed during RL
    for tag in ["charts/episodic_return", "charts/learned_return", "reward/val_loss", "losses/value_loss"]:
        assert first[tag] == second[tag], tag
