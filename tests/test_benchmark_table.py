"""benchmark/run.py's table (the ratio of means to PPO, its bootstrap interval) and final_reward.py's measures, against
hand computations; an Atari grid run continued from its checkpoint."""

import contextlib
import csv
import fcntl
import io
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import REPO, assert_one_line_error, load_benchmark


def table_rows(markdown) -> dict[str, dict[str, str]]:
    """The runner's markdown table, each row by its config, as {column: cell}."""
    lines = markdown.read_text().splitlines()
    header = [c.strip() for c in lines[0].strip("|").split("|")]
    cells = ([c.strip() for c in line.strip("|").split("|")] for line in lines[2:])
    return {row[1]: dict(zip(header, row, strict=True)) for row in cells}


def test_table_gives_the_ratio_to_ppo_and_its_bootstrap_interval(tmp_path):
    runner = load_benchmark("run")
    returns = {("env", 1): 100, ("env", 2): 100, ("pref1400", 1): 50, ("pref1400", 2): 150, ("pref700", 1): 90}
    path = tmp_path / "results.csv"
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=runner.FIELDS)
        writer.writeheader()
        for (config, seed), value in returns.items():
            row = dict.fromkeys(runner.FIELDS, 0) | {"env_id": "Hopper-v5", "config": config, "seed": seed}
            writer.writerow(row | {"final_return_50ep": value, "command": "python prefppo_continuous.py"})
    runner.table(runner.Args(csv=path))
    rows = table_rows(path.with_suffix(".md"))
    # resampled means of (50, 150) are 50, 100, 150 with chances 1/4, 1/2, 1/4; PPO's are always 100
    assert rows["pref1400"]["ratio to PPO"] == "1.00"
    assert rows["pref1400"]["its 95% interval"] == "0.50–1.50"
    assert rows["pref700"]["ratio to PPO"] == "0.90"
    assert rows["pref700"]["its 95% interval"] == "–"  # one seed: no interval
    assert rows["env"]["its 95% interval"] == "–"


def test_atari_table_gives_the_score_and_its_points_to_a2c(tmp_path):
    runner = load_benchmark("run")
    scores = {("env", 1): 15.0, ("env", 2): 19.0, ("pref3300", 1): 12.0, ("pref3300", 2): 13.0}
    path = tmp_path / "atari.csv"
    for (config, seed), score in scores.items():
        row = dict.fromkeys(runner.FIELDS, 0) | {"env_id": "PongNoFrameskip-v4", "config": config, "seed": seed}
        row |= {"final_return_last10": score, "total_timesteps": 2_500_000, "sps": 100 if config == "env" else 90}
        runner.append_row(path, row | {"wall_time_s": 7200, "labels_used": 3300 * (config != "env")})
    runner.table(runner.Args(csv=path))
    rows = table_rows(path.with_suffix(".md"))
    assert rows["pref3300"]["frames"] == "10M" and rows["pref3300"]["score, last 10 games"] == "12.5 ± 0.5"
    assert rows["pref3300"]["points to A2C"] == "-4.5" and rows["env"]["points to A2C"] == "+0.0"
    assert rows["pref3300"]["SPS ratio"] == "0.90" and rows["pref3300"]["labels"] == "3300"
    assert rows["env"]["hours"] == "2.0"


def test_rows_say_what_libraries_they_ran_on_and_old_csvs_keep_their_columns(tmp_path):
    runner = load_benchmark("run")
    row = dict.fromkeys(runner.FIELDS, 1.0) | {"env_id": "Hopper-v5", "config": "env", "seed": 1}
    row |= {"command": "python prefppo_continuous.py", "versions": runner.VERSIONS}
    new = tmp_path / "new.csv"
    runner.append_row(new, row)
    (read,) = runner.read_rows(new)
    assert read["versions"] == runner.VERSIONS and "mujoco " in read["versions"] and ", cpu " in read["versions"]
    old = tmp_path / "old.csv"  # written before the versions column existed
    old_fields = [f for f in runner.FIELDS if f != "versions"]
    old.write_text(",".join(old_fields) + "\n")
    runner.append_row(old, row)
    (read,) = runner.read_rows(old)
    assert list(read) == old_fields and read["command"] == "python prefppo_continuous.py"


def log_episodes(folder: Path, episodes: list):
    """A run folder's TensorBoard events as the script writes them: each (step, return) an episode that ended at that
    step, with a training return of twice its standard one."""
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(folder / "runs" / "Hopper-v5__run")
    for step, value in episodes:
        writer.add_scalar("charts/episodic_return", value, step)
        writer.add_scalar("charts/training_return", 2 * value, step)
    writer.close()


def test_a_runs_curves_are_kept_beside_the_csv_and_plotted_without_its_work_folder(tmp_path):
    runner = load_benchmark("run")
    args = runner.Args(csv=tmp_path / "fig1.csv", work=tmp_path / "work")
    row = dict.fromkeys(runner.FIELDS, 0) | {"env_id": "Hopper-v5", "config": "env", "seed": 1, "total_timesteps": 1000}
    runner.append_row(args.csv, row)
    log_episodes(args.work / "Hopper-v5__env__1", [(960, 10.0), (980, 20.0), (1000, 60.0), (500, 7.0)])
    assert runner.record_curves(args, runner.read_rows(args.csv)) == 1
    assert runner.record_curves(args, runner.read_rows(args.csv)) == 0  # kept once
    shutil.rmtree(args.work)  # a new checkout: the CSV and its curves, no work folder
    grid, curves = runner.seed_curves(args, runner.read_rows(args.csv), "Hopper-v5", "env", "charts/episodic_return")
    assert curves.shape == (1, 101) and grid[-1] == 1000
    # smoothed over 5% of the run: the episodes that ended in (950, 1000] at the last point, (490, 500] at the 50th
    assert curves[0, -1] == 30.0 and curves[0, 50] == 7.0 and np.isnan(curves[0, 10])
    _, training = runner.seed_curves(args, runner.read_rows(args.csv), "Hopper-v5", "env", "charts/training_return")
    assert training[0, -1] == 60.0


@pytest.mark.filterwarnings("error::RuntimeWarning")  # NumPy's mean of an empty slice, where no episode has ended
def test_a_config_keeps_its_colour_when_the_configs_before_it_have_no_rows(tmp_path, monkeypatch):
    import matplotlib.figure

    runner = load_benchmark("run")
    args = runner.Args(csv=tmp_path / "fig1.csv", work=tmp_path / "work")
    row = dict.fromkeys(runner.FIELDS, 0) | {"env_id": "Hopper-v5", "config": "pref700", "seed": 1}
    runner.append_row(args.csv, row | {"total_timesteps": 1000})
    log_episodes(args.work / "Hopper-v5__pref700__1", [(500, 1.0), (1000, 1.0)])
    runner.record_curves(args, runner.read_rows(args.csv))
    figures = []
    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", lambda figure, *a, **k: figures.append(figure))
    runner.plot_fig1(args)
    runner.plot(args)
    fig1_panel = figures[0].axes[runner.PAPER_TASKS.index("Hopper-v5")]
    assert [line.get_color() for line in fig1_panel.lines] == [f"C{list(runner.FIG1_CONFIGS).index('pref700')}"]
    assert fig1_panel.lines[0].get_xdata()[0] == 500  # from the first point where an episode had ended
    assert figures[1].axes[0].lines[0].get_color() == f"C{list(runner.CONFIGS).index('pref700')}" != "C0"


def test_final_reward_fit_reads_the_reward_of_living_in_the_oracles_units():
    final_reward = load_benchmark("final_reward")
    oracle = np.array([1.0, 2.0, 4.0, 3.5])
    slope, offset, correlation = final_reward.affine_fit(oracle, 0.3 * (oracle + 0.2))
    assert (slope, offset, correlation) == pytest.approx((0.3, 0.2, 1.0))  # living worth 1.2 where the oracle pays 1
    slope, offset, _ = final_reward.affine_fit(oracle, 2.0 * oracle - 1.0)
    assert (slope, offset) == pytest.approx((2.0, -0.5))


def test_noise_bonus_is_what_a_reward_pays_for_the_policys_action_noise():
    """Against hand computations: E[Σ(σε)²] = 3σ² for a reward of Σa², and with the mean action on the bound 1 of a
    reward Σa the clip keeps only the downward half of the noise, 3 E[min(σε, 0)] = −3σ / √(2π)."""
    final_reward = load_benchmark("final_reward")
    torch.manual_seed(0)
    obs, std = torch.zeros(4000, 5), torch.full((3,), 0.1)
    squared = final_reward.noise_bonus(lambda o, a: (a**2).sum(-1), obs, torch.zeros(4000, 3), std)
    assert squared == pytest.approx(3 * 0.1**2, abs=5e-4)
    at_bound = final_reward.noise_bonus(lambda o, a: a.sum(-1), obs, torch.ones(4000, 3), std)
    assert at_bound == pytest.approx(-3 * 0.1 / np.sqrt(2 * np.pi), abs=3e-3)
    linear_inside = final_reward.noise_bonus(lambda o, a: a.sum(-1), obs, torch.zeros(4000, 3), std)
    assert linear_inside == pytest.approx(0.0, abs=3e-3)


def test_stochastic_return_plays_whole_standard_env_episodes_with_the_policys_noise():
    """With its noise at 1e-9 the policy plays its mean actions: the returns are those of the standard Hopper-v5 stepped
    by hand with the clipped mean actions from the same resets; with its own noise (std 1) the episodes differ."""
    import gymnasium as gym
    from gymnasium.wrappers.utils import RunningMeanStd

    final_reward = load_benchmark("final_reward")
    prefppo = final_reward.prefppo
    torch.manual_seed(0)
    envs = gym.vector.SyncVectorEnv([prefppo.make_env("Hopper-v5", 0, False, "test", False)])
    agent, obs_rms = prefppo.Agent(envs), RunningMeanStd(shape=(11,))
    returns, lengths = final_reward.stochastic_return(agent, obs_rms, "Hopper-v5", 2, action_std=1e-9, seed=7)
    for episode in range(2):
        env = gym.make("Hopper-v5")
        obs, _ = env.reset(seed=7 + episode)
        total, length, done = 0.0, 0, False
        while not done:
            with torch.no_grad():
                mean = agent.actor_mean(torch.tensor(prefppo.normalize_obs(obs[None], obs_rms), dtype=torch.float32))
            obs, reward, terminated, truncated, _ = env.step(mean[0].clamp(-1, 1).numpy())
            total, length, done = total + float(reward), length + 1, terminated or truncated
        assert (returns[episode], lengths[episode]) == pytest.approx((total, length), rel=1e-6)
    noisy, _ = final_reward.stochastic_return(agent, obs_rms, "Hopper-v5", 2, seed=7)
    assert not np.allclose(noisy, returns)


def stop_like_a_sessions_end(grid: list[str], cwd: Path, log: Path, reached: str) -> None:
    """Runs the grid command until its run's log shows `reached`, then kills the runner and its run together, as a
    session's end does, and dates the log 10 minutes back (nobody writing to it)."""
    runner = subprocess.Popen(grid, cwd=cwd, start_new_session=True, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)  # fmt: skip
    deadline = time.time() + 300
    while not (log.exists() and reached in log.read_text()):
        assert time.time() < deadline and runner.poll() is None
        time.sleep(0.2)
    os.killpg(runner.pid, signal.SIGKILL)
    runner.wait()
    os.utime(log, (time.time() - 600, time.time() - 600))


@pytest.mark.slow
def test_a_mujoco_grid_run_stopped_by_a_sessions_end_continues_from_its_checkpoint(tmp_path):
    grid = [sys.executable, str(REPO / "benchmark" / "run.py"), "--envs", "Hopper-v5", "--configs", "env",
            "--seeds", "1", "--jobs", "1", "--total-timesteps", "8192", "--csv", str(tmp_path / "fig1.csv"),
            "--work", "work", "--script-flags=--num-steps 512 --eval-episodes 1"]  # fmt: skip
    log = tmp_path / "work" / "Hopper-v5__env__1" / "log.txt"
    stop_like_a_sessions_end(grid, tmp_path, log, "global_step=2048, SPS=")

    subprocess.run(grid, cwd=tmp_path, check=True, capture_output=True, timeout=600)
    text = log.read_text()
    resumed = re.search(r"resumed .* at global_step=(\d+)", text)
    assert resumed, text[-2000:]  # before 2026-12-18 the runner started the run again from step 0
    resumed_at = int(resumed[1])
    assert 2048 <= resumed_at < 8192 and "done: 8192 steps" in text  # not started again from step 0
    assert len(list((log.parent / "runs").iterdir())) == 1  # in the same run folder
    (row,) = load_benchmark("run").read_rows(tmp_path / "fig1.csv")
    assert int(row["total_timesteps"]) == 8192 and np.isfinite(float(row["final_return_50ep"]))
    (curve,) = load_benchmark("run").read_rows(tmp_path / "fig1-curves.csv")  # kept beside the row, for the figures
    assert len(curve["charts/episodic_return"].split()) == 101 and curve["seed"] == "1"


def test_a_row_another_runner_holds_is_skipped(tmp_path):
    """Two runners given the same row: the second skips it while the first holds the row's lock, before it reads the
    row's log (whose 5-minute guard a run's quiet eval can outlast)."""
    run = load_benchmark("run")
    grid = dict(envs=["Hopper-v5"], configs=["env"], seeds=[1], csv=tmp_path / "fig1.csv", work=tmp_path / "work")
    args = run.Args(**grid, total_timesteps=512, script_flags="--num-steps 512 --eval-episodes 0")  # if run: seconds
    folder = tmp_path / "work" / "Hopper-v5__env__1"
    folder.mkdir(parents=True)
    with open(folder / "runner.lock", "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        output = io.StringIO()
        with contextlib.redirect_stdout(output):
            assert run.run_one(args, "Hopper-v5", "env", 1) == {}
    assert "another runner is running it" in output.getvalue()
    assert not (folder / "log.txt").exists()  # nothing started


@pytest.mark.slow
def test_an_atari_grid_run_stopped_by_a_sessions_end_continues_from_its_checkpoint(tmp_path):
    grid = [sys.executable, str(REPO / "benchmark" / "run.py"), "--envs", "PongNoFrameskip-v4", "--configs", "env",
            "--seeds", "1", "--jobs", "1", "--total-timesteps", "6000", "--csv", str(tmp_path / "atari.csv"),
            "--work", "work",  # relative, as in the README's commands
            "--script-flags=--num-envs 2 --log-interval 20 --checkpoint-interval 1"]  # fmt: skip
    log = tmp_path / "work" / "PongNoFrameskip-v4__env__1" / "log.txt"
    stop_like_a_sessions_end(grid, tmp_path, log, "global_step=2000, SPS=")

    subprocess.run(grid, cwd=tmp_path, check=True, capture_output=True, timeout=600)
    text = log.read_text()
    resumed_at = int(re.search(r"resumed .* at global_step=(\d+)", text)[1])
    assert 0 < resumed_at < 6000 and "done: 6000 steps" in text
    (row,) = load_benchmark("run").read_rows(tmp_path / "atari.csv")
    assert row["command"].startswith("python prefa2c_atari.py --env-id PongNoFrameskip-v4")
    assert "ale-py " in row["versions"] and float(row["sps"]) > 0 and np.isfinite(float(row["final_return_last10"]))
    assert "| PongNoFrameskip-v4 | env | 1 |" in (tmp_path / "atari.md").read_text()  # the table, written

    # the same grid to more steps continues the finished run, as 10M frames go on to 20M: a second row
    longer = [("8000" if flag == "6000" else flag) for flag in grid]
    subprocess.run(longer, cwd=tmp_path, check=True, capture_output=True, timeout=600)
    text = log.read_text()
    assert int(re.findall(r"resumed .* at global_step=(\d+)", text)[-1]) >= 5000 and "done: 8000 steps" in text
    rows = load_benchmark("run").read_rows(tmp_path / "atari.csv")
    assert [int(r["total_timesteps"]) for r in rows] == [6000, 8000]
    assert "| PongNoFrameskip-v4 | env | 1 | 0.032M |" in (tmp_path / "atari.md").read_text()


def test_rl_pace_is_the_rate_of_the_rl_progress_lines_after_the_warm_up():
    rl_pace = load_benchmark("rl_pace")
    paced = [(100.0, 0), (110.0, 1000), (120.0, 3000), (130.0, 5000)]  # (time, step)
    assert rl_pace.rl_pace(paced, skip=15.0) == 200.0  # the lines at 120 and 130 s
    assert rl_pace.rl_pace(paced, skip=0.0) == 5000 / 30
    assert np.isnan(rl_pace.rl_pace(paced, skip=25.0)) and np.isnan(rl_pace.rl_pace([], skip=0.0))


def test_rl_pace_reads_the_rl_progress_lines_of_a_real_run_and_not_the_random_policy_phase():
    """A tiny preference run: one random-policy rollout of 512 steps, then five of RL, each printing its step."""
    rl_pace = load_benchmark("rl_pace")
    from test_prefppo_runs import TINY  # 3072 steps of 512 a rollout

    paced = []
    command = f"prefppo_continuous.py --env-id Hopper-v5 {' '.join(TINY)} --num-labels 12 --pretrain-epochs 5"
    rl_pace.timed_progress(command, seconds=600, paced=paced)
    assert [step for _, step in paced] == [1024, 1536, 2048, 2560, 3072]
    assert [t for t, _ in paced] == sorted(t for t, _ in paced)


@pytest.mark.slow
@pytest.mark.parametrize(
    ("script", "flags", "message"),
    [
        ("final_reward.py", [], "give one or more"),
        ("final_reward.py", ["missing.pt"], "no such checkpoint: missing.pt"),
        ("final_reward.py", ["missing.pt", "--episodes", "-1"], "--episodes must be in [0, inf), got -1"),
        ("final_reward.py", ["missing.pt", "--action-std", "0"], "--action-std must be in (0, inf), got 0.0"),
        ("rl_pace.py", ["--first", "nothing.py", "--second", "prefppo_continuous.py"], "--first must start"),
        ("rl_pace.py", ["--first=prefppo_continuous.py", "--second=prefppo_continuous.py", "--skip=-1"], "got -1.0"),
        (
            "rl_pace.py",
            ["--first=prefppo_continuous.py", "--second=prefppo_continuous.py", "--seconds=5", "--skip=5"],
            "--skip 5.0 must be less than --seconds 5.0",
        ),
    ],
)
def test_the_diagnostics_refuse_bad_input_in_one_line(run_script, script, flags, message):
    """benchmark/final_reward.py and rl_pace.py check their flags before any run starts."""
    assert_one_line_error(run_script(f"benchmark/{script}", *flags, check=False, no_cuda=False), message)
