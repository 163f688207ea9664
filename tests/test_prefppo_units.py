"""Unit tests of the pieces of prefppo_continuous.py, each against a value known in advance."""

import dataclasses
import math
import re

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import assert_l2_steps, assert_one_line_error, numeric_kind, outside
from gymnasium.wrappers.utils import RunningMeanStd

from prefppo_continuous import (
    FIXED_HORIZON_TASKS,
    L2_RANGE,
    Agent,
    Args,
    OracleReward,
    Preferences,
    RewardEnsemble,
    SegmentPool,
    adapt_l2,
    fill_in_runtime_args,
    labels_wanted,
    learned_rewards,
    make_env,
    normalize_obs,
    oracle_label,
    pick_queries,
    preference_loss,
    scale_rewards,
    train_reward_ensemble,
    truncation_values,
)
from prefrl_utils.checks import FLAG_RANGES, check_ranges
from prefrl_utils.offline import sample_segments


def standard_episode(env_id: str, actions: np.ndarray, seed: int) -> tuple[float, int]:
    """The standard env's return and length, stepped with `actions` from `reset(seed)` to its first end: what a fixed
    horizon's episode must report as its standard one."""
    standard = gym.make(env_id)
    standard.reset(seed=seed)
    standard_return = 0.0
    for length, action in enumerate(actions, start=1):
        _, reward, terminated, truncated, _ = standard.step(action)
        standard_return += reward
        if terminated or truncated:
            return standard_return, length
    return standard_return, len(actions)


def test_bradley_terry_loss_matches_hand_computation():
    returns = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 2.0]])
    mu = torch.tensor([1.0, 0.0, 0.5])
    p = 1 / (1 + math.exp(-1.0))  # P[first preferred] for returns (1, 0)
    q = 1 / (1 + math.exp(2.0))  # for returns (0, 2)
    expected_clean = [-math.log(p), -math.log(1 - p), -0.5 * math.log(q) - 0.5 * math.log(1 - q)]
    assert preference_loss(returns, mu, 0.0).tolist() == pytest.approx(expected_clean, rel=1e-6)
    noisy = lambda x: 0.9 * x + 0.05  # noqa: E731
    expected_noisy = [
        -math.log(noisy(p)),
        -math.log(noisy(1 - p)),
        -0.5 * math.log(noisy(q)) - 0.5 * math.log(noisy(1 - q)),
    ]
    assert preference_loss(returns, mu, 0.1).tolist() == pytest.approx(expected_noisy, rel=1e-6)
    # by hand: -ln(0.9 * 0.7310586 + 0.05) = -ln(0.7079527)
    assert preference_loss(returns, mu, 0.1)[0].item() == pytest.approx(0.345378, abs=1e-6)


def test_noise_mixture_bounds_the_loss_of_a_confident_mistake():
    returns = torch.tensor([[0.0, 100.0]])
    mu = torch.tensor([1.0])
    # P' = 0.9 P + 0.05 never falls below 0.05, so a confident mistake costs at most -ln 0.05 ...
    assert preference_loss(returns, mu, 0.1).item() == pytest.approx(-math.log(0.05), rel=1e-4)
    # ... while without the mixture it grows with the margin.
    assert preference_loss(returns, mu, 0.0).item() == pytest.approx(100.0, rel=1e-4)


def test_oracle_prefers_higher_true_return_and_ties_are_half():
    true_returns = torch.tensor([[3.0, 1.0], [-2.0, 5.0], [4.0, 4.0]])
    assert oracle_label(true_returns).tolist() == [1.0, 0.0, 0.5]


def constructed_ensemble(slopes):
    """Member k's reward is slopes[k] * obs[0] for positive obs, by setting the weights by hand."""
    k = len(slopes)
    ensemble = RewardEnsemble(obs_dim=1, act_dim=1, ensemble_size=k, dropout=0.0)
    with torch.no_grad():
        first, second, last = (layer for layer in ensemble.net if hasattr(layer, "weight"))
        for layer in (first, second, last):
            layer.weight.zero_()
            layer.bias.zero_()
        first.weight[:, 0, 0] = 1.0
        second.weight[:, 0, 0] = 1.0
        last.weight[:, 0, 0] = torch.tensor(slopes)
    return ensemble


def test_picker_returns_the_highest_variance_pairs():
    # Members with slopes 1, -1 and 0 disagree more the larger the gap between the two segments' obs sums.
    ensemble = constructed_ensemble([1.0, -1.0, 0.0])
    num_pairs, length = 20, 5
    gaps = torch.randperm(num_pairs).float() * 0.1
    seg_obs = torch.ones(num_pairs, 2, length, 1)
    seg_obs[:, 0] += gaps.view(-1, 1, 1) / length  # first segment's summed obs is larger by gap
    seg_actions = torch.zeros(num_pairs, 2, length, 1)
    picked = pick_queries(ensemble, seg_obs, seg_actions, 5, "disagreement")
    assert set(picked.tolist()) == set(gaps.topk(5).indices.tolist())
    assert pick_queries(ensemble, seg_obs, seg_actions, 5, "random").tolist() == [0, 1, 2, 3, 4]


def test_adaptive_l2_moves_the_right_way():
    l2 = torch.tensor([1e-3, 1e-3, 1e-3])
    train = torch.tensor([1.0, 1.0, 1.0])
    val = torch.tensor([2.0, 1.0, 1.3])  # overfitting, too regularised, in the band
    new = adapt_l2(l2, train, val)
    assert new[0] > 1e-3 and new[1] < 1e-3 and new[2] == pytest.approx(1e-3)
    # within its bounds: a member stuck above the band stops at the top, one below it at the bottom
    bounded = adapt_l2(torch.tensor([1e-2, 1e-4, 1e-3]), train, val, bounds=(1e-4, 1e-2))
    assert bounded.tolist() == pytest.approx([1e-2, 1e-4, 1e-3])
    # the default range around --reward-l2 1e-3, on standardised inputs: up to 0.01, not to the 0.19 and more at
    # which 200 pre-training epochs left Reacher's reward model at 0.83 accuracy (0.89 with 0.01, NOTEBOOK)
    default = tuple(f * Args.reward_l2 for f in L2_RANGE)
    assert adapt_l2(torch.tensor([0.005]), train[:1], val[:1], bounds=default).item() == pytest.approx(0.0055)
    assert adapt_l2(torch.tensor([0.0095]), train[:1], val[:1], bounds=default).item() == pytest.approx(0.01)
    assert adapt_l2(torch.tensor([1.05e-4]), train[:1], val[1:2], bounds=default).item() == pytest.approx(1e-4)


def test_l2_takes_a_full_step_only_after_an_epoch_of_pairs():
    torch.manual_seed(0)
    db = Preferences(5, 2, 1, 3)
    obs, actions = torch.randn(640, 2, 5, 2), torch.randn(640, 2, 5, 1)
    db.add(obs, actions, oracle_label(obs.sum((-1, -2))), obs.sum((-1, -2)))
    ensemble = RewardEnsemble(obs_dim=2, act_dim=1, ensemble_size=3, dropout=0.0)
    optimizer, l2 = torch.optim.Adam(ensemble.parameters(), lr=3e-4), torch.full((3,), 1e-3)
    for num_updates, step in [(1, 0.1), (10, 1.0)]:  # 64 of D's 640 pairs, then all of them
        assert_l2_steps(
            lambda l2, n=num_updates: train_reward_ensemble(ensemble, optimizer, db, l2, n, 64, 0.1, "cpu")[0], l2, step
        )


def test_a_member_with_no_held_out_pair_has_no_validation_score():
    torch.manual_seed(0)
    db = Preferences(5, 2, 1, 3)
    obs, actions = torch.randn(64, 2, 5, 2), torch.randn(64, 2, 5, 1)
    db.add(obs, actions, oracle_label(obs.sum((-1, -2))), obs.sum((-1, -2)))
    db.counts[:, 0] = 1  # member 0 trains on every pair
    ensemble = RewardEnsemble(obs_dim=2, act_dim=1, ensemble_size=3, dropout=0.0)
    optimizer, l2 = torch.optim.Adam(ensemble.parameters(), lr=3e-4), torch.full((3,), 1e-3)
    new_l2, _, val_loss, val_accuracy = train_reward_ensemble(ensemble, optimizer, db, l2, 4, 64, 0.1, "cpu")
    # NaN, not 0: the logged mean (nanmean) is then over the members that did hold pairs out
    assert val_loss[0].isnan() and val_accuracy[0].isnan()
    assert val_loss[1:].isfinite().all() and val_accuracy[1:].isfinite().all()
    assert val_accuracy.nanmean() == pytest.approx(val_accuracy[1:].mean().item())
    assert new_l2[0] == l2[0]  # and its L2 stays, having no validation loss to adapt to
    assert new_l2[1:].isfinite().all()


def test_schedule_starts_at_a_quarter_and_spends_the_budget():
    wanted = [labels_wanted(t, 1_000_000, 1400, 0.25, 2e6) for t in range(0, 1_000_001, 2048)]
    assert wanted[0] == 350
    assert labels_wanted(1_000_000, 1_000_000, 1400, 0.25, 2e6) == 1400
    assert all(a <= b for a, b in zip(wanted, wanted[1:], strict=False))
    # the rate decays: the first half of the run asks more labels than the second
    half = labels_wanted(500_000, 1_000_000, 1400, 0.25, 2e6)
    assert half - 350 > 1400 - half
    # in between, by hand: 350 + floor(1050 ln(1 + T / 2e6) / ln(1.5)), e.g. T = 500k: 1050 x 0.22314 / 0.40547
    # = 577.86; and after the budget's end nothing more
    for rl_step, expected in [(2048, 352), (250_000, 655), (500_000, 927), (999_999, 1399), (2_000_000, 1400)]:
        assert labels_wanted(rl_step, 1_000_000, 1400, 0.25, 2e6) == expected, rl_step
    assert labels_wanted(500_000, 1_000_000, 1400, 0.25, 5e5) == 350 + math.floor(1050 * math.log(2) / math.log(3))


def test_bootstrap_holds_out_one_over_e():
    db = Preferences(2, 1, 1, 3)
    db.add(torch.zeros(20000, 2, 2, 1), torch.zeros(20000, 2, 2, 1), torch.ones(20000), torch.zeros(20000, 2))
    held_out = (db.counts == 0).float().mean(0)
    assert held_out.tolist() == pytest.approx([math.exp(-1)] * 3, abs=0.015)
    assert db.counts.mean().item() == pytest.approx(1.0, abs=0.02)  # |D| draws with replacement per member


def test_reward_normalisation_sets_each_member_then_their_mean_to_mean_zero_std_one():
    torch.manual_seed(0)
    ensemble = RewardEnsemble(obs_dim=3, act_dim=2, ensemble_size=3, dropout=0.0)
    obs, actions = torch.randn(2500, 2, 3) * 4 + 2, torch.rand(2500, 2, 2)  # (steps, envs, features), as a rollout
    for center in [True, False]:
        returned = ensemble.fit_normalization(obs, actions, center=center)
        with torch.no_grad():
            members = ensemble.member_rewards(obs, actions).flatten(1)  # (3, 5000), raw
            reward = ensemble(obs, actions)
        assert reward.shape == (2500, 2) and torch.allclose(returned, reward, atol=1e-5)
        # each member on its own first (Sec. 2.2.3): mean 0 and std 1, or only a root mean square of 1 uncentred
        per_member = (members - ensemble.member_mean[:, None]) / ensemble.member_std[:, None]
        spread = per_member.std(1) if center else per_member.pow(2).mean(1).sqrt()
        assert spread.tolist() == pytest.approx([1.0] * 3, abs=1e-4)
        assert per_member.mean(1).tolist() == pytest.approx([0.0] * 3, abs=1e-4) or not center
        assert not members.std(1).tolist() == pytest.approx([1.0] * 3, abs=0.05)  # raw, they are not
        # then their mean, normalised again: the reward PPO gets, by hand
        mean = per_member.mean(0)
        by_hand = (mean - mean.mean()) / mean.std() if center else mean / mean.pow(2).mean().sqrt()
        assert reward.flatten().tolist() == pytest.approx(by_hand.tolist(), abs=1e-4)


def test_pool_segments_never_cross_an_episode_end():
    num_steps, num_envs, length = 50, 2, 6
    ends = torch.zeros(num_steps, num_envs)
    ends[9, 0] = ends[30, 0] = ends[20, 1] = 1  # last steps of episodes
    episode = torch.cat([torch.zeros(1, num_envs), ends.cumsum(0)[:-1]])  # episode index of each step
    obs = torch.stack([torch.arange(num_steps).float().expand(num_envs, -1).T, episode], -1)  # (step, episode)
    pool = SegmentPool(1, length)
    pool.add(obs, torch.zeros(num_steps, num_envs, 1), torch.zeros(num_steps, num_envs), obs, ends)
    seg_obs, _, _, seg_states = pool.sample_pairs(500)
    assert torch.equal(seg_states, seg_obs)  # simulator states travel with their steps
    steps, episodes = seg_obs[..., 0], seg_obs[..., 1]
    assert (episodes == episodes[..., :1]).all()  # one episode per segment
    assert (steps[..., 1:] - steps[..., :-1] == 1).all()  # consecutive steps
    assert steps.max() <= num_steps - 1


def test_pool_pairs_are_of_two_different_segments():
    obs = torch.arange(8.0).reshape(4, 2, 1)  # 4 steps, 2 envs: each step's observation its own number
    pool = SegmentPool(1, 3)  # 2 segments an env
    pool.add(obs, torch.zeros(4, 2, 1), torch.zeros(4, 2), obs, torch.zeros(4, 2))
    seg_obs = pool.sample_pairs(1000).obs
    assert not (seg_obs[:, 0] == seg_obs[:, 1]).all((1, 2)).any()
    assert len(seg_obs[:, 0, 0].unique()) == 4 and len(seg_obs[:, 1, 0].unique()) == 4  # each of the 4, either side


def test_pool_keeps_each_rollout_after_its_buffers_are_overwritten():
    # the training loop fills the same (T, E, ...) buffers every rollout; the pool must hold what each one held
    obs, rewards, states = torch.zeros(20, 1, 2), torch.zeros(20, 1), torch.zeros(20, 1, 2)
    pool = SegmentPool(3, 5)
    for rollout in range(3):
        obs[:], rewards[:], states[:] = rollout, rollout, rollout
        pool.add(obs, torch.full((20, 1, 1), float(rollout)), rewards, states, torch.zeros(20, 1))
    seg_obs, seg_actions, seg_rewards, seg_states = sample_segments(pool, 300)
    assert set(seg_actions.unique().tolist()) == {0.0, 1.0, 2.0}  # segments from all three rollouts
    assert torch.equal(seg_obs[..., :1], seg_actions)  # each step's observation with its own action
    assert torch.equal(seg_rewards, seg_actions[..., 0]) and torch.equal(seg_states, seg_obs)


def test_pool_segment_that_reaches_a_termination_goes_on_in_the_absorbing_state():
    num_steps, num_envs, length = 40, 2, 6
    ends, terminations = torch.zeros(num_steps, num_envs), torch.zeros(num_steps, num_envs)
    ends[9, 0] = terminations[9, 0] = 1  # env 0 falls on step 9
    ends[20, 1] = 1  # env 1 reaches a time limit on step 20: no segment may span it
    steps = torch.arange(num_steps).float().expand(num_envs, -1).T
    obs = torch.stack([steps, torch.arange(num_envs).float().expand(num_steps, -1)], -1)  # (step, env)
    pool = SegmentPool(1, length)
    pool.add(obs, obs + 100, torch.ones(num_steps, num_envs), obs, ends, terminations)
    seg_obs, seg_actions, seg_rewards, seg_states = sample_segments(pool, 2000)
    ended = seg_obs.isnan().all(-1)
    assert torch.equal(ended, seg_actions.isnan().all(-1)) and not seg_obs[~ended].isnan().any()
    assert (seg_rewards == (~ended).float()).all()  # the absorbing state earns 0
    alive_steps = (~ended).sum(-1)
    first, env = seg_obs[:, 0, 0], seg_obs[:, 0, 1]
    falls = (env == 0) & (first <= 9) & (first > 9 - length + 1)
    assert falls.any() and (alive_steps[falls] == 10 - first[falls]).all()  # alive up to the fall, step 9, included
    assert (alive_steps[~falls] == length).all()
    assert (ended[:, 1:] >= ended[:, :-1]).all()  # once ended, always ended
    assert not ((env == 1) & (first <= 20) & (first > 20 - length + 1)).any()  # never across the time limit
    last = seg_states[torch.arange(len(seg_states)), alive_steps - 1]
    assert torch.equal(
        seg_states[ended], last.unsqueeze(1).expand_as(seg_states)[ended]
    )  # the clip holds its last frame


def test_absorbing_state_earns_zero_and_comparisons_with_ended_segments_learn_the_offset():
    """Equal-length segments cannot tell a reward from the reward plus a constant; a segment that ended early can:
    with a teacher who prefers staying alive (+1 a step) the learned reward of living comes out positive, with one who
    prefers ending (-1 a step) negative, and the unshifted normalisation keeps that sign for PPO."""
    torch.manual_seed(0)
    length, num_pairs = 10, 300
    alive_steps = torch.randint(1, length + 1, (num_pairs, 2))
    obs = torch.randn(num_pairs, 2, length, 3)
    obs[torch.arange(length) >= alive_steps.unsqueeze(-1)] = math.nan
    actions = torch.where(obs[..., :1].isnan(), math.nan, torch.zeros(num_pairs, 2, length, 1))
    ensemble = RewardEnsemble(obs_dim=3, act_dim=1, ensemble_size=1, dropout=0.0)
    assert (ensemble.member_rewards(obs, actions)[:, obs[..., 0].isnan()] == 0).all()
    for sign in (1.0, -1.0):
        ensemble = RewardEnsemble(obs_dim=3, act_dim=1, ensemble_size=1, dropout=0.0)
        optimizer = torch.optim.Adam(ensemble.parameters(), lr=1e-2)
        mu = oracle_label(sign * alive_steps.float())
        for _ in range(300):
            loss = preference_loss(ensemble.segment_returns(obs, actions), mu, label_noise=0.1).mean()
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        rollout = torch.randn(500, 1, 3)
        reward = ensemble.fit_normalization(rollout, torch.zeros(500, 1, 1), center=False)
        assert reward.pow(2).mean().item() == pytest.approx(1.0, abs=1e-4)
        assert (torch.sign(reward) == sign).float().mean() > 0.95


def test_learned_rewards_centre_on_the_rollout_until_a_segment_ends_then_scale_on_the_labelled_segments():
    torch.manual_seed(0)
    ensemble = RewardEnsemble(obs_dim=3, act_dim=1, ensemble_size=3, dropout=0.0)
    db = Preferences(5, 3, 1, 3)
    seg_obs, seg_actions = torch.randn(40, 2, 5, 3), torch.zeros(40, 2, 5, 1)
    db.add(seg_obs, seg_actions, torch.ones(40), torch.zeros(40, 2))
    rollout, rollout_actions = torch.randn(100, 2, 3), torch.zeros(100, 2, 1)
    reward = learned_rewards(ensemble, db, rollout, rollout_actions)
    assert reward.mean().item() == pytest.approx(0.0, abs=1e-5) and reward.std().item() == pytest.approx(1.0, abs=1e-5)

    ended = seg_obs.clone()
    ended[:, 0, 3:] = math.nan  # the first segment of each pair ended after 3 steps
    db.add(ended, torch.where(ended[..., :1].isnan(), math.nan, seg_actions), torch.ones(40), torch.zeros(40, 2))
    standing = rollout[0, 0].expand(100, 2, 3)  # one state over and over: the rollout's std is 0
    reward = learned_rewards(ensemble, db, standing, rollout_actions)
    alive = ~db.obs.isnan().any(-1)  # by hand: each member / its root mean square on D's steps, averaged, / its RMS
    members = ensemble.member_rewards(db.obs[alive], db.actions[alive])
    rms = members.pow(2).mean(1).sqrt()
    average = (members / rms.unsqueeze(1)).mean(0)
    state = ensemble.member_rewards(standing[:1, :1], rollout_actions[:1, :1]).flatten()
    expected = (state / rms).mean() / average.pow(2).mean().sqrt()
    assert torch.allclose(reward, expected.expand(100, 2), rtol=1e-4)  # not centred, not blown up by the rollout
    with torch.no_grad():  # a member that L2 has flattened to a constant reward of living: its std is 0
        ensemble.net[-1].weight[2] = 0.0
        ensemble.net[-1].bias[2] = 0.2
    reward = learned_rewards(ensemble, db, rollout, rollout_actions)
    assert reward.pow(2).mean().sqrt().item() < 3  # stays of order 1 (divided by its std, it would be 0.2 / 1e-8)


def test_training_env_never_terminates_and_reports_the_standard_return():
    actions = np.random.default_rng(0).uniform(-1, 1, (1000, 3))
    env = make_env("Hopper-v5", 0, False, "", fixed_horizon=True)()  # the oracle's reward, as a fixed horizon pays
    env.reset(seed=3)
    fixed_return = 0.0
    for t, action in enumerate(actions):
        _, reward, terminated, truncated, info = env.step(action)
        fixed_return += reward
        # the oracle's Hopper reward: forward progress, the control cost, +1 while healthy, -1 where it would have ended
        healthy_term = 1.0 if env.unwrapped.is_healthy else -1.0
        assert reward == pytest.approx(info["reward_forward"] + info["reward_ctrl"] + healthy_term)
        assert not terminated
        assert truncated == (t == 999)
    standard_return, length = standard_episode("Hopper-v5", actions, seed=3)
    assert length < 200  # a random Hopper falls early
    assert info["standard_length"] == length
    assert info["standard_return"] == pytest.approx(standard_return, rel=1e-9)
    assert info["training_return"] == pytest.approx(fixed_return, rel=1e-9)
    assert fixed_return < -500  # lying on the ground for most of the episode costs 1 per step, less what it crawls


def test_by_default_the_learner_sees_the_standard_termination_and_the_oracles_reward():
    env = OracleReward(gym.make("Hopper-v5"), oracle_reward=True)
    env.reset(seed=3)
    steps = 0
    for action in np.random.default_rng(0).uniform(-1, 1, (1000, 3)):
        _, reward, terminated, truncated, info = env.step(action)
        steps += 1
        healthy_term = 1.0 if env.unwrapped.is_healthy else -1.0  # unhealthy only on the step that ends the episode
        assert info["reward_ctrl"] < 0 and reward == pytest.approx(
            info["reward_forward"] + info["reward_ctrl"] + healthy_term
        )
        assert terminated == (not env.unwrapped.is_healthy)
        if terminated or truncated:
            break
    assert terminated and steps < 200  # a random Hopper falls early, and the episode ends there
    assert info["standard_length"] == steps


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--env-id", "CartPole-v1"], "continuous actions"),
        (["--env-id", "Hoppper-v5"], "unknown env id"),
        (["--num-labels", "0"], "--num-labels"),
        (["--env-id", "Reacher-v5", "--segment-length", "60"], "--segment-length"),
        (["--total-timesteps", "10000", "--num-labels", "1400"], "label budget too large"),
        (["--total-timesteps", "100"], "less than one rollout"),
        (["--num-minibatches", "0"], "--num-minibatches must be in [1, inf), got 0"),  # was a ZeroDivisionError
        (["--num-minibatches", "4096"], "more than the 2048 steps of a rollout"),
        (["--gamma", "nan"], "--gamma must be in [0, 1], got nan"),
    ],
)
def test_bad_input_gives_one_line_error(run_script, flags, message):
    assert_one_line_error(run_script("prefppo_continuous.py", *flags, check=False, timeout=120), message)


def test_every_numeric_flag_has_a_range():
    numeric = {field.name for field in dataclasses.fields(Args) if re.search(r"\b(int|float)\b", str(field.type))}
    filled_in = {"batch_size", "minibatch_size", "num_iterations", "num_random_iterations", "pool_rollouts"}
    assert numeric - set(FLAG_RANGES) == filled_in
    check_ranges(Args(teacher="stoc", teacher_beta=2.0, target_kl=0.02), FLAG_RANGES)  # defaults and given ones


@pytest.mark.parametrize("name, interval", FLAG_RANGES.items())
def test_a_flag_out_of_its_range_stops_with_a_one_line_error(name, interval):
    for value in outside(interval, numeric_kind(Args, name)):
        with pytest.raises(SystemExit, match=re.escape(f"--{name.replace('_', '-')} must be in {interval}, got")):
            check_ranges(Args(**{name: value}), FLAG_RANGES)


def test_default_segment_length_follows_the_table():
    args = Args(env_id="HalfCheetah-v5")
    fill_in_runtime_args(args)
    assert args.segment_length == 30
    args = Args(env_id="InvertedPendulum-v5")  # rl-teacher's 15 steps
    fill_in_runtime_args(args)
    assert args.segment_length == 15
    args = Args(env_id="Pusher-v5")  # not in the table: 1.5 s of 0.05 s steps
    fill_in_runtime_args(args)
    assert args.segment_length == 30


def test_fixed_horizon_by_default_where_the_table_says_for_learned_rewards_only():
    cases = [
        (dict(env_id="Ant-v5"), True),
        (dict(env_id="Hopper-v5"), False),
        (dict(env_id="Ant-v5", reward_source="env"), False),  # the baseline is PPO on the standard env
        (dict(env_id="Ant-v5", fixed_horizon=False), False),  # a given --fixed-horizon wins
        (dict(env_id="Hopper-v5", fixed_horizon=True), True),
        (dict(env_id="Hopper-v5", reward_source="env", fixed_horizon=True), True),
    ]
    for fields, fixed_horizon in cases:
        args = Args(**fields)
        fill_in_runtime_args(args)
        assert args.fixed_horizon is fixed_horizon, fields


TORSO = {"Hopper-v5": dict(height=1, angle=2), "Walker2d-v5": dict(height=1, angle=2), "Ant-v5": dict(height=2)}


@pytest.mark.parametrize("env_id", TORSO)
def test_the_fixed_horizon_tasks_are_those_whose_random_episodes_end_in_a_bounce(env_id):
    """A bounce (the torso above healthy_z_range) is a state the body lands from by itself, which a learner can reach
    to end an episode on purpose; Hopper and Walker2d end when they tilt past healthy_angle_range."""
    env = gym.wrappers.ClipAction(gym.make(env_id))
    sim = env.unwrapped
    qpos = TORSO[env_id]  # the entries of sim.data.qpos that the healthy ranges bound
    rng = np.random.default_rng(0)
    ends = []
    for episode in range(20):
        env.reset(seed=episode)
        terminated = truncated = False
        while not (terminated or truncated):
            _, _, terminated, truncated, _ = env.step(rng.normal(size=env.action_space.shape))
        if terminated:
            bounced = sim.data.qpos[qpos["height"]] > sim._healthy_z_range[1]
            tilted = (
                "angle" in qpos
                and not sim._healthy_angle_range[0] < sim.data.qpos[qpos["angle"]] < sim._healthy_angle_range[1]
            )
            ends.append("bounce" if bounced else "tilt" if tilted else "other")
    assert len(ends) >= 15
    in_table = env_id.split("-")[0] in FIXED_HORIZON_TASKS
    assert set(ends) == ({"bounce"} if in_table else {"tilt"})


def test_fixed_horizon_on_a_pendulum_reports_the_standard_episode_up_to_where_it_ends():
    """InvertedDoublePendulum has no terminate_when_unhealthy: the env's own termination is hidden from the learner,
    and the standard episode is the part up to the first one."""
    env = make_env("InvertedDoublePendulum-v5", 0, False, "", fixed_horizon=True)()
    actions = np.random.default_rng(0).uniform(-1, 1, (1000, env.action_space.shape[0]))
    env.reset(seed=3)
    for t, action in enumerate(actions):
        _, _, terminated, truncated, info = env.step(action)
        assert not terminated
        assert truncated == (t == 999)
    standard_return, standard_length = standard_episode("InvertedDoublePendulum-v5", actions, seed=3)
    assert standard_length < 100  # random actions end the standard episode early
    assert info["standard_length"] == standard_length
    assert info["standard_return"] == pytest.approx(standard_return, rel=1e-9)


@pytest.mark.parametrize("env_id", ["HalfCheetah-v5", "Hopper-v5", "Ant-v5"])
def test_a_resumed_episode_goes_on_as_it_would_have(env_id):
    """episodes_in_progress / resume_episodes: a checkpoint 10 steps before the time limit, restored into fresh envs
    (reset with another seed), goes on to the same observations, rewards and truncation at step 1000, with the same
    standard and training returns; the random generators as they were. Under the fixed horizon Hopper runs on after
    its fall, so its standard episode (ended then) is carried across the checkpoint too; Ant's reward reads the body
    positions the last step left, before it steps."""
    from prefrl_utils.checkpoint import episodes_in_progress, resume_episodes

    def vector_env():
        fns = [make_env(env_id, 0, False, "", fixed_horizon=True, oracle_reward=True)]
        return gym.vector.SyncVectorEnv(fns, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)

    actions = np.random.default_rng(0).uniform(-1, 1, (1012, 1, vector_env().single_action_space.shape[0]))
    envs = vector_env()
    next_obs, _ = envs.reset(seed=1)
    for action in actions[:990]:
        next_obs, *_ = envs.step(action)
    torch.manual_seed(5)
    saved = episodes_in_progress(envs, next_obs, torch.zeros(1))
    expected_draw = torch.rand(3)
    resumed = vector_env()
    reset_obs, _ = resumed.reset(seed=2)
    torch.manual_seed(6)
    resumed_obs, _ = resume_episodes(resumed, saved, reset_obs, torch.zeros(1))
    assert np.array_equal(resumed_obs, next_obs)
    assert torch.equal(torch.rand(3), expected_draw)  # the random generators of then
    for t, action in enumerate(actions[990:], start=990):
        obs, reward, terminated, truncated, info = envs.step(action)
        resumed_obs, resumed_reward, resumed_terminated, resumed_truncated, resumed_info = resumed.step(action)
        assert np.array_equal(obs, resumed_obs) and np.array_equal(reward, resumed_reward), t
        assert not terminated.any() and not resumed_terminated.any()
        assert truncated[0] == resumed_truncated[0] == (t == 999)  # the time limit counts on from the checkpoint's 990
        if t == 999:
            for key in ("standard_return", "standard_length", "training_return"):
                assert info["final_info"][key] == resumed_info["final_info"][key], key


def test_a_checkpoint_of_another_wrapper_stack_resumes_with_new_episodes():
    """resume_episodes restores the wrappers' counters wrapper by wrapper: a checkpoint whose stack names other
    wrappers (here the same ones in another order, as another gymnasium might wrap) leaves the fresh episodes as they
    are rather than give one wrapper's counters to another; one from before the names were saved is matched by
    length."""
    from prefrl_utils.checkpoint import episodes_in_progress, resume_episodes

    envs = gym.vector.SyncVectorEnv([make_env("Hopper-v5", 0, False, "", fixed_horizon=False)])
    next_obs, _ = envs.reset(seed=1)
    for _ in range(5):
        next_obs, *_ = envs.step(envs.action_space.sample())
    saved = episodes_in_progress(envs, next_obs, torch.zeros(1))
    assert saved["envs"][0]["wrappers"][:2] == ["ClipAction", "OracleReward"]
    resumed = gym.vector.SyncVectorEnv([make_env("Hopper-v5", 0, False, "", fixed_horizon=False)])
    reset_obs, _ = resumed.reset(seed=2)
    assert np.array_equal(resume_episodes(resumed, saved, reset_obs, torch.zeros(1))[0], next_obs)
    unnamed = {**saved, "envs": [{k: v for k, v in saved["envs"][0].items() if k != "wrappers"}]}  # before 2026-12-25
    assert np.array_equal(resume_episodes(resumed, unnamed, reset_obs, torch.zeros(1))[0], next_obs)
    saved["envs"][0]["wrappers"].reverse()
    saved["envs"][0]["counters"].reverse()
    assert np.array_equal(resume_episodes(resumed, saved, reset_obs, torch.zeros(1))[0], reset_obs)


def test_a_run_on_an_env_that_is_not_mujocos_resumes_with_new_episodes():
    """check_env takes any env of continuous actions; only MuJoCo's simulator data is saved with a checkpoint."""
    from prefrl_utils.checkpoint import episodes_in_progress

    envs = gym.vector.SyncVectorEnv([make_env("Pendulum-v1", 0, False, "", fixed_horizon=False)])
    next_obs, _ = envs.reset(seed=0)
    assert episodes_in_progress(envs, next_obs, torch.zeros(1)) is None


def test_reward_model_inputs_are_standardised_once_by_the_pool_ignoring_the_absorbing_state():
    """fit_input_scale: each input dimension (obs, actions, squared actions) at mean 0 and std 1 over the steps it was
    given, NaN (absorbing) steps left out, a constant dimension kept as it is; the scale is then part of the model,
    saved and restored with it."""
    torch.manual_seed(0)
    obs = torch.randn(500, 3) * torch.tensor([9.0, 0.1, 0.0]) + torch.tensor([1.0, -2.0, 5.0])  # dim 2 constant
    actions = torch.rand(500, 1) * 2 - 1
    with_absorbing = torch.cat([obs, torch.full((20, 3), math.nan)])
    ensemble = RewardEnsemble(3, 1, ensemble_size=2, dropout=0.0)
    ensemble.fit_input_scale(with_absorbing, torch.cat([actions, torch.full((20, 1), math.nan)]))
    inputs = torch.cat([obs, actions, actions.square()], -1)  # (o, a, a²)
    standardised = (inputs - ensemble.input_mean) / ensemble.input_std
    assert standardised.mean(0).tolist() == pytest.approx([0.0] * 5, abs=1e-5)
    assert standardised[:, [0, 1, 3, 4]].std(0).tolist() == pytest.approx([1.0] * 4, rel=1e-5)
    assert ensemble.input_std[2] == 1.0 and ensemble.input_mean[2] == 5.0  # constant: shifted, not blown up
    # the model's network sees the standardised inputs
    assert torch.allclose(ensemble.member_rewards(obs, actions), ensemble.net(standardised).squeeze(-1), atol=1e-5)
    restored = RewardEnsemble(3, 1, ensemble_size=2, dropout=0.0)
    restored.load_state_dict(ensemble.state_dict())  # a checkpoint, for --resume
    assert torch.equal(restored.input_mean, ensemble.input_mean) and torch.equal(restored.input_std, ensemble.input_std)


def test_pendulum_oracles_pay_what_a_rater_sees():
    """InvertedPendulum: the env's 1 a step less the pole's squared tilt; InvertedDoublePendulum: the env's reward and
    10 x the tip's height above 1 m (rl-teacher's rewards, TEACHER_REWARD)."""
    env = OracleReward(gym.make("InvertedPendulum-v5"), oracle_reward=True)
    rewards = {}
    for tilt in (0.0, 0.1):
        env.reset(seed=0)
        sim = env.unwrapped
        sim.set_state(np.array([0.0, tilt]), np.zeros(2))
        _, rewards[tilt], terminated, _, _ = env.step(np.zeros(1))
        assert not terminated
        assert rewards[tilt] == pytest.approx(1.0 - sim.data.qpos[1] ** 2)
    assert rewards[0.1] < rewards[0.0] - 0.005  # the tilted pole is worse
    env = OracleReward(gym.make("InvertedDoublePendulum-v5"), oracle_reward=True)
    env.reset(seed=0)
    _, reward, _, _, info = env.step(np.zeros(1))
    tip_height = env.unwrapped.data.site_xpos[0, 2]
    env_reward = info["reward_survive"] + info["distance_penalty"] + info["velocity_penalty"]  # info's are negative
    assert 1.0 < tip_height < 1.3
    assert reward == pytest.approx(env_reward + 10 * (tip_height - 1))


@pytest.mark.parametrize("env_id", ["Reacher-v5", "Ant-v5", "HalfCheetah-v5"])
def test_the_oracle_pays_the_standard_reward_control_cost_included(env_id):
    """Stepped like the standard env with the same actions, the oracle pays what it pays, control cost included (a
    rater sees a limb thrash); on Reacher that cost is most of a random arm's reward."""
    oracle = OracleReward(gym.make(env_id), oracle_reward=True)
    standard = gym.make(env_id)
    oracle.reset(seed=0)
    standard.reset(seed=0)
    control_costs, oracle_rewards = [], []
    for action in np.random.default_rng(0).uniform(-1, 1, (40, *standard.action_space.shape)):
        _, reward, terminated, _, info = oracle.step(action)
        _, standard_reward, *_ = standard.step(action)
        if terminated:
            break
        assert reward == pytest.approx(standard_reward, abs=1e-9)
        control_costs.append(info["reward_ctrl"])
        oracle_rewards.append(reward)
    if env_id == "Reacher-v5":
        assert sum(control_costs) < 0.5 * sum(oracle_rewards) < 0


def test_a_time_limit_pays_the_value_of_the_state_it_cut_off_and_a_termination_pays_nothing():
    torch.manual_seed(0)
    same_step = dict(autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)
    reacher = gym.vector.SyncVectorEnv([lambda: gym.make("Reacher-v5")] * 2, **same_step)  # a 50-step time limit
    obs_rms = RunningMeanStd(shape=reacher.single_observation_space.shape)
    obs_rms.update(np.random.default_rng(0).normal(size=(100, *obs_rms.mean.shape)))  # not the identity
    agent = Agent(reacher)
    reacher.reset(seed=0)
    for step in range(50):
        _, _, terminated, truncated, infos = reacher.step(np.zeros((2, 2)))
        values = truncation_values(agent, infos, terminated, truncated, obs_rms, "cpu")
        if step < 49:
            assert not truncated.any() and values.tolist() == [0.0, 0.0]
    assert truncated.all() and not terminated.any()
    final_obs = torch.tensor(normalize_obs(np.stack(infos["final_obs"]), obs_rms), dtype=torch.float32)
    expected = agent.get_value(final_obs).flatten()
    assert values.tolist() == pytest.approx(expected.tolist()) and (values != 0).all()

    pendulum = gym.vector.SyncVectorEnv([lambda: gym.make("InvertedPendulum-v5")], **same_step)
    pendulum.reset(seed=0)
    for _ in range(200):  # pushed one way, the pole falls: a termination, whose state has no value to come
        _, _, terminated, truncated, infos = pendulum.step(np.full((1, 1), 3.0))
        if terminated.any():
            break
    assert terminated.all() and not truncated.any()
    assert truncation_values(Agent(pendulum), infos, terminated, truncated, RunningMeanStd(shape=(4,)), "cpu") == 0


def test_reward_scaling_is_gymnasiums_normalize_reward_then_a_clip_at_ten():
    rng = np.random.default_rng(0)
    rewards = rng.normal(3.0, 20.0, size=40)  # large enough that some scaled rewards reach the clip
    terminations = rng.random(40) < 0.1

    class Scripted(gym.Env):  # pays the rewards above, one a step, and terminates where they say
        observation_space, action_space = gym.spaces.Box(-1, 1, (1,)), gym.spaces.Box(-1, 1, (1,))

        def reset(self, seed=None, options=None):
            return np.zeros(1, dtype=np.float32), {}

        def step(self, action):
            self.t = getattr(self, "t", -1) + 1
            return np.zeros(1, dtype=np.float32), rewards[self.t], bool(terminations[self.t]), False, {}

    env = gym.wrappers.NormalizeReward(Scripted(), gamma=0.99)
    expected = [float(np.clip(env.step(np.zeros(1))[1], -10, 10)) for _ in range(40)]
    scaled, discounted = scale_rewards(
        torch.tensor(rewards, dtype=torch.float32)[:, None],
        torch.tensor(terminations, dtype=torch.float32)[:, None],
        RunningMeanStd(shape=()),
        np.zeros(1),
        0.99,
    )
    assert scaled.shape == (40, 1) and scaled.flatten().tolist() == pytest.approx(expected, rel=1e-5)
    assert 10.0 in scaled.abs() and discounted == pytest.approx(env.discounted_reward, rel=1e-5)
