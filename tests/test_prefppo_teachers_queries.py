"""Tests of the B-Pref teachers, the diversity-constrained picker and the Sec. 3.3 ablations of prefppo_continuous.py
(issue 6), each against values known in advance."""

import math
import sqlite3

import numpy as np
import pytest
import torch
from conftest import assert_one_line_error, scalars, stored_preferences

from prefppo_continuous import Args, Preferences, RewardEnsemble, oracle_label, pick_queries, train_reward_ensemble
from prefrl_utils.diverse import k_center_greedy
from prefrl_utils.targets import regression_loss
from prefrl_utils.teachers import TEACHERS, bpref_label, teacher_params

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
    assert teacher_params(Args(env_id="HalfCheetah-v5", teacher=preset)) == {**ORACLE, **changed}
    assert TEACHERS[preset] == {**ORACLE, **changed}
    assert teacher_params(Args(env_id="HalfCheetah-v5", teacher=preset, teacher_eps=0.2))["eps"] == 0.2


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


def constructed_ensemble(slopes, obs_dim):
    """Member k's reward is slopes[k] * obs[0] for positive obs[0], whatever the other dimensions, set by hand."""
    ensemble = RewardEnsemble(obs_dim=obs_dim, act_dim=1, ensemble_size=len(slopes), dropout=0.0)
    with torch.no_grad():
        first, second, last = (layer for layer in ensemble.net if hasattr(layer, "weight"))
        for layer in (first, second, last):
            layer.weight.zero_()
            layer.bias.zero_()
        first.weight[:, 0, 0] = second.weight[:, 0, 0] = 1.0
        last.weight[:, 0, 0] = torch.tensor(slopes)
    return ensemble


def test_diverse_picker_spreads_the_batch_where_disagreement_picks_a_cluster():
    """60 candidate pairs: 20 with the largest disagreement, all at one place (obs[1] = 0); 20 disputed nearly as
    much, spread over obs[1] in [-10, 10]; 20 undisputed (equal segments), spread too."""
    torch.manual_seed(0)
    ensemble = constructed_ensemble([1.0, -1.0, 0.0], obs_dim=2)  # disagreement grows with the gap in summed obs[0]
    length, groups = 5, 20
    gap = torch.cat([torch.full((groups,), 1.0), torch.full((groups,), 0.8), torch.zeros(groups)])
    place = torch.cat([torch.randn(groups) * 0.01, torch.rand(2 * groups) * 20 - 10])
    seg_obs = torch.ones(3 * groups, 2, length, 2)
    seg_obs[:, 0, :, 0] += (gap / length).unsqueeze(1)  # the first segment's summed obs[0] is larger by `gap`
    seg_obs[..., 1] = place.view(-1, 1, 1)
    seg_actions = torch.zeros(3 * groups, 2, length, 1)

    def spread(picked):  # the smallest distance in obs[1] between two picked pairs
        places = place[picked]
        return (places.view(-1, 1) - places.view(1, -1)).abs().add(torch.eye(len(places)) * 1e9).min().item()

    disagreement = pick_queries(ensemble, seg_obs, seg_actions, 5, "disagreement")
    diverse = pick_queries(ensemble, seg_obs, seg_actions, 5, "diverse", diverse_multiplier=8)
    assert (disagreement < groups).all()  # all five from the cluster ...
    assert spread(disagreement) < 0.05  # ... within 0.05 of each other
    assert (diverse < 2 * groups).all()  # all five disputed: from the top 40 of 60 by variance
    assert (diverse < groups).sum() == 1 and diverse[0] < groups  # one from the cluster: the first, most disputed
    assert spread(diverse) > 2.0, place[diverse]  # the others spread out: 5 picks over an interval of 20
    # pairs already asked count as centers: with one at every cluster pair, no new pick comes from the cluster
    diverse = pick_queries(ensemble, seg_obs, seg_actions, 5, "diverse", 8, asked_obs=seg_obs[:groups])
    assert (diverse >= groups).all() and (diverse < 2 * groups).all()


def test_k_center_picks_the_farthest_point_each_time():
    points = torch.tensor([[0.0], [1.0], [10.0], [4.0], [6.5]])
    assert k_center_greedy(points, 3, points[:0]).tolist() == [0, 2, 3]  # 0, then 10, then 4 (4 from 0, 3.5 from 10)
    assert k_center_greedy(points, 2, torch.tensor([[10.0]])).tolist() == [0, 3]  # 10 is taken already


def tiny(env_id="HalfCheetah-v5", total_timesteps=3072):
    """The flags of a run of a few seconds."""
    return ["--env-id", env_id, "--total-timesteps", str(total_timesteps), "--num-steps", "512", "--num-minibatches",
            "4", "--update-epochs", "2", "--eval-episodes", "0", "--pretrain-epochs", "2"]  # fmt: skip


TINY = tiny()


def test_diverse_queries_and_a_skipping_teacher_run(run_script, tmp_path):
    # Hopper, whose typical segment return is positive (the healthy bonus): on HalfCheetah a random policy's is near 0,
    # of either sign, and a threshold <= 0 skips nothing (B-Pref's rule). Half the typical return: a random Hopper's
    # 60-step segment falls within about 20 steps and earns 0 after, so at 1x nearly every pair is skipped
    run_script("prefppo_continuous.py", *tiny("Hopper-v5"), "--num-labels", "12", "--query-selection", "diverse",
               "--teacher", "skip", "--teacher-skip", "0.5")  # fmt: skip
    logged = scalars(next((tmp_path / "runs").iterdir()))
    assert logged["reward/queries"][-1] == 12  # the whole budget is asked ...
    assert 0 < logged["reward/labels"][-1] < 12  # ... and the skipped ones are not in D


def constructed_segments(num_pairs, length=10):
    """Random segments of 2-d observations whose true reward is 2 obs[0] + 1 per step: returns 10 +- 3.7 at L = 10."""
    obs = torch.rand(num_pairs, 2, length, 2) * 2 - 1
    return obs, torch.zeros(num_pairs, 2, length, 1), (2 * obs[..., 0] + 1).sum(-1)


def fit_constructed(loss, tmp_path):
    """An ensemble fitted to 400 oracle-labelled pairs by `loss`: comparisons, comparisons where the second segment
    of every pair is an anchor of known return, or regression on the true returns. Returns its mean predicted
    returns on 500 fresh pairs (held out, of known return) and their true returns."""
    torch.manual_seed(0)
    obs, actions, returns = constructed_segments(400)
    anchor_returns = torch.full_like(returns, math.nan)
    if loss == "anchors":
        anchor_returns[:, 1] = returns[:, 1]
    db = Preferences(10, 2, 1, 3)
    db.add(obs, actions, oracle_label(returns), returns, anchor_returns)
    ensemble = RewardEnsemble(obs_dim=2, act_dim=1, ensemble_size=3, dropout=0.0)
    optimizer, l2_coef = torch.optim.Adam(ensemble.parameters(), lr=3e-3), torch.full((3,), 1e-3)
    for _ in range(100):
        target = dict(target_loss=regression_loss) if loss == "regression" else {}
        l2_coef, *_ = train_reward_ensemble(ensemble, optimizer, db, l2_coef, 7, 64, 0.1, "cpu", **target)
    obs, actions, returns = constructed_segments(500)
    with torch.no_grad():
        return ensemble.segment_returns(obs, actions).mean(0), returns


@pytest.mark.parametrize("loss", ["comparisons", "anchors", "regression"])
def test_anchors_and_regression_pin_the_returns_where_comparisons_fit_only_their_order(loss, tmp_path):
    predicted, returns = fit_constructed(loss, tmp_path)  # true returns: mean 10, std 3.7
    error = predicted - returns
    rmse, bias = error.pow(2).mean().sqrt().item(), error.mean().item()
    order = ((predicted[:, 0] > predicted[:, 1]) == (returns[:, 0] > returns[:, 1])).float().mean().item()
    assert order > 0.95, order  # all three rank fresh pairs right: measured 0.99, 0.97, 0.998
    if loss == "comparisons":  # Bradley-Terry alone fixes neither offset nor scale: measured RMSE 14.4
        assert rmse > 5, rmse
    elif loss == "anchors":  # known returns in the model pin both: measured RMSE 1.0, mean error 0.09
        assert rmse < 1.5 and abs(bias) < 0.5, (rmse, bias)
    else:  # the "target" ablation recovers the returns themselves: measured RMSE 0.02
        assert rmse < 0.2, rmse


def test_sec_3_3_ablations_run(run_script, tmp_path):
    """No online queries (every label before RL), the "target" regression, segments of length 1, in one run."""
    run_script("prefppo_continuous.py", *TINY, "--num-labels", "12", "--initial-label-fraction", "1",
               "--reward-loss", "regression", "--segment-length", "1", "--query-selection", "diverse")  # fmt: skip
    logged = scalars(next((tmp_path / "runs").iterdir()))
    assert logged["reward/labels"] == [12.0] * len(logged["reward/labels"])  # all asked before RL, none later
    assert len(logged["reward/labels"]) == 6  # the last random-policy rollout and 5 RL rollouts


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--initial-label-fraction", "0"], "--initial-label-fraction"),
        (["--reward-loss", "regression", "--teacher", "stoc"], "only the oracle"),
        (["--query-selection", "diverse", "--diverse-multiplier", "20"], "--diverse-multiplier"),
        # one member has no disagreement: the picker would choose among ties, silently
        (["--ensemble-size", "1"], "--query-selection random"),
        (["--ensemble-size", "1", "--query-selection", "diverse"], "--query-selection random"),
    ],
)
def test_impossible_ablation_flags_give_one_line_error(run_script, flags, message):
    assert_one_line_error(run_script("prefppo_continuous.py", *flags, check=False, timeout=120), message)


def make_dataset(run_script, tmp_path, name="data.npz"):
    """A dataset written by one run (plain PPO on HalfCheetah, 2,048 steps), as a user would make one."""
    run_script("prefppo_continuous.py", *tiny(total_timesteps=2048), "--reward-source", "env", "--save-dataset", name)
    return tmp_path / name


def test_saved_dataset_has_the_documented_format(run_script, tmp_path):
    data = np.load(make_dataset(run_script, tmp_path))
    assert {k: (data[k].shape, data[k].dtype.name) for k in data.files} == {
        "observations": ((2048, 17), "float32"),
        "actions": ((2048, 6), "float32"),
        "rewards": ((2048,), "float32"),
        "episode_ends": ((2048,), "bool"),
    }
    assert np.flatnonzero(data["episode_ends"]).tolist() == [999, 1999, 2047]  # 1000-step episodes, then the end
    assert np.isfinite(data["rewards"]).all() and data["rewards"].std() > 0


def test_offline_labels_pretrain_the_reward_before_the_first_rollout(run_script, tmp_path):
    path = make_dataset(run_script, tmp_path)
    run_script("prefppo_continuous.py", *TINY, "--num-labels", "12", "--initial-label-fraction", "0.5",
               "--offline-dataset", path.name, "--save-model", "--exp-name", "offline")  # fmt: skip
    run_dir = next((tmp_path / "runs").glob("*offline*"))
    logged = scalars(run_dir)
    # pre-training on the dataset's labels, then 6 rollouts, every one an RL rollout: no random-policy phase
    assert len(logged["reward/labels"]) == 7
    assert logged["reward/labels"][0] == 6 and logged["reward/labels"][-1] == 12
    preferences = stored_preferences(run_dir / "preferences.sqlite")
    dataset_obs = torch.tensor(np.load(path)["observations"])
    # a segment from the dataset has its first two steps there (an online one may start at the same reset state)
    in_dataset = [all((dataset_obs == obs).all(1).any() for obs in seg[:2]) for seg in preferences.obs.flatten(0, 1)]
    assert all(in_dataset[:12]) and not any(in_dataset[12:])  # the first 6 pairs were cut from the dataset, no more
    assert preferences.anchor_returns.isnan().all()  # no anchors unless asked for


@pytest.mark.parametrize(
    "content, flags, message",
    [
        (None, [], "cannot read it"),
        (b"not an archive", [], "cannot read it"),
        ({"actions": None, "rewards": None, "episode_ends": None}, [], "no actions, rewards, episode_ends"),
        ({"observations": np.zeros((100, 17))}, [], "observations have 17 dimensions, Hopper-v5 has 11"),
        ({"observations": np.zeros((100, 11)), "actions": np.zeros((99, 3))}, [], "same N > 0 rows"),
        ({"observations": np.full((100, 11), np.nan)}, [], "must be finite"),
        ({"episode_ends": np.full(100, 2)}, [], "episode_ends 0/1"),
        ({"rewards": np.full(100, np.nan)}, [], "no episode of known reward"),
        ({}, ["--segment-length", "200"], "no episode of known reward in the dataset is 200 steps long"),
        ({}, ["--anchor-fraction", "0.5"], "leaves no anchor or nothing else"),
    ],
)
def test_bad_dataset_gives_one_line_error(run_script, tmp_path, content, flags, message):
    path = tmp_path / "bad.npz"
    if isinstance(content, bytes):
        path.write_bytes(content)
    elif content is not None:
        fields = {"observations": np.zeros((100, 11)), "actions": np.zeros((100, 3)), "rewards": np.zeros(100),
                  "episode_ends": np.zeros(100, dtype=bool), **content}  # fmt: skip
        np.savez(path, **{name: value for name, value in fields.items() if value is not None})  # None: left out
    proc = run_script("prefppo_continuous.py", "--total-timesteps", "4096", "--num-labels", "10",
                      "--offline-dataset", path.name, *flags, check=False, timeout=120)  # fmt: skip
    assert_one_line_error(proc, message)


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--anchor-fraction", "0.5"], "needs --offline-dataset"),
        (["--reward-source", "env", "--offline-dataset", "x.npz"], "need --reward-source pref"),
    ],
)
def test_dataset_flags_without_a_dataset_give_one_line_error(run_script, flags, message):
    assert_one_line_error(run_script("prefppo_continuous.py", *flags, check=False, timeout=120), message)


def test_offline_pairs_with_anchors_carry_the_anchors_known_returns(run_script, tmp_path):
    path = make_dataset(run_script, tmp_path)  # 3 episodes: 1000, 1000 and 48 steps
    run_script("prefppo_continuous.py", *TINY, "--num-labels", "12", "--initial-label-fraction", "0.5",
               "--offline-dataset", path.name, "--anchor-fraction", "0.5", "--exp-name", "anchors")  # fmt: skip
    preferences = stored_preferences(next((tmp_path / "runs").glob("*anchors*/preferences.sqlite")))
    anchors, true_returns = preferences.anchor_returns, preferences.true_returns
    offline = len(anchors) - 6  # the 6 online labels come last
    assert offline == 6
    assert torch.equal(anchors[:offline, 1], true_returns[:offline, 1])  # the second segment: an anchor
    assert anchors[:offline, 0].isnan().all() and anchors[offline:].isnan().all()  # the others: unknown


def test_resume_keeps_each_members_held_out_pairs(run_script, tmp_path):
    """A resumed run restores the bootstrap counts of the labels it had: redrawn, the pairs a member holds out for
    validation would include pairs it trained on, and its validation loss and accuracy would read too well."""
    run_script("prefppo_continuous.py", *TINY, "--num-labels", "12", "--save-model")
    (run_dir,) = (tmp_path / "runs").iterdir()
    before = torch.load(next(run_dir.glob("*.cleanrl_model")), weights_only=False)["bootstrap_counts"]
    labels_then = torch.load(run_dir / "checkpoint.pt", weights_only=False)["num_asked"]  # before the last rollout
    run_script("prefppo_continuous.py", "--resume", f"runs/{run_dir.name}", "--save-model")
    after = torch.load(next(run_dir.glob("*.cleanrl_model")), weights_only=False)["bootstrap_counts"]
    assert 0 < labels_then <= len(after) == len(before) == 12
    assert torch.equal(after[:labels_then], before[:labels_then])


def test_a_resumed_run_is_the_run_it_would_have_been(run_script, tmp_path):
    """Killed after a checkpoint and before its rollout's queries, a run resumed goes on exactly: the same episodes
    (the simulator, the time limit and the oracle's returns set back mid-episode), the same queries from the restored
    segment pool, the same random numbers; so the same labels, policy and reward ensemble, bit for bit (one install,
    CPU). Hopper: its random-policy episodes end every few dozen steps, so the checkpoint falls mid-episode."""
    first_run = run_script("prefppo_continuous.py", *tiny("Hopper-v5"), "--num-labels", "12", "--save-model")
    (run_dir,) = (tmp_path / "runs").iterdir()
    (model_path,) = run_dir.glob("*.cleanrl_model")
    uninterrupted = torch.load(model_path, weights_only=False)
    checkpoint = torch.load(run_dir / "checkpoint.pt", weights_only=False)  # before the last rollout
    labels_then = checkpoint["num_asked"]
    labels = stored_preferences(run_dir / "preferences.sqlite")
    assert 0 < labels_then < len(labels.mu) == 12  # the last rollout asked queries
    with sqlite3.connect(run_dir / "preferences.sqlite") as con:  # as if killed before they were asked
        con.execute("DELETE FROM labels WHERE id > ?", (labels_then,))
    resumed_run = run_script("prefppo_continuous.py", "--resume", f"runs/{run_dir.name}", "--save-model")
    resumed = torch.load(model_path, weights_only=False)
    relabelled = stored_preferences(run_dir / "preferences.sqlite")
    assert torch.allclose(relabelled.obs, labels.obs, rtol=0, atol=0, equal_nan=True)  # NaN: the absorbing state
    assert torch.equal(relabelled.mu, labels.mu)
    for part in ("agent", "reward_ensemble"):
        for name, value in uninterrupted[part].items():
            assert torch.equal(resumed[part][name], value), f"{part}.{name}"
    assert torch.equal(resumed["bootstrap_counts"], uninterrupted["bootstrap_counts"])

    def last_rollouts_episodes(stdout):
        lines = [line for line in stdout.splitlines() if "episodic_return" in line]
        return [line for line in lines if int(line.split(",")[0].split("=")[1]) > checkpoint["global_step"]]

    assert last_rollouts_episodes(resumed_run.stdout) == last_rollouts_episodes(first_run.stdout) != []


def test_a_resumed_offline_run_does_not_pre_train_again(run_script, tmp_path):
    """With --offline-dataset RL starts at once, so the first checkpoint (iteration 0) is written after pre-training:
    a run stopped in its first RL iteration must not fit its initial labels for another --pretrain-epochs."""
    path = make_dataset(run_script, tmp_path)
    flags = [*tiny(total_timesteps=512), "--num-labels", "12", "--offline-dataset", path.name]
    first = run_script("prefppo_continuous.py", *flags, "--exp-name", "offline")
    assert "reward pre-training" in first.stdout
    (run_dir,) = (tmp_path / "runs").glob("*offline*")
    assert torch.load(run_dir / "checkpoint.pt", weights_only=False)["iteration"] == 0  # as if stopped in iteration 1
    resumed = run_script("prefppo_continuous.py", "--resume", f"runs/{run_dir.name}")
    assert "reward pre-training" not in resumed.stdout


def test_the_human_page_is_called_as_the_oracle_is_and_answers_none_until_the_page_does():
    """`human_teacher.page_teacher`: each picked query goes on the page with its clips' source and what is stored with
    its answer (both segments, their true returns); nothing is answered now, so ask_labels adds nothing to D."""
    from prefppo_continuous import Segments, oracle_teacher
    from prefrl_utils.human_teacher import page_teacher

    class Page:  # labeling.HumanTeacher's `ask`, as the page's queue sees it
        def __init__(self):
            self.queue = []

        def ask(self, payload, clip):
            self.queue.append((payload, clip))

    rewards = torch.arange(3 * 2 * 4, dtype=torch.float32).view(3, 2, 4)
    queries = Segments(obs=torch.randn(3, 2, 4, 5), actions=torch.randn(3, 2, 4, 1), rewards=rewards,
                       states=torch.randn(3, 2, 4, 7))  # fmt: skip
    page = Page()
    mu, answered = page_teacher(page, clips=lambda picked: picked.states)(queries, pool=None)
    assert len(mu) == 0 and not answered.any() and len(answered) == 3
    assert len(page.queue) == 3
    for i, (payload, clip) in enumerate(page.queue):
        assert np.array_equal(clip, queries.states[i].numpy())
        assert np.array_equal(payload["obs"], queries.obs[i].numpy())
        assert np.array_equal(payload["actions"], queries.actions[i].numpy())
        assert payload["true_returns"].tolist() == rewards[i].sum(-1).tolist()  # e.g. query 0: 0+1+2+3 and 4+5+6+7
    assert page.queue[0][0]["true_returns"].tolist() == [6.0, 22.0]
    # the oracle, called the same way, answers every query, for the segment of higher true return
    mu, answered = oracle_teacher(queries, pool=None)
    assert answered.all() and mu.tolist() == [0.0, 0.0, 0.0]
