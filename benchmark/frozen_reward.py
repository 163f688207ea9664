"""Diagnostic behind NOTEBOOK.md's frozen-r̂ runs: is PrefPPO's gap to PPO in learning the reward online, in the
reward itself, or in the rest of the run? Runs prefppo_continuous.py unchanged except that from the first RL step on,
PPO is paid the reward of a finished run's reward ensemble, loaded from its checkpoint and fixed, normalisation
included (with `--renormalize`, centred and scaled on each rollout instead, as the live r̂ is on a task that never
ends, such as Swimmer); or, with `--oracle`, the oracle's own per-step reward, the best any r̂ could do in this run
(with `--renormalize`, standardised on each rollout: what the live r̂'s normalisation does to a perfect reward;
with `--recenter`, only centred on each rollout).
The teacher is still asked and the live ensemble still trained, so the run costs what a PrefPPO run costs; only what
PPO is paid differs. With `--random-phase-only`, nothing of preference learning is left but the random-policy phase
before RL: no teacher, no reward model, and PPO paid the env's own reward, as `--reward-source env` pays it.

    python benchmark/frozen_reward.py --checkpoint benchmark/work/Hopper-v5__pref1400__1/runs/*/checkpoint.pt \\
        --seed 1 --exp-name frozen
    python benchmark/frozen_reward.py --oracle --env-id Hopper-v5 --seed 1 --exp-name oracle-paid
    python benchmark/frozen_reward.py --random-phase-only --env-id Hopper-v5 --seed 1 --exp-name randphase
"""

import argparse
import runpy
import sys
import tempfile
from pathlib import Path

import gymnasium as gym
import torch

SCRIPT = Path(__file__).resolve().parents[1] / "prefppo_continuous.py"
RELABEL = "r_hat = learned_rewards(reward_ensemble, D, raw_obs, executed_actions)\n"
# what --random-phase-only takes out: ASK, the teacher, and with it every label and reward-model update; and in ENVS
# the `learn_reward` that makes the env pay the oracle's reward instead of its own
ASK = "candidates = from_pool.sample_pairs(num_new * args.candidate_multiplier)"
ENVS = "make_env(args.env_id, i, args.capture_video, run_name, args.fixed_horizon, learn_reward)"

if __name__ == "__main__":
    parser = argparse.ArgumentParser(add_help=False, usage=argparse.SUPPRESS)  # errors in one line; --help is prefppo's
    paid = parser.add_mutually_exclusive_group(required=True)
    paid.add_argument("--checkpoint", type=Path, help="a finished run's runs/<run>/checkpoint.pt")
    paid.add_argument("--oracle", action="store_true", help="pay PPO the oracle's reward, which the teacher judges by")
    paid.add_argument(
        "--random-phase-only", action="store_true", help="no teacher, no reward model: PPO on the env's own reward"
    )
    parser.add_argument(
        "--renormalize",
        action="store_true",
        help="refit r̂'s normalisation (--checkpoint) or standardise the oracle's reward (--oracle) on every rollout",
    )
    parser.add_argument(
        "--recenter", action="store_true", help="with --oracle: centre its reward on every rollout, not scale it"
    )
    parser.add_argument("--env-id", help="the task; with --checkpoint, the checkpoint's run's (the default)")
    parser.add_argument("--fixed-horizon", help="True or False; with --checkpoint, the default is its run's")
    options, args = parser.parse_known_args()  # the rest goes to prefppo_continuous.py
    if options.checkpoint and not options.checkpoint.is_file():
        parser.error(f"--checkpoint {options.checkpoint}: no such file; give a run's runs/<run>/checkpoint.pt")
    if options.recenter and not options.oracle or options.recenter and options.renormalize:
        parser.error("--recenter goes with --oracle alone: give it without --renormalize, which also scales")
    source = SCRIPT.read_text()
    for name, line in {"RELABEL": RELABEL, "ASK": ASK, "ENVS": ENVS}.items():
        if source.count(line) != 1:
            sys.exit(f"{SCRIPT.name} no longer has this line once: {line.strip()!r}; update {name} in {__file__}")
    indent = source[: source.index(RELABEL)].rsplit("\n", 1)[1]
    if options.random_phase_only:
        source = source.replace(ASK, "return 0  # the diagnostic: no teacher, no query asked")
        # the standard env's ends and its own reward, not the oracle's (which a fixed horizon, Ant's default, pays)
        source = source.replace(ENVS, ENVS.replace("args.fixed_horizon, learn_reward)", "False, False)"))
    paid_line = "frozen_reward(raw_obs, executed_actions)" if options.checkpoint else "rewards.clone()"
    if options.oracle and options.renormalize:  # what the live r̂ gets on a task that never ends, of a perfect reward
        paid_line = "(rewards - rewards.mean()) / rewards.std()"
    if options.oracle and options.recenter:  # the live r̂'s centring alone, its scale left to NormalizeReward's
        paid_line = "rewards - rewards.mean()"
    source = source.replace(RELABEL, RELABEL + indent + f"r_hat = {paid_line}  # the diagnostic\n")

    frozen_reward = None
    sys.path.insert(0, str(SCRIPT.parent))  # the script's package of optional machinery, prefrl_utils
    if options.checkpoint:
        from final_reward import saved_reward_ensemble

        # built before the run seeds its generators: its throwaway initial weights leave the run's random stream as is
        checkpoint = torch.load(options.checkpoint, weights_only=False, map_location="cpu")
        run = checkpoint["args"]
        if options.env_id not in (None, run["env_id"]):
            parser.error(f"--env-id {options.env_id}: {options.checkpoint}'s reward is {run['env_id']}'s; leave it out")
        options.env_id = run["env_id"]
        if options.fixed_horizon is None and "fixed_horizon" in run:  # the episodes r̂ was learned in (Ant's)
            options.fixed_horizon = str(run["fixed_horizon"])
        probe = gym.make(run["env_id"])
        obs_dim, act_dim = probe.observation_space.shape[0], probe.action_space.shape[0]
        frozen = saved_reward_ensemble(checkpoint, obs_dim, act_dim)

        def frozen_reward(obs, actions):
            if options.renormalize:  # centred and scaled on each rollout, as the live r̂ is on a task that never ends
                return frozen.to(obs.device).fit_normalization(obs, actions, center=True)
            return frozen.to(obs.device)(obs, actions)

    for flag, value in {"--env-id": options.env_id, "--fixed-horizon": options.fixed_horizon}.items():
        args += [flag, value] if value is not None else []
    with tempfile.TemporaryDirectory() as folder:
        patched = Path(folder) / SCRIPT.name
        patched.write_text(source)
        sys.argv = [str(SCRIPT), *args]
        runpy.run_path(str(patched), init_globals={"frozen_reward": frozen_reward}, run_name="__main__")
