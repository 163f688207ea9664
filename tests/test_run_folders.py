"""Both scripts: a run never writes into another run's folder (its preference database and checkpoint)."""

import time

import pytest
from conftest import assert_one_line_error


@pytest.mark.parametrize(
    "script, run_prefix, flags",
    [
        ("prefppo_continuous.py", "Hopper-v5__prefppo_continuous__1", ["--total-timesteps", "4096"]),
        ("prefa2c_atari.py", "PongNoFrameskip-v4__prefa2c_atari__1", ["--total-timesteps", "400"]),
    ],
)
def test_a_run_never_shares_another_runs_folder(run_script, tmp_path, script, run_prefix, flags):
    # a run of the same env, --exp-name and --seed that started in the same second owns runs/<name> already
    now = int(time.time())
    for second in range(now, now + 120):
        (tmp_path / f"runs/{run_prefix}__{second}").mkdir(parents=True)
    proc = run_script(script, "--reward-source", "env", *flags, check=False, timeout=120)
    assert_one_line_error(proc, "another --exp-name")
    assert not any((tmp_path / "runs").glob("*/*"))  # nothing written into the other run's folder
