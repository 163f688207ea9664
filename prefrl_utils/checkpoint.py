"""The run's folder, and the checkpoint that `--resume` continues a stopped or killed run from: written before every
iteration, with the run's arguments; the labels are safe in the run's preference database already."""

import os
import random
import time

import gymnasium as gym
import numpy as np
import torch

from prefrl_utils import fail


def run_folder(args) -> str:
    """The run's folder `runs/<run_name>`, made (the resumed run's with --resume); its path."""
    run_dir = (args.resume or f"runs/{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}").rstrip("/")
    if not args.resume and os.path.exists(run_dir):  # two runs would mix one preference database and one checkpoint
        fail(
            f"{run_dir} exists: a run of the same --env-id, --exp-name and --seed started in the same second; "
            "give this one another --exp-name"
        )
    os.makedirs(run_dir, exist_ok=True)
    print(f"run folder: {run_dir} (TensorBoard logs, labels, checkpoint; --resume {run_dir} continues it)", flush=True)
    return run_dir


def save_checkpoint(path: str, **state):
    """Written beside the old one, then renamed over it: a run killed while saving keeps its last checkpoint. A value
    with a `state_dict` (a network, an optimizer) is saved as its state."""
    state = {name: value.state_dict() if hasattr(value, "state_dict") else value for name, value in state.items()}
    torch.save(state, f"{path}.tmp")
    os.replace(f"{path}.tmp", path)


def load_checkpoint(args, args_class, continuable=()) -> dict:
    """The checkpoint of the run folder `args.resume`, its arguments as `args_class` with `resume` set, and those
    flags of `continuable` that the command line gives (not at their default): a finished run goes on to a larger
    --total-timesteps."""
    if args.preferences:
        fail("--resume continues a run with its own labels; --preferences starts a new one: give one of them")
    run_dir = args.resume
    path = os.path.join(run_dir, "checkpoint.pt")
    if not os.path.exists(path):
        fail(f"no checkpoint at {path}: --resume takes the folder of a run of this script, runs/<run_name>")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=False)  # a GPU run's, on any machine
        given = {name: getattr(args, name) for name in continuable if getattr(args, name) != getattr(args_class, name)}
        checkpoint["args"] = args_class(**(checkpoint["args"] | {"resume": run_dir} | given))  # another script's fails
    except Exception as e:
        fail(f"{path} cannot be read ({e}); the run's labels are safe in its preferences.sqlite, see --preferences")
    total, done = checkpoint["args"].total_timesteps, checkpoint["global_step"]
    if total < done:
        fail(f"--total-timesteps {total} is less than the {done} steps the run has done")
    return checkpoint


def restore(checkpoint: dict, **state):
    """Loads the saved state into each network and optimizer, and into each tensor's first rows, in place: a tensor of
    one row per label was saved with fewer labels than the database holds now (or, before 2026-12-18, not at all).
    Other values (counters, statistics) are the caller's to rebind."""
    for name, value in state.items():
        if isinstance(value, torch.Tensor):
            saved = checkpoint.get(name, value[:0])
            value[: len(saved)] = saved
        elif hasattr(value, "load_state_dict"):
            value.load_state_dict(checkpoint[name])


def episodes_in_progress(envs, next_raw_obs, next_done) -> dict | None:
    """What --resume needs to go on with the episodes in progress, and with the random numbers of now, so that a
    resumed run is the run it would have been: each env's simulator data (the state, the solver's warm start and what
    is derived from them, such as the body positions Ant's reward reads before it steps), random generator and
    wrappers' counters (the time limit's steps, the oracle's returns, the video's episode ids). None for an env that
    is not MuJoCo's: its run resumes with new episodes."""
    from gymnasium.envs.mujoco import MujocoEnv

    if not all(isinstance(env.unwrapped, MujocoEnv) for env in envs.envs):
        return None
    envs_state = []
    for env in envs.envs:
        counters = [
            {k: v for k, v in vars(w).items() if isinstance(v, bool | int | float | np.generic)} for w in _wrappers(env)
        ]
        np_random = env.unwrapped.np_random.bit_generator.state
        wrappers = _wrapper_names(env)
        envs_state.append(dict(sim_data=env.unwrapped.data, np_random=np_random, counters=counters, wrappers=wrappers))
    rngs = dict(python=random.getstate(), numpy=np.random.get_state(), torch=torch.get_rng_state())
    if next_done.is_cuda:  # the run's GPU's generator (dropout masks, sampled actions)
        rngs["cuda"] = torch.cuda.get_rng_state(next_done.device)
    return dict(envs=envs_state, rngs=rngs, next_raw_obs=next_raw_obs, next_done=next_done.cpu())


def resume_episodes(envs, saved: dict, next_raw_obs, next_done):
    """Sets the envs and the random generators back to `episodes_in_progress`'s state; returns the next observation
    and done flags as they were then (or those given, with new episodes, for envs of another wrapper stack)."""
    import mujoco

    def same_wrappers(env, state) -> bool:
        """The counters are restored wrapper by wrapper, outermost first; a checkpoint from before 2026-12-25 names
        no wrappers, and its stack is matched by length alone."""
        names = _wrapper_names(env)
        return len(state["counters"]) == len(names) and state.get("wrappers", names) == names

    if not all(same_wrappers(env, state) for env, state in zip(envs.envs, saved["envs"], strict=True)):
        print("the checkpoint's envs were wrapped otherwise (another gymnasium?): the run resumes with new episodes")
        return next_raw_obs, next_done
    for env, state in zip(envs.envs, saved["envs"], strict=True):
        mujoco.mj_copyData(env.unwrapped.data, env.unwrapped.model, state["sim_data"])
        env.unwrapped.np_random.bit_generator.state = state["np_random"]
        for wrapper, counters in zip(_wrappers(env), state["counters"], strict=True):
            vars(wrapper).update(counters)
            if isinstance(wrapper, gym.wrappers.RecordVideo):  # the episode ids go on; the episode in progress unfilmed
                wrapper.recording = False
                wrapper.recorded_frames = []
    random.setstate(saved["rngs"]["python"])
    np.random.set_state(saved["rngs"]["numpy"])
    torch.set_rng_state(saved["rngs"]["torch"])
    if next_done.is_cuda and "cuda" in saved["rngs"]:
        torch.cuda.set_rng_state(saved["rngs"]["cuda"], next_done.device)
    return saved["next_raw_obs"], saved["next_done"].to(next_done.device)


def _wrappers(env):
    """The env's wrappers, outermost first."""
    while isinstance(env, gym.Wrapper):
        yield env
        env = env.env


def _wrapper_names(env) -> list[str]:
    """The env's wrappers' class names, outermost first: what a checkpoint's counters are matched by."""
    return [type(w).__name__ for w in _wrappers(env)]


def save_model(run_dir: str, args, agent, obs_rms=None, reward_ensemble=None, **reward_data) -> str:
    """`--save-model`: the final policy with its input statistics (MuJoCo's), and the reward ensemble with
    `reward_data`: its bootstrap counts (which member trained on which pair; the preference database is on disk, next
    to it), and for Atari how many of the database's labels it was fitted to; the file's path."""
    model_path = f"{run_dir}/{args.exp_name}.cleanrl_model"
    model = {"args": vars(args), "agent": agent.state_dict()}
    if obs_rms is not None:  # the RunningMeanStd itself, which normalize_obs reads
        model["obs_rms"] = obs_rms
    if reward_ensemble is not None:
        model.update(reward_ensemble=reward_ensemble.state_dict(), **reward_data)
    torch.save(model, model_path)
    print(f"model saved to {model_path}")
    return model_path
