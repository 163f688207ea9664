"""Optional machinery of the preference-learning scripts, as CleanRL keeps `cleanrl_utils/`: none of it is the
algorithm (the reward trainer's process is only its plumbing). Each module is imported by the script only where its
feature is used, and written so that both scripts (prefppo_continuous.py, prefa2c_atari.py) can share it where the
logic is the same.

- options: the optional features' flags, which each script's `Args` inherits
- preference_db: the labels on disk (SQLite), so that a killed run loses none; `--preferences`, `--resume`
- checkpoint: the run's folder, the checkpoint `--resume` continues from, `--save-model`'s file
- teachers: B-Pref's simulated teachers (`--teacher stoc|mistake|skip|equal|myopic`)
- human_teacher: the labeling page's hooks (`--teacher human`; the page itself is labeling.py)
- render: clips of stored simulator states, a camera that follows the agent (`--capture-video`, the human teacher)
- diverse: the k-center picker (`--query-selection diverse`)
- offline: datasets of recorded steps and anchors (`--offline-dataset`, `--anchor-fraction`, `--save-dataset`)
- targets: the regression target of Sec. 3.3 (`--reward-loss regression`)
- evals: the final policy's evaluation on the standard env (`--eval-episodes`)
- reward_trainer: the Atari reward trainer's own process (`--async-reward`, the default; Sec. 2.1)
"""


def fail(message: str):
    """A one-line error and exit code 1, instead of a traceback from deep inside."""
    raise SystemExit(f"error: {message}")
