"""Smoke runs of prefppo_continuous.py on real MuJoCo envs, and a short test that reward learning works."""

import math
import re
import sqlite3

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import load_benchmark, scalars, stored_preferences

from prefppo_continuous import (
    L2_RANGE,
    SEGMENT_LENGTH,
    Args,
    Preferences,
    RewardEnsemble,
    SegmentPool,
    make_env,
    normalize_obs,
    oracle_label,
    train_reward_ensemble,
)

TINY = ["--total-timesteps", "3072", "--num-steps", "512", "--num-minibatches", "4", "--update-epochs", "2",
        "--eval-episodes", "1"]  # fmt: skip


@pytest.mark.parametrize(
    "env_id, flags", [("Hopper-v5", []), ("HalfCheetah-v5", []), ("Hopper-v5", ["--fixed-horizon", "True"])]
)
def test_preference_run_logs_and_saves(run_script, tmp_path, env_id, flags):
    proc = run_script("prefppo_continuous.py", "--env-id", env_id, *TINY, "--num-labels", "12",
                      "--pretrain-epochs", "5", "--save-model", *flags)  # fmt: skip
    (run_dir,) = (tmp_path / "runs").iterdir()
    # the console tells the run's story, in order: where it lives, the random policy, pre-training, RL, the end
    story = [f"run folder: runs/{run_dir.name}", "random-policy phase: rollout 1 of 1, for the first 3 labels",
             "reward pre-training: 5 epochs over 3 labels", "RL starts: 2560 steps of PPO",
             "labels=12 (wanted now 12, budget 12)", "done: 3072 steps", "12 labels of the budget's 12"]  # fmt: skip
    positions = [proc.stdout.find(line) for line in story]
    assert -1 not in positions and positions == sorted(positions), (positions, proc.stdout[-3000:])
    logged = scalars(run_dir)
    for tag in ["charts/episodic_return", "charts/training_return", "charts/learned_return", "charts/SPS",
                "reward/labels", "reward/train_loss",
                "reward/val_loss", "reward/val_accuracy", "reward/l2_coef", "reward/true_reward_correlation",
                "eval/episodic_return", "losses/value_loss"]:  # fmt: skip
        assert tag in logged, tag
    assert logged["reward/labels"][-1] == 12  # the whole budget, spent by the end
    assert logged["reward/labels"][0] == 3  # 25% before RL starts
    checkpoint = torch.load(next(run_dir.glob("*.cleanrl_model")), weights_only=False)
    assert "agent" in checkpoint and "reward_ensemble" in checkpoint
    # the policy's observation statistics are of the RL steps alone, not of the random-policy phase before them
    run_args = checkpoint["args"]
    assert run_args["num_random_iterations"] >= 1
    rl_steps = (run_args["num_iterations"] - run_args["num_random_iterations"]) * run_args["batch_size"]
    assert checkpoint["obs_rms"].count == pytest.approx(rl_steps, abs=1)
    raw_obs = np.ones((1, checkpoint["obs_rms"].mean.shape[0]))  # the saved statistics are what normalize_obs reads
    expected = (raw_obs - checkpoint["obs_rms"].mean) / np.sqrt(checkpoint["obs_rms"].var + 1e-8)
    assert np.allclose(normalize_obs(raw_obs, checkpoint["obs_rms"]), np.clip(expected, -10, 10))
    segment_length = {"Hopper-v5": 60, "HalfCheetah-v5": 30}[env_id]
    env = gym.make(env_id)
    obs_dim = env.observation_space.shape[0]
    db = stored_preferences(run_dir / "preferences.sqlite")
    assert len(db) == 12
    assert db.obs.shape == (12, 2, segment_length, obs_dim)
    assert set(db.mu.tolist()) <= {0.0, 0.5, 1.0}
    first, second = db.true_returns.unbind(-1)  # stored with the returns they were judged by: the higher one wins
    assert torch.equal(db.mu, torch.where(first > second, 1.0, torch.where(first < second, 0.0, 0.5)))
    ended = db.obs.isnan().all(-1)  # steps in the absorbing state, after a termination
    assert torch.equal(ended, db.obs.isnan().any(-1))
    # a random Hopper falls within most 60-step segments; HalfCheetah never ends early, nor does a fixed horizon
    assert ended.any() == (env_id == "Hopper-v5" and not flags)


@pytest.mark.parametrize("env_id", ["Hopper-v5", "HalfCheetah-v5"])
def test_true_reward_baseline_run(run_script, tmp_path, env_id):
    proc = run_script("prefppo_continuous.py", "--env-id", env_id, "--reward-source", "env", *TINY)
    (run_dir,) = (tmp_path / "runs").iterdir()
    logged = scalars(run_dir)
    assert "charts/episodic_return" in logged and "eval/episodic_return" in logged
    assert not any(tag.startswith("reward/") for tag in logged)
    assert "SPS=" in proc.stdout


def test_every_ablation_flag_runs(run_script):
    run_script("prefppo_continuous.py", "--env-id", "HalfCheetah-v5", *TINY, "--num-labels", "10",
               "--pretrain-epochs", "2", "--ensemble-size", "1", "--reward-dropout", "0", "--reward-l2", "0",
               "--label-noise", "0", "--query-selection", "random", "--segment-length", "1")  # fmt: skip


def test_same_seed_same_run_on_cpu(run_script, tmp_path):
    flags = ["--env-id", "HalfCheetah-v5", *TINY, "--num-labels", "10", "--pretrain-epochs", "3", "--save-model",
             "--reward-dropout", "0.1"]  # fmt: skip
    weights = []
    for name in ["a", "b"]:
        run_script("prefppo_continuous.py", *flags, "--exp-name", name)
        checkpoint = torch.load(next((tmp_path / "runs").glob(f"*{name}*/*.cleanrl_model")), weights_only=False)
        labels = sqlite3.connect(next((tmp_path / "runs").glob(f"*{name}*/preferences.sqlite")))
        weights.append(checkpoint | {"labels": labels.execute("SELECT mu, obs FROM labels").fetchall()})
    for key, value in weights[0]["agent"].items():
        assert torch.equal(value, weights[1]["agent"][key]), key
    assert weights[0]["labels"] == weights[1]["labels"]


def test_frozen_reward_diagnostic_pays_ppo_the_checkpoint_reward_or_the_oracle(run_script, tmp_path):
    """benchmark/frozen_reward.py: the same run up to what PPO is paid, a finished run's reward model or the oracle."""
    flags = ["--env-id", "HalfCheetah-v5", *TINY, "--num-labels", "10", "--pretrain-epochs", "3"]
    run_script("prefppo_continuous.py", *flags, "--exp-name", "online")
    (online_dir,) = (tmp_path / "runs").glob("*online*")
    run_script("benchmark/frozen_reward.py", "--checkpoint", str(online_dir / "checkpoint.pt"), *flags,
               "--exp-name", "frozen")  # fmt: skip
    (frozen_dir,) = (tmp_path / "runs").glob("*frozen*")
    online, frozen = scalars(online_dir), scalars(frozen_dir)
    # the first RL rollout: same policy, same labels, same live reward model; PPO's reward is another model's
    assert frozen["reward/val_accuracy"][0] == online["reward/val_accuracy"][0]
    assert frozen["reward/true_reward_correlation"][0] != online["reward/true_reward_correlation"][0]
    assert frozen["reward/labels"][-1] == 10
    # --oracle: PPO is paid the oracle's own reward, which the reward model is scored against
    run_script("benchmark/frozen_reward.py", "--oracle", *flags, "--exp-name", "oracle-paid")
    oracle_paid = scalars(next((tmp_path / "runs").glob("*oracle-paid*")))
    assert oracle_paid["reward/val_accuracy"][0] == online["reward/val_accuracy"][0]
    assert oracle_paid["reward/true_reward_correlation"][0] == pytest.approx(1.0)


def test_frozen_reward_diagnostic_runs_the_task_and_horizon_of_the_checkpoint(run_script, tmp_path):
    """--checkpoint: the frozen r̂ is paid in episodes like those it was learned in (a run's --fixed-horizon, as Ant's
    default), on its own task; another --env-id is a one-line error."""
    flags = [*TINY, "--num-labels", "10"]
    run_script("prefppo_continuous.py", "--env-id", "Hopper-v5", *flags, "--fixed-horizon", "True", "--exp-name", "fh")
    (checkpoint,) = (tmp_path / "runs").glob("*fh*/checkpoint.pt")
    other_task = run_script("benchmark/frozen_reward.py", "--checkpoint", str(checkpoint), "--env-id",
                            "HalfCheetah-v5", *flags, check=False)  # fmt: skip
    lines = other_task.stderr.strip().splitlines()
    assert other_task.returncode != 0 and len(lines) == 1 and "reward is Hopper-v5's" in lines[0], other_task.stderr
    run_script("benchmark/frozen_reward.py", "--checkpoint", str(checkpoint), *flags, "--exp-name", "frozen")
    frozen = scalars(next((tmp_path / "runs").glob("*frozen*")))
    # a random Hopper falls within a few dozen steps; in the fixed horizon every episode runs to the time limit
    assert len(frozen["charts/training_return"]) == 3  # 3072 steps: episodes end at 1000, 2000, 3000


def test_final_reward_diagnostic_fits_a_runs_reward_to_the_oracles(run_script, tmp_path):
    """benchmark/final_reward.py on a finished run's checkpoint: its final policy's steps, r̂ against the oracle."""
    run_script("prefppo_continuous.py", "--env-id", "Hopper-v5", *TINY, "--num-labels", "10", "--exp-name", "final")
    (checkpoint,) = (tmp_path / "runs").glob("*final*/checkpoint.pt")
    proc = run_script(
        "benchmark/final_reward.py", str(checkpoint), "--steps", "400", "--episodes", "3", no_cuda=False, timeout=300
    )
    played = re.search(
        r"3 episodes of the stochastic policy \(action std (\S+)\): true return (\S+) ± (\S+), (\d) end", proc.stdout
    )
    assert played, proc.stdout
    assert float(played[1]) == pytest.approx(1.0, abs=0.1) and int(played[4]) == 3  # a tiny run's Hopper falls soon
    found = re.search(r"(\d+) falls in 400 steps; alive steps: correlation (\S+), r̂ = (\S+) ×", proc.stdout)
    assert found, proc.stdout
    falls, correlation = int(found[1]), float(found[2])
    assert 0 < falls < 400 and np.isfinite(correlation)  # the tiny run's Hopper still falls, every 20-odd steps
    noise = re.search(r"action std (\S+), r̂ pays its noise (\S+) a step", proc.stdout)
    assert noise and float(noise[1]) == pytest.approx(1.0, abs=0.1)  # a tiny run's policy keeps its initial std 1
    assert np.isfinite(float(noise[2]))


def test_random_phase_only_diagnostic_is_ppo_on_the_env_reward_after_the_random_policy_phase(run_script, tmp_path):
    """benchmark/frozen_reward.py --random-phase-only: the random-policy rollout, then PPO on Hopper's own reward,
    with no label asked: the training episodes earn what the standard env pays (the oracle's reward would not)."""
    flags = ["--env-id", "Hopper-v5", *TINY, "--num-labels", "10", "--exp-name", "randphase"]
    run_script("benchmark/frozen_reward.py", "--random-phase-only", *flags)
    logged = scalars(next((tmp_path / "runs").glob("*randphase*")))
    assert logged["reward/labels"] == [0.0] * 6 and logged["reward/queries"] == [0.0] * 6
    assert len(logged["charts/learning_rate"]) == 5  # 6 rollouts of 512 steps, the first of the random policy
    assert logged["reward/true_reward_correlation"] == pytest.approx([1.0] * 5)
    assert len(logged["charts/training_return"]) > 10
    assert logged["charts/training_return"] == pytest.approx(logged["charts/episodic_return"])


PAPER_TASKS = [f"{name}-v5" for name in SEGMENT_LENGTH]  # rl-teacher's table: the eight tasks of the paper's Fig. 1


def reward_model_accuracy(
    env_id, num_labels=300, fit_input_scale=True, seed=0, epochs=Args.pretrain_epochs, l2_range=L2_RANGE, paid=None
):
    """The script's pre-training on oracle labels of random-policy segments, as a default run does before RL: standard
    episodes (an absorbing state after a termination; Ant's default hides them), the oracle's reward, the epochs;
    `paid(reward, info)`, if given, replaces the oracle's reward of a step. Returns the ensemble's accuracy on 2,000
    fresh pairs that the oracle does not call equal, its held-out validation accuracy after each epoch, and the
    correlation of its reward with the paid one over the pool's steps. NOTEBOOK.md compares: `fit_input_scale=False`,
    `l2_range=(0.1, 1000)`."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    env = make_env(env_id, 0, False, "", fixed_horizon=False, oracle_reward=True)()
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    length = SEGMENT_LENGTH[env.spec.name]
    pool = SegmentPool(10, length)
    obs, _ = env.reset(seed=seed)
    for _ in range(5):
        rollout = {"obs": [], "actions": [], "rewards": [], "ends": [], "terminations": []}
        for _ in range(2048):
            # the initial policy's actions, N(0, 1), as the env executes them
            action = np.clip(rng.normal(size=act_dim), env.unwrapped.action_space.low, env.unwrapped.action_space.high)
            rollout["obs"].append(obs)
            rollout["actions"].append(action)
            obs, reward, terminated, truncated, info = env.step(action)
            reward = reward if paid is None else paid(reward, info)
            rollout["rewards"].append(reward)
            rollout["ends"].append(terminated or truncated)
            rollout["terminations"].append(terminated)
            if terminated or truncated:
                obs, _ = env.reset()
        columns = {k: torch.tensor(np.array(v), dtype=torch.float32).unsqueeze(1) for k, v in rollout.items()}
        pool.add(columns["obs"], columns["actions"], columns["rewards"], torch.zeros(2048, 1, 0), columns["ends"],
                 columns["terminations"])  # fmt: skip

    ensemble = RewardEnsemble(obs_dim, act_dim, ensemble_size=3, dropout=0.0)
    if fit_input_scale:
        ensemble.fit_input_scale(*pool.steps())
    optimizer = torch.optim.Adam(ensemble.parameters(), lr=3e-4)
    l2_coef = torch.full((3,), Args.reward_l2)
    db = Preferences(length, obs_dim, act_dim, 3)
    seg_obs, seg_actions, seg_rewards, _ = pool.sample_pairs(num_labels)
    db.add(seg_obs, seg_actions, oracle_label(seg_rewards.sum(-1)), seg_rewards.sum(-1))
    val_accuracies = []
    for _ in range(epochs):  # --pretrain-epochs
        l2_coef, _, _, val_accuracy = train_reward_ensemble(
            ensemble,
            optimizer,
            db,
            l2_coef,
            math.ceil(num_labels / 64),
            64,
            0.1,
            "cpu",
            l2_bounds=tuple(Args.reward_l2 * f for f in l2_range),
        )
        val_accuracies.append(val_accuracy.mean().item())

    seg_obs, seg_actions, seg_rewards, _ = pool.sample_pairs(2000)
    mu = oracle_label(seg_rewards.sum(-1))
    ensemble.eval()
    with torch.no_grad():
        predicted = ensemble.segment_returns(seg_obs, seg_actions).mean(0)
    decided = mu != 0.5
    accuracy = ((predicted[:, 0] > predicted[:, 1]).float() == mu)[decided].float().mean().item()
    with torch.no_grad():
        step_rewards = ensemble.member_rewards(*pool.steps()).mean(0)
    correlation = torch.corrcoef(torch.stack([step_rewards, pool.step_rewards()]))[0, 1].item()
    return accuracy, val_accuracies, correlation


@pytest.mark.slow
@pytest.mark.parametrize("env_id", PAPER_TASKS)
def test_reward_model_learns_from_oracle_labels_on_every_task(tmp_path, env_id):
    """300 oracle labels on random-policy segments: the ensemble ranks 85% of fresh pairs as the oracle does, on every
    task of the paper's Fig. 1. Without the input standardisation Reacher fails, and without the squared actions
    Reacher and Ant, whose oracle pays a control cost (0.67-0.70 and 0.83-0.86; NOTEBOOK)."""
    accuracy, val_accuracies, _ = reward_model_accuracy(env_id)
    assert accuracy >= 0.85, accuracy
    assert np.mean(val_accuracies[-10:]) > np.mean(val_accuracies[:3])  # the held-out accuracy it logs improves too


@pytest.mark.slow
def test_reward_model_learns_a_control_cost_from_its_squared_actions():
    """Ant's reward charges 0.5 Σa² for effort, an even function of the actions. Labelled by that cost alone, 300
    labels teach r̂ it (per-step correlation 0.74); from (o, a) without the squares, r̂ stays near 0 (0.05 with 700
    labels, 0.2 with 2,800; NOTEBOOK, Ant), and PPO on r̂ saturates its actions."""
    *_, correlation = reward_model_accuracy("Ant-v5", 300, paid=lambda reward, info: info["reward_ctrl"])
    assert correlation >= 0.6, correlation


def test_a_reward_model_saved_before_the_squared_actions_is_a_one_line_error():
    """The benchmark diagnostics read a saved reward ensemble; one of (o, a) inputs, as before commit e53840f, does
    not fit today's (o, a, a²) and must say so in a line, and today's loads as it was saved."""
    saved_reward_ensemble = load_benchmark("final_reward").saved_reward_ensemble
    old = RewardEnsemble(obs_dim=4, act_dim=0, ensemble_size=3, dropout=0.0)  # 3 obs and 1 action, no square
    with pytest.raises(SystemExit, match=r"saw \(o, a\), before commit e53840f"):
        saved_reward_ensemble({"args": {"ensemble_size": 3}, "reward_ensemble": old.state_dict()}, 3, 1)
    today = RewardEnsemble(obs_dim=3, act_dim=1, ensemble_size=3, dropout=0.0)
    loaded = saved_reward_ensemble({"args": {"ensemble_size": 3}, "reward_ensemble": today.state_dict()}, 3, 1)
    saved, restored = today.state_dict(), loaded.state_dict()
    assert saved.keys() == restored.keys() and all(torch.equal(saved[k], restored[k]) for k in saved)


def test_final_reward_diagnostics_affine_fit_by_hand():
    """benchmark/final_reward.py's r̂ ≈ slope · (oracle + offset) and correlation, on rewards of known relation."""
    affine_fit = load_benchmark("final_reward").affine_fit
    oracle = np.array([0.0, 1.0, 2.0, 3.0])
    assert affine_fit(oracle, 3 * (oracle + 0.5)) == pytest.approx((3.0, 0.5, 1.0))
    assert affine_fit(oracle, -oracle) == pytest.approx((-1.0, 0.0, -1.0))
    # r̂ = oracle + (1, -1, -1, 1): the noise is orthogonal to the centred oracle, so the slope stays 1, the offset 0,
    # and the correlation is sqrt(var(oracle) / (var(oracle) + var(noise))) = sqrt(1.25 / 2.25)
    assert affine_fit(oracle, oracle + np.array([1, -1, -1, 1])) == pytest.approx((1.0, 0.0, math.sqrt(1.25 / 2.25)))
