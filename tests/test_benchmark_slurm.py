"""benchmark/run.py --slurm on a real one-node Slurm cluster (Debian's slurmctld, slurmd and munge, started in a
temporary folder): a tiny grid submitted as an array job and collected by the job that depends on it gives the same
rows as the same grid run here, a failed task is listed and submitted again alone, nothing is collected twice."""

import csv
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import load_benchmark
from slurm_cluster import missing, one_node_cluster

REPO = Path(__file__).resolve().parents[1]
TINY_RUNS = (
    "--num-steps 512 --num-minibatches 4 --update-epochs 2 --eval-episodes 1 --num-labels 10 --pretrain-epochs 1"
)


def grid(configs=("env", "pref700"), seeds=("1", "2"), script_flags=TINY_RUNS):
    """A tiny grid of Hopper runs: two configurations, two seeds."""
    return ["--envs", "Hopper-v5", "--configs", *configs, "--seeds", *seeds, "--total-timesteps", "1024",
            f"--script-flags={script_flags}"]  # fmt: skip


# what a seeded CPU run repeats on one install (not its SPS and wall time)
RETURNS = ["final_return_last10", "eval_return_mean", "final_return_50ep", "labels_used", "reward_val_accuracy"]

pytestmark = pytest.mark.skipif(missing() is not None, reason=str(missing()))


def runner(*flags, env=None):
    env = dict(env or os.environ, OMP_NUM_THREADS="1", MUJOCO_GL="egl")
    return subprocess.run(
        [sys.executable, str(REPO / "benchmark" / "run.py"), *flags], env=env, capture_output=True, text=True
    )


def rows(path: Path) -> dict:
    with open(path) as f:
        return {(r["env_id"], r["config"], r["seed"]): r for r in csv.DictReader(f)}


def wait_for_queue_to_empty(env, timeout=600):
    deadline = time.time() + timeout
    while time.time() < deadline:
        queue = subprocess.run(["squeue", "-h"], env=env, capture_output=True, text=True).stdout
        if not queue.strip():
            return
        time.sleep(1)
    raise TimeoutError(f"Slurm jobs still queued after {timeout} s:\n{queue}")


@pytest.mark.slow
def test_slurm_grid_gives_the_local_grids_rows_and_resubmits_a_failed_task_alone(tmp_path):
    local = runner(*grid(), "--jobs", "1", "--csv", str(tmp_path / "local.csv"), "--work", str(tmp_path / "local"))
    assert local.returncode == 0, local.stderr[-3000:]
    on_slurm = ["--csv", str(tmp_path / "slurm.csv"), "--work", str(tmp_path / "slurm")]
    # a run already in the CSV is not submitted: the local grid's row of one run, copied by the runner's own writer
    bench = load_benchmark("run")
    kept = [r for r in bench.read_rows(tmp_path / "local.csv") if (r["config"], r["seed"]) == ("env", "1")]
    assert bench.append_new_rows(tmp_path / "slurm.csv", kept) == 1
    with one_node_cluster(tmp_path / "cluster") as env:
        submitted = runner(*grid(), *on_slurm, "--slurm", "--partition", "debug", "--time", "00:10:00", env=env)
        assert submitted.returncode == 0, submitted.stderr[-3000:]
        assert "submitted 3 runs as array job" in submitted.stdout, submitted.stdout
        wait_for_queue_to_empty(env)
        (grid_folder,) = (tmp_path / "slurm" / "slurm").iterdir()
        script = (grid_folder / "grid.sbatch").read_text()
        assert "#SBATCH --array=0-2" in script and "#SBATCH --partition=debug" in script
        assert "collected 3 new rows" in (grid_folder / "collect.out").read_text()  # by the dependent job
        local_rows, slurm_rows = rows(tmp_path / "local.csv"), rows(tmp_path / "slurm.csv")
        assert sorted(local_rows) == sorted(slurm_rows) and len(slurm_rows) == 4
        for key, row in local_rows.items():  # a seeded CPU run repeats on one install
            assert [slurm_rows[key][k] for k in RETURNS] == [row[k] for k in RETURNS], key
        assert (tmp_path / "slurm.md").exists() and (tmp_path / "slurm.png").exists()  # the table and figure

        again = runner("--collect", *on_slurm, env=env)
        assert "collected 0 new rows" in again.stdout and len(rows(tmp_path / "slurm.csv")) == 4  # nothing twice

        # a task that fails is listed with its log's last lines, and the same command submits it alone
        broken = [*grid(configs=["pref350"], seeds=["1"], script_flags=f"{TINY_RUNS} --num-labels 0"),
                  "--csv", str(tmp_path / "broken.csv"), "--work", str(tmp_path / "broken")]  # fmt: skip
        assert "submitted 1 runs" in runner(*broken, "--slurm", env=env).stdout
        wait_for_queue_to_empty(env)
        listed = runner(*broken[:-4], "--collect", *broken[-4:], env=env)
        assert "FAILED Hopper-v5 pref350 seed=1" in listed.stdout and "--num-labels" in listed.stdout, listed.stdout
        assert "submitted 1 runs" in runner(*broken, "--slurm", env=env).stdout
        wait_for_queue_to_empty(env)
