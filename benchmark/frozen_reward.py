"""Diagnostic behind the README's "PPO on a frozen r̂": is PrefPPO's gap to PPO in learning the reward online, or in
the reward itself? Runs prefppo_continuous.py unchanged except that from the first RL step on, PPO is paid the reward
of a finished run's reward ensemble, loaded from its checkpoint and fixed, normalisation included. The teacher is still
asked and the live ensemble still trained, so the run costs what a PrefPPO run costs; only what PPO is paid differs.

    python benchmark/frozen_reward.py --checkpoint benchmark/work/Hopper-v5__pref1400__1/runs/*/checkpoint.pt \\
        --env-id Hopper-v5 --seed 1 --exp-name frozen
"""

import runpy
import sys
import tempfile
from pathlib import Path

import torch

SCRIPT = Path(__file__).resolve().parents[1] / "prefppo_continuous.py"
RELABEL = "rewards = learned_rewards(reward_ensemble, db, raw_obs, executed_actions)  # the rollout, relabelled\n"

if __name__ == "__main__":
    args = sys.argv[1:]
    where = args.index("--checkpoint") if "--checkpoint" in args else len(args)
    checkpoint_path, args = args[where + 1 : where + 2], args[:where] + args[where + 2 :]
    if not checkpoint_path or not Path(checkpoint_path[0]).is_file():
        sys.exit("usage: python benchmark/frozen_reward.py --checkpoint runs/<run>/checkpoint.pt [prefppo arguments]")
    checkpoint = torch.load(checkpoint_path[0], weights_only=False, map_location="cpu")
    source = SCRIPT.read_text()
    if source.count(RELABEL) != 1:
        sys.exit(f"{SCRIPT.name} no longer relabels the rollout in one line; update RELABEL in {__file__}")
    indent = source[: source.index(RELABEL)].rsplit("\n", 1)[1]
    frozen_line = "rewards = frozen_reward(RewardEnsemble, raw_obs, executed_actions)  # the diagnostic\n"
    source = source.replace(RELABEL, RELABEL + indent + frozen_line)
    frozen = {}

    def frozen_reward(reward_ensemble_class, obs, actions):
        if not frozen:
            size = checkpoint["args"]["ensemble_size"]
            with torch.random.fork_rng():  # its throwaway initial weights must not shift the run's random stream
                model = reward_ensemble_class(obs.shape[-1], actions.shape[-1], size, 0.0)
            model.load_state_dict(checkpoint["reward_ensemble"])
            frozen["model"] = model.to(obs.device).eval()
        return frozen["model"](obs.float(), actions.float())

    with tempfile.TemporaryDirectory() as folder:
        patched = Path(folder) / SCRIPT.name
        patched.write_text(source)
        sys.argv = [str(SCRIPT), *args]
        sys.path.insert(0, str(SCRIPT.parent))  # the helpers it imports lazily (labeling.py)
        runpy.run_path(str(patched), init_globals={"frozen_reward": frozen_reward}, run_name="__main__")
