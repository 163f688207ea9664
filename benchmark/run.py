"""Runs a grid of prefppo_continuous.py (MuJoCo) or prefa2c_atari.py (Atari) jobs side by side (one thread each),
writes one CSV row per finished run, a
plot of true return vs steps per configuration (mean and min-max over seeds) and a table of each configuration's ratio
to PPO on the true reward, with a bootstrap interval over seeds.

    python benchmark/run.py --envs Hopper-v5 HalfCheetah-v5 --configs env pref1400 pref700 --seeds 1 2 3 --jobs 2
    python benchmark/run.py --plot-only            # redraw the plots from the CSV and its fig1-curves.csv

A run already in the CSV is not run again, so the same command resumes an interrupted grid.
"""

import csv
import fcntl
import functools
import importlib.metadata
import json
import math
import os
import platform
import re
import shlex
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tyro
from scipy.stats import bootstrap
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

REPO = Path(__file__).resolve().parents[1]
HERE = REPO / "benchmark"
CONFIGS = {
    "env": ["--reward-source", "env"],
    "env-fixed": ["--reward-source", "env", "--fixed-horizon", "True"],  # true reward, no termination: the paper's envs
    "pref1400": ["--num-labels", "1400"],
    "pref700": ["--num-labels", "700"],
    "pref350": ["--num-labels", "350"],
    # the paper's fixed-horizon episodes (App. A), the default on Ant only (FIXED_HORIZON_TASKS)
    "pref1400-fixed": ["--num-labels", "1400", "--fixed-horizon", "True"],
    # T0 = 2e5 is 0.2 of the default 1M-step run, as App. A.1's 2e6 is of its 1e7-step MuJoCo runs (not scaled with
    # --total-timesteps)
    "pref1400-horizon0.2": ["--num-labels", "1400", "--label-schedule-horizon", "2e5"],
    "pref700-horizon0.2": ["--num-labels", "700", "--label-schedule-horizon", "2e5"],
    # issue 6: query pickers at a small budget, where the choice of queries matters most
    "pref350-random": ["--num-labels", "350", "--query-selection", "random"],
    "pref350-disagreement": ["--num-labels", "350", "--query-selection", "disagreement"],
    "pref350-diverse": ["--num-labels", "350", "--query-selection", "diverse"],
    # issue 6: B-Pref's teachers
    "pref1400-stoc": ["--num-labels", "1400", "--teacher", "stoc"],
    "pref1400-mistake": ["--num-labels", "1400", "--teacher", "mistake"],
    "pref1400-skip": ["--num-labels", "1400", "--teacher", "skip"],
    "pref1400-equal": ["--num-labels", "1400", "--teacher", "equal"],
    "pref1400-myopic": ["--num-labels", "1400", "--teacher", "myopic"],
    # the ablations of Sec. 3.3, at 1400 labels
    "pref1400-random-queries": ["--num-labels", "1400", "--query-selection", "random"],
    "pref1400-no-ensemble": ["--num-labels", "1400", "--ensemble-size", "1", "--query-selection", "random"],
    "pref1400-no-online-queries": ["--num-labels", "1400", "--initial-label-fraction", "1"],
    "pref1400-no-regularization": ["--num-labels", "1400", "--reward-l2", "0"],
    "pref1400-no-segments": ["--num-labels", "1400", "--segment-length", "1"],
    "pref1400-target": ["--num-labels", "1400", "--reward-loss", "regression"],
    # Atari (App. A.2): the paper's smallest budget, its default
    "pref3300": ["--num-labels", "3300"],
}
# The paper's Fig. 1 (Sec. 3.1.1), in its order. Steps per run: 1M for the locomotion tasks; for the other three, where
# this script's PPO on the true reward has settled (NOTEBOOK.md, Fig. 1).
PAPER_TASKS = ["Hopper-v5", "Walker2d-v5", "HalfCheetah-v5", "Swimmer-v5", "Ant-v5", "Reacher-v5",
               "InvertedPendulum-v5", "InvertedDoublePendulum-v5"]  # fmt: skip
STEPS = {"Reacher-v5": 500_000, "InvertedPendulum-v5": 200_000, "InvertedDoublePendulum-v5": 500_000}
ATARI_STEPS = 2_500_000  # agent steps of an Atari run: 10M frames
FIELDS = ["env_id", "config", "seed", "total_timesteps", "final_return_last10", "eval_return_mean", "eval_return_std",
          "training_return_last10", "sps", "wall_time_s", "labels_used", "reward_val_accuracy",
          "true_reward_correlation", "command", "versions", "final_return_50ep", "final_return_50ep_se",
          "action_std"]  # fmt: skip
# The curves a MuJoCo run keeps beside its row (fig1-curves.csv for fig1.csv), one value per 1% of the run.
CURVE_TAGS = ["charts/episodic_return", "charts/training_return"]
CURVE_POINTS = 101
CURVE_FIELDS = ["env_id", "config", "seed", "total_timesteps", *CURVE_TAGS]
# What benchmark/final_reward.py prints of the final stochastic policy's whole standard-env episodes.
FINAL_EPISODES = 50
FINAL_LINE = re.compile(r"episodes of the stochastic policy \(action std (\S+)\): true return (\S+) ± (\S+),")
# A seeded CPU run repeats exactly only with the same libraries: Hopper PPO seed 1 gave 3400 on an earlier session's
# install and 3325 on a later one (NOTEBOOK.md); and on the same processor: the libraries' kernels follow its vector
# units (an AVX-512 Xeon and an AVX2 EPYC ran the same install differently). So each row says what it ran on.
CPUINFO = Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").exists() else []  # Linux
CPU = next((line.split(":", 1)[1].strip() for line in CPUINFO if line.startswith("model name")), platform.processor())
VERSIONS = ", ".join(f"{name} {importlib.metadata.version(name)}" for name in ("torch", "gymnasium", "mujoco", "numpy"))
VERSIONS += f", cpu {CPU or 'unknown'}"


@dataclass
class Args:
    envs: list[str] = field(default_factory=lambda: ["Hopper-v5", "HalfCheetah-v5"])
    """environment ids"""
    configs: list[str] = field(default_factory=lambda: ["env", "pref1400", "pref700"])
    """configurations, from CONFIGS"""
    seeds: list[int] = field(default_factory=lambda: [1, 2, 3])
    """seeds"""
    jobs: int = 2
    """runs side by side, each with one thread (one per core)"""
    total_timesteps: int | None = None
    """steps per run (default: the env's in STEPS, else 1M)"""
    csv: Path = HERE / "results.csv"
    """where the rows go; the table (.md) and the plots (.png) are written next to it"""
    work: Path = HERE / "work"
    """one folder per run: its log and TensorBoard events"""
    plot_only: bool = False
    """redraw the plots from what is there, run nothing"""
    script_flags: str = ""
    """more flags for every run, after the config's, given with `=`: --script-flags='--num-steps 512 --num-labels 10'"""

    # Slurm: the grid as one array job, a task per run, and a job that collects it when all tasks have ended
    slurm: bool = False
    """submit the runs not yet in the CSV to Slurm (`sbatch --array`) instead of running them here"""
    slurm_template: Path = HERE / "prefppo.slurm_template"
    """the sbatch script each task runs, with {{placeholders}}: copy it and edit the copy for your cluster"""
    partition: str | None = None
    """Slurm partition (None: the cluster's default)"""
    time: str = "01:00:00"
    """Slurm time limit per task (one 1M-step run: 20-40 minutes on one core)"""
    account: str | None = None
    """Slurm account to charge (None: your default)"""
    cpus_per_task: int = 1
    """cores per task; each run uses one thread"""
    collect: bool = False
    """gather the submitted grids' finished tasks into the CSV, the table and the figures; list the failed ones"""
    task: int | None = None
    """(set by the Slurm job) run task number TASK of --tasks-file"""
    tasks_file: Path | None = None
    """(set by the Slurm job) a submitted grid's tasks.json"""


def scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    events.Reload()
    return {tag: [(e.step, e.value) for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def wall_time(run_dir: Path) -> float:
    """Seconds from the run's first logged scalar to its last, summed over its sessions (an events file each, as
    --resume writes a new one): the time between two sessions does not count."""
    total = 0.0
    for events_file in run_dir.glob("events.out.tfevents.*"):
        events = EventAccumulator(str(events_file), size_guidance={"scalars": 0})
        events.Reload()
        times = [e.wall_time for tag in events.Tags()["scalars"] for e in events.Scalars(tag)]
        total += max(times) - min(times) if times else 0.0
    return total


def is_atari(env_id: str) -> bool:
    return env_id.endswith("NoFrameskip-v4")


def events_dir(folder: Path) -> Path:
    return next((folder / "runs").iterdir())


def last(series, default=float("nan")):
    return series[-1][1] if series else default


def steps_of(args: Args, env_id: str) -> int:
    return args.total_timesteps or STEPS.get(env_id, ATARI_STEPS if is_atari(env_id) else 1_000_000)


def final_policy_return(folder: Path) -> dict:
    """The measure of the Results: benchmark/final_reward.py's episodes of the run's final stochastic policy."""
    (model,) = events_dir(folder).glob("*.cleanrl_model")
    command = [sys.executable, str(HERE / "final_reward.py"), str(model), "--steps", "0",
               "--episodes", str(FINAL_EPISODES)]  # fmt: skip
    proc = subprocess.run(command, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
    found = FINAL_LINE.search(proc.stdout)
    if not found:
        print(f"final_reward.py failed on {model}: {proc.stderr[-500:]}", flush=True)
        return {}
    return {
        "action_std": float(found[1]),
        "final_return_50ep": float(found[2]),
        "final_return_50ep_se": float(found[3]),
    }


def run_one(args: Args, env_id: str, config: str, seed: int) -> dict:
    """Runs (or continues, or only collects) one row, holding its folder's lock: a second runner given the same row
    skips it, and the lock goes with the process that held it, however it ends."""
    folder = args.work / f"{env_id}__{config}__{seed}"
    folder.mkdir(parents=True, exist_ok=True)
    with open(folder / "runner.lock", "w") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"skipped {folder}: another runner is running it", flush=True)
            return {}
        except OSError:  # a file system without locks (some NFS): the log's age is then the only guard
            pass
        return run_locked(args, env_id, config, seed, folder)


def run_locked(args: Args, env_id: str, config: str, seed: int, folder: Path) -> dict:
    script = "prefa2c_atari.py" if is_atari(env_id) else "prefppo_continuous.py"
    command = [sys.executable, str(REPO / script), "--env-id", env_id, "--seed", str(seed),
               "--total-timesteps", str(steps_of(args, env_id)), "--no-cuda", "--save-model",
               *CONFIGS[config], *shlex.split(args.script_flags)]  # fmt: skip
    if (env_id, config, seed, steps_of(args, env_id)) in {run_key(r) for r in read_rows(args.csv)}:
        return {}  # another runner on the same CSV did it while this one waited
    # a run that finished while no runner watched it is only collected
    log_text = (folder / "log.txt").read_text() if (folder / "log.txt").exists() else ""
    # (an older MuJoCo log ends in its eval); an Atari run that ended short of the steps asked is continued to them
    ended = re.findall(r"\ndone: (\d+) steps", log_text)
    longer = is_atari(env_id) and ended and int(ended[-1]) < steps_of(args, env_id)
    finished = (bool(ended) and not longer) or "eval: true return" in log_text
    running = log_text and not log_text.rstrip().splitlines()[-1].startswith("done: ")
    if not finished and running and time.time() - (folder / "log.txt").stat().st_mtime < 300:
        print(f"skipped {folder}: its log changed in the last 5 minutes, another process is running it", flush=True)
        return {}
    # a run that a session's end stopped continues from its checkpoint: an Atari run takes hours, and a MuJoCo run
    # started late in a session would never finish under a load of two runs and the tests
    checkpoints = list((folder / "runs").glob("*/checkpoint.pt"))
    if not finished:
        run = command
        if checkpoints:  # the run's folder as seen from cwd=folder, wherever --work points
            run = [
                sys.executable,
                str(REPO / script),
                "--no-cuda",
                "--resume",
                str(checkpoints[0].parent.relative_to(folder)),
                "--total-timesteps",  # a finished run continued to more steps, or the same
                str(steps_of(args, env_id)),
            ]
        else:
            shutil.rmtree(folder / "runs", ignore_errors=True)
        with open(folder / "log.txt", "a" if checkpoints else "w") as log:
            proc = subprocess.run(run, cwd=folder, stdout=log, stderr=subprocess.STDOUT,
                                  env=dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1"))  # fmt: skip
        if proc.returncode != 0:
            print(f"FAILED {folder} (see log.txt)", flush=True)
            return {}
    logged = scalars(events_dir(folder))
    episode_returns = [v for _, v in logged.get("charts/episodic_return", [])]
    eval_returns = [v for _, v in logged.get("eval/episodic_return", [])]
    training_returns = [v for _, v in logged.get("charts/training_return", [])] or episode_returns  # older runs
    row = {
        "env_id": env_id, "config": config, "seed": seed, "total_timesteps": steps_of(args, env_id),
        "final_return_last10": np.mean(episode_returns[-10:]), "eval_return_mean": np.mean(eval_returns),
        "eval_return_std": np.std(eval_returns), "training_return_last10": np.mean(training_returns[-10:]),
        "sps": last(logged.get("charts/SPS", [])),
        "wall_time_s": round(wall_time(events_dir(folder))),
        "labels_used": int(last(logged.get("reward/labels", []), 0)),
        "reward_val_accuracy": last(logged.get("reward/val_accuracy", [])),
        "true_reward_correlation": last(logged.get("reward/true_reward_correlation", [])),
        "command": shlex.join(["python", script, *command[2:]]),
        "versions": VERSIONS + (f", ale-py {importlib.metadata.version('ale-py')}" if is_atari(env_id) else ""),
        **({} if is_atari(env_id) else final_policy_return(folder)),  # Atari's measure: the last 10 games
    }  # fmt: skip
    print(f"done {env_id} {config} seed={seed}: 50 episodes={row.get('final_return_50ep', math.nan):.0f} "
          f"last10={row['final_return_last10']:.0f} eval={row['eval_return_mean']:.0f} sps={row['sps']:.0f}",
          flush=True)  # fmt: skip
    return row


def run_key(row: dict) -> tuple[str, str, int, int]:
    """What identifies a row: env, config, seed and the run's steps (an Atari run of 10M frames continued to 20M is
    another row of the same folder)."""
    return row["env_id"], row["config"], int(row["seed"]), int(row["total_timesteps"])


def read_rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with open(path) as f:
        return list(csv.DictReader(f))


def append_row(path: Path, row: dict, fields: list[str] = FIELDS):
    new, header = not path.exists(), fields
    if not new:
        with open(path) as f:
            header = next(csv.reader(f), None) or fields  # a CSV from before a column was added keeps its columns
    with open(path, "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=header, extrasaction="ignore")
        if new:
            writer.writeheader()
        writer.writerow({k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in row.items()})


def append_new_rows(path: Path, rows: list[dict], fields: list[str] = FIELDS) -> int:
    """Appends the rows whose `run_key` the CSV lacks, holding a lock on it: two collectors that run at once
    write each row once. Returns how many were written."""
    with open(path.with_name(path.name + ".lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        have = {run_key(r) for r in read_rows(path)}
        new = [r for r in rows if run_key(r) not in have]
        for row in new:
            append_row(path, row, fields)
        return len(new)


# ---- Slurm: `--slurm` submits, each task runs `--task`, `--collect` gathers (after the array job, or by hand) ----
def slurm(command: list[str]) -> str:
    proc = subprocess.run(command, capture_output=True, text=True)
    if proc.returncode != 0:
        raise SystemExit(f"error: {shlex.join(command)} failed: {proc.stderr.strip()}")
    return proc.stdout.strip()


def sbatch_options(args: Args) -> list[str]:
    options = [f"--time={args.time}", f"--cpus-per-task={args.cpus_per_task}"]
    return options + [f"--{name}={value}" for name in ("partition", "account") if (value := getattr(args, name))]


def submissions(args: Args) -> list[tuple[Path, dict]]:
    """Every grid submitted from this work folder: its folder and its tasks.json."""
    return [(f.parent, json.loads(f.read_text())) for f in sorted((args.work / "slurm").glob("*/tasks.json"))]


def task_states(job_ids: list[str]) -> dict[str, str]:
    """Slurm's state of each array task ("<job>_<index>"): squeue for the ones queued or running, sacct for the
    ended ones where the cluster keeps accounting (where it does not, a task that left no row failed)."""
    if not job_ids:
        return {}
    jobs = ",".join(job_ids)
    states = {}
    ended = subprocess.run(["sacct", "-n", "-X", "-P", "-j", jobs, "-o", "JobID,State"], capture_output=True, text=True)
    queued = subprocess.run(["squeue", "-h", "-r", "-j", jobs, "-o", "%i %T"], capture_output=True, text=True)
    for line in ended.stdout.splitlines() if ended.returncode == 0 else []:
        task, state = line.split("|")[:2]
        states[task] = state.split()[0]
    for line in queued.stdout.splitlines() if queued.returncode == 0 else []:
        task, state = line.split()
        states[task] = state
    return states


def collect(args: Args) -> list[tuple[str, str, int]]:
    """Rows of the submitted grids' finished tasks into the CSV; prints the tasks still queued or running and the
    failed ones with the last lines of their logs. Returns the (env, config, seed) still queued or running."""
    grids = submissions(args)
    states = task_states([grid["job_id"] for _, grid in grids if grid.get("job_id")])
    rows, waiting, failed = [], [], []
    for folder, grid in grids:
        for index, (env_id, config, seed) in enumerate(grid["tasks"]):
            result = args.work / f"{env_id}__{config}__{seed}" / "row.json"
            state = states.get(f"{grid.get('job_id')}_{index}", "ENDED")
            if result.exists():
                rows.append(json.loads(result.read_text()))
            elif state in ("PENDING", "RUNNING", "CONFIGURING", "COMPLETING", "REQUEUED", "SUSPENDED"):
                waiting.append((env_id, config, seed))
            else:
                failed.append((env_id, config, seed, state, folder / f"task_{index}.out"))
    written = append_new_rows(args.csv, rows)
    print(f"collected {written} new rows into {args.csv}; {len(waiting)} tasks queued or running", flush=True)
    done = {run_key(r) for r in read_rows(args.csv)}
    for env_id, config, seed, state, log in failed:
        if (env_id, config, int(seed), steps_of(args, env_id)) in done:
            continue  # an earlier submission's failure, run again since
        run_log = args.work / f"{env_id}__{config}__{seed}" / "log.txt"
        log = run_log if run_log.exists() else log  # the run's own log, else Slurm's output of the task
        tail = "".join(log.read_text().splitlines(keepends=True)[-5:]) if log.exists() else "(no log)"
        print(f"FAILED {env_id} {config} seed={seed} ({state}); the same --slurm command submits it again:\n{tail}")
    return waiting


def submit(args: Args, grid: list[tuple[str, str, int]]):
    """One `sbatch --array` job, a task per run, and a collect job that starts when every task has ended."""
    if not grid:
        print("nothing to submit: every run of the grid is in the CSV or queued")
        return
    folder = args.work / "slurm" / time.strftime("%Y%m%d-%H%M%S")
    folder.mkdir(parents=True)
    runner = {"csv": str(args.csv), "work": str(args.work), "script_flags": args.script_flags}
    if args.total_timesteps:
        runner["total_timesteps"] = args.total_timesteps
    tasks_file = folder / "tasks.json"
    tasks_file.write_text(json.dumps({"tasks": grid, "runner": runner}))
    task_command = [sys.executable, str(HERE / "run.py"), "--task", "$SLURM_ARRAY_TASK_ID", "--tasks-file",
                    str(tasks_file)]  # fmt: skip
    fills = {
        "job_name": "prefppo-grid",
        "array": f"0-{len(grid) - 1}",
        "output": str(folder / "task_%a.out"),
        "options": "\n".join(f"#SBATCH {option}" for option in sbatch_options(args)),
        "repo": str(REPO),
        "command": shlex.join(task_command).replace("'$SLURM_ARRAY_TASK_ID'", '"$SLURM_ARRAY_TASK_ID"'),
    }
    script = args.slurm_template.read_text()
    for name, value in fills.items():
        script = script.replace("{{" + name + "}}", value)
    (folder / "grid.sbatch").write_text(script)
    job_id = slurm(["sbatch", "--parsable", str(folder / "grid.sbatch")]).split(";")[0]
    tasks_file.write_text(json.dumps({"tasks": grid, "runner": runner, "job_id": job_id}))
    collect_command = [sys.executable, str(HERE / "run.py"), "--collect", "--csv", str(args.csv), "--work",
                       str(args.work)]  # fmt: skip
    collect_id = slurm(["sbatch", "--parsable", f"--dependency=afterany:{job_id}", "--job-name=prefppo-collect",
                        f"--output={folder / 'collect.out'}", *sbatch_options(args), "--wrap",
                        shlex.join(collect_command)]).split(";")[0]  # fmt: skip
    print(f"submitted {len(grid)} runs as array job {job_id} ({folder / 'grid.sbatch'}), collected by job "
          f"{collect_id} when they have ended; by hand: python benchmark/run.py --collect --csv {args.csv} --work "
          f"{args.work}")  # fmt: skip


def run_task(args: Args):
    """One task of a submitted grid: its run, then its row next to it (row.json), for --collect."""
    grid = json.loads(args.tasks_file.read_text())
    env_id, config, seed = grid["tasks"][args.task]
    runner = Args(**{**grid["runner"], "csv": Path(grid["runner"]["csv"]), "work": Path(grid["runner"]["work"])})
    row = run_one(runner, env_id, config, seed)
    if not row:
        raise SystemExit(f"error: the run {env_id} {config} seed={seed} failed, see its log.txt")
    result = runner.work / f"{env_id}__{config}__{seed}" / "row.json"
    result.with_suffix(".tmp").write_text(json.dumps(row))
    os.replace(result.with_suffix(".tmp"), result)


def smoothed(steps, values, at, width):
    """Mean return of the episodes that ended in the `width` steps up to `at` (nan where none did)."""
    window = (steps > at - width) & (steps <= at)
    return values[window].mean() if window.any() else np.nan


def curves_path(csv_path: Path) -> Path:
    return csv_path.with_name(f"{csv_path.stem}-curves.csv")


def record_curves(args: Args, rows: list[dict]) -> int:
    """Keeps each MuJoCo row's curves (CURVE_TAGS, smoothed over 5% of the run, CURVE_POINTS points) next to the CSV,
    from its run's TensorBoard logs: the CSV is committed, the work folders are not, and a new checkout has none.
    Returns how many runs were added."""
    curves, kept = [], {run_key(c) for c in read_rows(curves_path(args.csv))}
    for r in rows:
        folder = args.work / f"{r['env_id']}__{r['config']}__{r['seed']}"
        if run_key(r) in kept or is_atari(r["env_id"]) or not (folder / "runs").is_dir():  # Atari's: atari_curves.py
            continue
        logged = scalars(events_dir(folder))
        grid = np.linspace(0, int(r["total_timesteps"]), CURVE_POINTS)
        curve = {key: r[key] for key in ("env_id", "config", "seed", "total_timesteps")}
        for tag in CURVE_TAGS:
            steps, values = np.array(logged.get(tag, logged["charts/episodic_return"])).T  # older runs: one tag
            curve[tag] = " ".join(f"{smoothed(steps, values, g, 0.05 * grid[-1]):.4g}" for g in grid)
        curves.append(curve)
    return append_new_rows(curves_path(args.csv), curves, CURVE_FIELDS) if curves else 0


def seed_curves(args: Args, rows: list[dict], env_id: str, config: str, tag: str):
    """Each seed's curve of `tag` from the CSV's curves file, on a common grid: (grid, curves (seeds, CURVE_POINTS))."""
    recorded = {run_key(c): c for c in read_rows(curves_path(args.csv))}
    curves, grid = [], None
    for r in rows:
        if r["env_id"] != env_id or r["config"] != config:
            continue
        if run_key(r) not in recorded:
            print(f"not plotted: {env_id} {config} seed {r['seed']}, whose curves were not kept (the row is older)")
            continue
        grid = np.linspace(0, int(r["total_timesteps"]), CURVE_POINTS)
        curves.append([float(v) for v in recorded[run_key(r)][tag].split()])
    return grid, np.array(curves)


def draw_seeds(ax, grid, curves, colour: str, label: str):
    """The seeds' mean curve and their min-max band, in one colour, labelled with the number of seeds."""
    logged = ~np.isnan(curves).all(0)  # not step 0, where no episode has ended yet: NumPy warns of an empty mean there
    grid, curves = grid[logged], curves[:, logged]
    ax.plot(grid, np.nanmean(curves, 0), color=colour, label=f"{label} ({len(curves)} seeds)")
    ax.fill_between(grid, np.nanmin(curves, 0), np.nanmax(curves, 0), color=colour, alpha=0.2)


def plot(args: Args):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_rows(args.csv)
    panels = {"charts/episodic_return": "true return, standard env (with termination)",
              "charts/training_return": "true return of the training episode"}  # fmt: skip
    for env_id in sorted({r["env_id"] for r in rows if not is_atari(r["env_id"])}):  # Atari's: atari_curves.py
        fig, axes = plt.subplots(1, 2, figsize=(11, 4))
        for ax, (tag, ylabel) in zip(axes, panels.items(), strict=True):
            for number, config in enumerate(CONFIGS):  # a config keeps its colour in every figure
                grid, curves = seed_curves(args, rows, env_id, config, tag)
                if not len(curves):
                    continue
                draw_seeds(ax, grid, curves, f"C{number}", config)
            ax.set(title=env_id, xlabel="environment steps", ylabel=ylabel)
            ax.legend()
        fig.tight_layout()
        # next to the CSV: benchmark/<env>.png for the default one, <csv name>-<env>.png for another
        path = args.csv.with_name(f"{env_id}.png" if args.csv.stem == "results" else f"{args.csv.stem}-{env_id}.png")
        fig.savefig(path, dpi=100)
        print(f"wrote {path}")


FIG1_CONFIGS = {"env": "RL on the true reward (PPO)", "pref1400": "1400 synthetic labels",
                "pref700": "700 synthetic labels"}  # fmt: skip


def plot_fig1(args: Args):
    """The paper's Fig. 1 layout: a panel per task, PPO on the true reward and each label budget, the mean over seeds
    and their min-max band of the true return of the training episodes (standard env): <csv name>.png."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_rows(args.csv)
    tasks = [t for t in PAPER_TASKS if any(r["env_id"] == t for r in rows)]
    if not tasks:
        return
    fig, axes = plt.subplots(2, 4, figsize=(16, 7), squeeze=False)
    for ax, env_id in zip(axes.flat, PAPER_TASKS, strict=True):
        ax.set(title=env_id, xlabel="environment steps")
        for number, (config, label) in enumerate(FIG1_CONFIGS.items()):  # a config keeps its colour in every panel
            grid, curves = seed_curves(args, rows, env_id, config, "charts/episodic_return")
            if not len(curves):
                continue
            draw_seeds(ax, grid, curves, f"C{number}", label)
        if ax.lines:
            ax.legend(fontsize=7)
        else:
            ax.text(0.5, 0.5, "not run yet", ha="center", va="center", transform=ax.transAxes, color="grey")
            ax.set(xticks=[], yticks=[])
    axes[0, 0].set_ylabel("true return")
    axes[1, 0].set_ylabel("true return")
    fig.tight_layout()
    path = args.csv.with_suffix(".png")
    fig.savefig(path, dpi=90)
    print(f"wrote {path}")


@functools.cache
def random_policy_return(env_id: str) -> float:
    """Mean true return of the randomly initialised policy (an untrained Agent, seed 1: actions about N(0, 1)) over
    FINAL_EPISODES standard-env episodes: the floor that a run must stay above. Not measured for Atari (NaN)."""
    if is_atari(env_id):
        return math.nan
    sys.path.insert(0, str(HERE))
    import final_reward
    import gymnasium as gym
    import torch
    from gymnasium.wrappers.utils import RunningMeanStd

    torch.manual_seed(1)
    envs = gym.vector.SyncVectorEnv([final_reward.prefppo.make_env(env_id, 0, False, "random", False)])
    agent = final_reward.prefppo.Agent(envs)
    obs_rms = RunningMeanStd(shape=envs.single_observation_space.shape)
    returns, _ = final_reward.stochastic_return(agent, obs_rms, env_id, FINAL_EPISODES, seed=1)
    return float(returns.mean())


def table(args: Args):
    """Markdown table of the CSV: mean ± std over seeds, and each configuration's ratio to `env` (PPO, true reward)
    with a 95% percentile-bootstrap interval, seeds resampled within each of the two configurations, and its score
    (R - R_random) / (R_PPO - R_random), which also reads right where returns are negative (Reacher). The measure is
    the final stochastic policy's return over 50 standard-env episodes; a CSV from before it has the last 10 training
    episodes instead."""
    rows = read_rows(args.csv)
    if rows and all(is_atari(r["env_id"]) for r in rows):
        return atari_table(args, rows)
    measure = "final_return_50ep" if rows and all(r.get("final_return_50ep") for r in rows) else "final_return_last10"
    groups = {}
    for r in rows:
        groups.setdefault((r["env_id"], r["config"]), []).append(r)

    def column(group, key):
        return np.array([float(r.get(key) or "nan") for r in group])

    def ratio_interval(ret, ppo):
        if len(ret) < 2 or len(ppo) < 2:
            return "–"
        ratio = bootstrap((ret, ppo), lambda a, b, axis: a.mean(axis) / b.mean(axis), method="percentile",
                          n_resamples=10_000, rng=np.random.default_rng(0)).confidence_interval  # fmt: skip
        return f"{ratio.low:.2f}–{ratio.high:.2f}"

    measure_name = "return, 50 episodes" if measure == "final_return_50ep" else "return, last 10 episodes"
    header = ["env", "config", "seeds", "steps", measure_name, "ratio to PPO", "its 95% interval", "score",
              "eval return (10 ep.)", "ratio", "return, last 10", "action std", "SPS", "SPS ratio", "labels",
              "val. accuracy", "reward corr."]  # fmt: skip
    lines = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    order = {env_id: i for i, env_id in enumerate(PAPER_TASKS)}
    for (env_id, config), group in sorted(groups.items(), key=lambda g: (order.get(g[0][0], 99), g[0])):
        ppo_group = groups.get((env_id, "env"), [])
        ret, ppo = column(group, measure), column(ppo_group, measure)
        ev, ppo_ev = column(group, "eval_return_mean"), column(ppo_group, "eval_return_mean")
        sps, ppo_sps = column(group, "sps"), column(ppo_group, "sps")

        def ratio(a, b):
            return f"{a.mean() / b.mean():.2f}" if len(b) and b.mean() else "–"

        floor = random_policy_return(env_id)  # score: 0 for the random initial policy, 1 for PPO
        score = f"{(ret.mean() - floor) / (ppo.mean() - floor):.2f}" if len(ppo) else "–"
        cells = [env_id, config, len(group), group[0]["total_timesteps"], f"{ret.mean():.0f} ± {ret.std():.0f}",
                 ratio(ret, ppo), "–" if config == "env" else ratio_interval(ret, ppo), score,
                 f"{ev.mean():.0f} ± {ev.std():.0f}", ratio(ev, ppo_ev),
                 f"{column(group, 'final_return_last10').mean():.0f}", f"{column(group, 'action_std').mean():.2f}",
                 f"{sps.mean():.0f}", ratio(sps, ppo_sps), f"{column(group, 'labels_used').mean():.0f}",
                 f"{column(group, 'reward_val_accuracy').mean():.2f}",
                 f"{column(group, 'true_reward_correlation').mean():.2f}"]  # fmt: skip
        lines.append("| " + " | ".join(str(c) for c in cells) + " |")
    args.csv.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def atari_table(args: Args, rows: list[dict]):
    """Markdown table of an Atari CSV: the mean true score of the last 10 games, mean ± std over seeds, and its
    difference to A2C on the true score (`env`) in points, the measure of the Atari targets."""
    groups = {}
    for r in rows:  # a run continued to 20M frames is another row than its 10M
        groups.setdefault((r["env_id"], int(r["total_timesteps"]), r["config"]), []).append(r)
    lines = []
    for (env_id, steps, config), group in sorted(groups.items()):

        def mean(key, of=group):
            return np.mean([float(r.get(key) or "nan") for r in of]) if of else math.nan

        scores, a2c = np.array([float(r["final_return_last10"]) for r in group]), groups.get((env_id, steps, "env"), [])
        cells = {
            "game": env_id,
            "config": config,
            "seeds": len(group),
            "frames": f"{4 * steps / 1e6:g}M",  # 4 frames an agent step
            "score, last 10 games": f"{scores.mean():.1f} ± {scores.std():.1f}",
            "points to A2C": f"{scores.mean() - mean('final_return_last10', a2c):+.1f}",
            "labels": f"{mean('labels_used'):.0f}",
            "val. accuracy": f"{mean('reward_val_accuracy'):.2f}",
            "reward corr.": f"{mean('true_reward_correlation'):.2f}",
            "SPS": f"{mean('sps'):.0f}",
            "SPS ratio": f"{mean('sps') / mean('sps', a2c):.2f}",
            "hours": f"{mean('wall_time_s') / 3600:.1f}",
        }
        if not lines:
            lines = ["| " + " | ".join(cells) + " |", "|---" * len(cells) + "|"]
        lines.append("| " + " | ".join(str(c) for c in cells.values()) + " |")
    args.csv.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    args = tyro.cli(Args)
    if args.task is not None:
        run_task(args)
        sys.exit()
    waiting = collect(args) if args.slurm or args.collect else []
    if not args.plot_only and not args.collect:
        done = {run_key(r) for r in read_rows(args.csv)}
        grid = [(e, c, s) for s in args.seeds for e in args.envs for c in args.configs]
        grid = [(e, c, s) for e, c, s in grid if (e, c, s, steps_of(args, e)) not in done]
        if args.slurm:
            submit(args, [run for run in grid if run not in waiting])
            sys.exit()
        with ThreadPoolExecutor(args.jobs) as pool:
            futures = [pool.submit(run_one, args, env_id, config, seed) for env_id, config, seed in grid]
            for future in as_completed(futures):
                if row := future.result():
                    append_new_rows(args.csv, [row])
    record_curves(args, read_rows(args.csv))
    plot(args)
    plot_fig1(args)
    table(args)
