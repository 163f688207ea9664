"""The reward trainer's process of prefa2c_atari.py (`--async-reward`, the default; Sec. 2.1: reward fitting runs
asynchronously with RL): the process, the file its versions come in, and its end with the A2C process. What it fits,
and how, is the script's (`reward_fitter`, `pretrain_reward`, `RewardFitter`)."""

import multiprocessing
import os
import time

import torch

from prefrl_utils import fail
from prefrl_utils.checkpoint import save_checkpoint


def orphaned() -> bool:
    """In the reward trainer's process: whether the A2C process that started it is gone (killed, so that it could not
    end its daemon children), in which case the trainer ends too."""
    parent = multiprocessing.parent_process()  # None in the A2C process
    return parent is not None and not parent.is_alive()


def fit_reward_in_background(make_fitter, pretrain, args, db_path, fitter_state, published_path, pretrain_threads):
    """The trainer's process. `make_fitter(args, db_path, device)` reads the labels that the A2C process commits to
    the preference database; it pre-trains on the initial ones (`pretrain`) if `fitter_state` is None, then fits
    without pause on one thread, publishing a version of the ensemble at once and after every
    --reward-publish-every minibatches. It ends when the A2C process does."""
    torch.manual_seed(args.seed + 1)  # a stream of its own: the bootstrap counts and the minibatch order
    device = torch.device("cuda" if torch.cuda.is_available() and args.cuda else "cpu")
    fitter = make_fitter(args, db_path, device)
    if fitter_state is None:
        # RL waits for the pre-training: it may have every core, whatever OMP_NUM_THREADS says (set to 1 for RL)
        torch.set_num_threads(pretrain_threads)
        pretrain(fitter, args.pretrain_epochs)
    else:
        fitter.load_state_dict(fitter_state)
    torch.set_num_threads(1)
    while not orphaned():
        save_checkpoint(published_path, **fitter.publish())
        fitter.D.sync()
        for _ in range(args.reward_publish_every):
            if not fitter.train_minibatch():
                time.sleep(1.0)  # D is empty: a skipping teacher has dropped every query so far


class RewardTrainerProcess:
    """The reward trainer's process as A2C sees it: `fit_reward_in_background` in a fresh interpreter (spawn: no copy
    of this process's memory). Its versions come in a file that is replaced whole, so that a trainer killed while it
    writes cannot leave A2C half a message (a multiprocessing queue can: its reader then blocks for good)."""

    def __init__(self, make_fitter, pretrain, args, db_path, fitter_state):
        published_path = os.path.join(os.path.dirname(db_path), "reward_fitter.pt")  # in the run's folder
        if os.path.exists(published_path):
            os.remove(published_path)  # a version of the run before --resume, older than its checkpoint's
        self.published_path, self.version, self.mtime = published_path, 0, None
        threads = len(os.sched_getaffinity(0))
        trainer_args = (make_fitter, pretrain, args, db_path, fitter_state, published_path, threads)
        self.process = multiprocessing.get_context("spawn").Process(
            target=fit_reward_in_background, args=trainer_args, daemon=True
        )
        self.process.start()

    def latest(self, wait: bool, death_message: str):
        """The newest version published since the last call, or None; with `wait`, waits for one. A dead trainer
        ends the run with `death_message`."""
        while True:
            mtime = os.stat(self.published_path).st_mtime_ns if os.path.exists(self.published_path) else None
            if mtime != self.mtime:  # replaced since the last look
                self.mtime = mtime
                update = torch.load(self.published_path, weights_only=False)  # about 2 MB: milliseconds
                if update["version"] > self.version:
                    self.version = update["version"]
                    return update
            if not self.process.is_alive():
                pid, code = self.process.pid, self.process.exitcode
                fail(f"the reward trainer (process {pid}) died, exit code {code}; {death_message}")
            if not wait:
                return None
            time.sleep(0.5)
