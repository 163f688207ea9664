"""RL's pace, side by side: runs two training commands at once (one thread each), stops both after --seconds, and
prints each one's agent steps per second over its RL progress lines only, the random-policy phase and the reward
model's pre-training left out (the scripts' own SPS counts from the run's start). The SPS target of issue 22 is the
ratio of the second to the first on an otherwise idle machine.

    python benchmark/rl_pace.py --seconds 240 \\
        --first "prefppo_continuous.py --env-id Hopper-v5 --reward-source env --total-timesteps 1000000" \\
        --second "prefppo_continuous.py --env-id Hopper-v5 --num-labels 1400 --total-timesteps 1000000"
"""

import dataclasses
import math
import os
import re
import shlex
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import tyro

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from prefrl_utils import fail  # noqa: E402
from prefrl_utils.checks import check_ranges  # noqa: E402

PROGRESS = re.compile(r"^global_step=(\d+), SPS=")


def timed_progress(command: str, seconds: float, paced: list):
    """Runs `command` (a script of the repo and its flags) in a folder of its own for `seconds`; appends to `paced`
    (time, step) for each RL progress line."""
    env = dict(os.environ, OMP_NUM_THREADS="1", MUJOCO_GL="egl", PYTHONUNBUFFERED="1")
    script, *flags = shlex.split(command)
    with tempfile.TemporaryDirectory() as folder:
        proc = subprocess.Popen(
            [sys.executable, str(REPO / script), "--no-cuda", *flags],
            cwd=folder,
            env=env,
            stdout=subprocess.PIPE,
            text=True,
        )
        stop = threading.Timer(seconds, proc.kill)
        stop.start()
        for line in proc.stdout:
            match = PROGRESS.match(line)
            if match:  # the random-policy phase's lines do not match: they name the phase before SPS
                paced.append((time.time(), int(match.group(1))))
        proc.wait()
        stop.cancel()  # a run that ended by itself: the timer would keep the process alive for `seconds`


def rl_pace(paced: list, skip: float) -> float:
    """Agent steps per second over the RL progress lines `paced` ((time, step) each), those of the first `skip` seconds
    after the first line left out; NaN where fewer than two lines remain."""
    kept = [(t, step) for t, step in paced if t >= paced[0][0] + skip] if paced else []
    if len(kept) < 2:
        return float("nan")
    (t0, step0), (t1, step1) = kept[0], kept[-1]
    return (step1 - step0) / (t1 - t0)


@dataclasses.dataclass
class Args:
    first: str
    """the baseline's command: a script of the repo and its flags"""
    second: str
    """the command compared with it"""
    seconds: float = 240.0
    """how long both run, in seconds"""
    skip: float = 20.0
    """seconds of RL left out at its start (warm-up)"""


if __name__ == "__main__":
    options = tyro.cli(Args, description=__doc__.split("\n\n")[0])
    check_ranges(options, {"seconds": "(0, inf)", "skip": "[0, inf)"})
    if options.skip >= options.seconds:
        fail(f"--skip {options.skip} must be less than --seconds {options.seconds}")
    for name in ("first", "second"):
        script = shlex.split(getattr(options, name))[:1]
        if not script or not (REPO / script[0]).is_file():
            fail(f"--{name} must start with a script of the repo, such as prefppo_continuous.py")
    paced = {"first": [], "second": []}
    threads = []
    for name, lines in paced.items():
        threads.append(threading.Thread(target=timed_progress, args=(getattr(options, name), options.seconds, lines)))
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    pace = {name: rl_pace(lines, options.skip) for name, lines in paced.items()}
    for name, command in (("first", options.first), ("second", options.second)):
        if math.isnan(pace[name]):
            sys.exit(f"error: --{name} printed too few RL progress lines in {options.seconds} s; give more --seconds")
        print(f"{name}: {pace[name]:.0f} agent steps/s, its first {options.skip:.0f} s of RL left out ({command})")
    print(f"ratio, second to first: {pace['second'] / pace['first']:.2f}")
