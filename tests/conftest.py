import dataclasses
import importlib.util
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

torch.set_num_threads(1)  # each pytest-xdist worker one core (the subprocesses get OMP_NUM_THREADS=1): more collapse

REPO = Path(__file__).resolve().parents[1]


def load_benchmark(name: str):
    """benchmark/<name>.py as a module (benchmark/ is not a package)."""
    spec = importlib.util.spec_from_file_location(f"benchmark_{name}", REPO / "benchmark" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture
def run_script(tmp_path):
    """Runs a script of the repo in a fresh folder with one thread, as a user would; returns the finished process."""

    def run(script, *args, check=True, timeout=600, no_cuda=True):
        """`no_cuda=False` for a script without the training scripts' `--cuda` flag (benchmark/final_reward.py)."""
        env = dict(os.environ, OMP_NUM_THREADS="1", MUJOCO_GL="egl", PYTHONUNBUFFERED="1")
        proc = subprocess.run(
            [sys.executable, str(REPO / script), *(["--no-cuda"] if no_cuda else []), *args],
            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=timeout,
        )  # fmt: skip
        if check:
            assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
        return proc

    return run


def scalars(run_dir: Path) -> dict[str, list[float]]:
    """Every scalar a run logged to TensorBoard, by tag."""
    events = EventAccumulator(str(run_dir))
    events.Reload()
    return {tag: [e.value for e in events.Scalars(tag)] for tag in events.Tags()["scalars"]}


def outside(interval: str, kind: type) -> list:
    """A value just below the interval (as "[0, 1)" of FLAG_RANGES) and, if it has one, just above it."""
    low, high = (float(bound) for bound in interval[1:-1].split(","))
    values = [low if interval[0] == "(" else low - 1]
    if math.isfinite(high):
        values.append(high if interval[-1] == ")" else high + 1)
    return [kind(value) for value in values]


def numeric_kind(dataclass_type, name: str) -> type:
    """int or float: the type of the numeric field `name` of an Args dataclass."""
    field_type = str(next(f.type for f in dataclasses.fields(dataclass_type) if f.name == name))
    return int if re.search(r"\bint\b", field_type) else float


def assert_one_line_error(proc: subprocess.CompletedProcess, message: str):
    """The script failed with a single `error: ...` line naming `message`, and no traceback."""
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and message in lines[0], proc.stderr


def assert_l2_steps(train_round, l2, step: float, rounds: int = 5):
    """Runs `train_round(l2) -> new l2` a few times: every member's L2 must move by 0 or by exactly `step` in units of
    App. A's x1.1, and some member by `step` (a member whose loss ratio is in the band keeps its L2)."""
    steps = []
    for _ in range(rounds):
        new = train_round(l2)
        steps, l2 = steps + ((new / l2).log().abs() / math.log(1.1)).tolist(), new
    assert all(s == pytest.approx(0, abs=1e-4) or s == pytest.approx(step, rel=1e-3) for s in steps), steps
    assert max(steps) == pytest.approx(step, rel=1e-3), steps


def stored_preferences(path, ensemble_size: int = 3):
    """A MuJoCo run's preference database, loaded into D as the script loads it."""
    import sqlite3

    from prefppo_continuous import Preferences
    from prefrl_utils.preference_db import mujoco_preference_store

    with sqlite3.connect(path) as con:
        shape = dict(con.execute("SELECT key, value FROM meta").fetchall())
    store = mujoco_preference_store(str(path), shape["segment_length"], shape["obs_dim"], shape["act_dim"])
    db = Preferences(shape["segment_length"], shape["obs_dim"], shape["act_dim"], ensemble_size)
    store.sync(db)
    return db


def pytest_collection_modifyitems(items):
    """A test that runs a script as a user would (`run_script`, or a labeling run) is marked slow: seconds to minutes
    each. `pytest -m "not slow"` is then the units, in-process, for the edit loop."""
    for item in items:
        if "run_script" in getattr(item, "fixturenames", ()) or item.module.__name__.startswith("test_human_teacher"):
            item.add_marker(pytest.mark.slow)
