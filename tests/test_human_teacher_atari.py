"""The human teacher of prefa2c_atari.py: a real run's labeling page in headless Chromium, its clips and the
answers in the database, a run killed with kill -9 in the middle of labeling then resumed, --preferences into a new
oracle run, and the one-line errors. Each run is tiny and real: PongNoFrameskip-v4 in ALE, 2 envs."""

import os
import re
import signal
import socket
import zlib

import imageio.v3 as iio
import numpy as np
import pytest
import torch
from conftest import assert_one_line_error
from test_human_teacher import Run, answer_in_chromium, stored_labels

import labeling
from prefa2c_atari import RewardEnsemble, preference_store

SCRIPT, SEGMENT, FRAMES = "prefa2c_atari.py", 25, 28  # a segment: 25 steps, its stacks rebuilt from 28 frames
# a reward model that learns fast and is cheap to train: a few pairs a minibatch, no dropout, few rounds in RL
TINY = ["--env-id", "PongNoFrameskip-v4", "--num-envs", "2", "--pool-size", "400", "--total-timesteps", "2500",
        "--log-interval", "20", "--reward-batch-size", "2", "--reward-norm-steps", "4", "--reward-dropout", "0",
        "--reward-learning-rate", "1e-3", "--reward-pairs-per-step", "0.01"]  # fmt: skip
# 3 labels before RL starts, from 15 random-policy rollouts of 2 x 5 steps (2 x 25 steps x 3 labels); then 3 more
# during the 235 RL rollouts, the first after 6 of them (the schedule counts frames, 4 a step)
TINY_HUMAN = [*TINY, "--teacher", "human", "--label-port", "0", "--num-labels", "6", "--initial-labels", "3",
              "--label-schedule-horizon", "50", "--pretrain-epochs", "30", "--save-model"]  # fmt: skip


def frames_of(row) -> np.ndarray:
    """The uint8 frames (2, 28, 84, 84) of a stored label."""
    return np.frombuffer(zlib.decompress(row[3]), np.uint8).reshape(2, FRAMES, 84, 84)


def test_chromium_plays_the_clips_at_game_speed_and_answers_reach_the_database_and_the_reward_model(tmp_path):
    run = Run(tmp_path, *TINY_HUMAN, script=SCRIPT)
    clips = {}  # per query, in the order asked: both sides' clips, as the page got them

    def fetch_clips(query_id):
        pair = [run.request(f"/clip/{query_id}/{side}") for side in (0, 1)]
        assert [status for status, _ in pair] == [200, 200]
        assert all(clip[:4] == b"\x1a\x45\xdf\xa3" for _, clip in pair)  # WebM (EBML) files
        clips[query_id] = [clip for _, clip in pair]

    # clicks and keys: left, right, can't tell, equal; can't tell is dropped, and a fourth query replaces it
    answers = [("click", "#btn-left"), ("key", "ArrowRight"), ("key", "4"), ("click", "#btn-equal")]
    status = answer_in_chromium(run, answers, fetch_clips)
    assert status["labels"] >= 2 and status["wanted"] == 3  # the page's progress line has the schedule's numbers
    assert status["page"]["guide"] == labeling.GUIDES["Pong"]  # the paper's guide for the game (App. B)
    assert "1.7 s" in status["page"]["howto"]  # 25 steps at 15 fps (App. A.2)
    del clips[list(clips)[2]]
    output = run.finish()
    assert "waiting for the initial labels before RL starts: 0/3" in output
    assert "global_step=2500, SPS=" in output  # RL ran to the end while the later queries waited, unanswered

    (run_dir,) = (tmp_path / "runs").iterdir()
    labels = stored_labels(run_dir)
    assert [(teacher, mu) for _, teacher, mu, _, _ in labels] == [("human", 1.0), ("human", 0.0), ("human", 0.5)]
    assert all(len(actions) == 2 * SEGMENT for *_, actions in labels)
    for row, pair in zip(labels, clips.values(), strict=True):
        frames = frames_of(row)
        for side, clip in enumerate(pair):
            meta = iio.immeta(clip, extension=".webm")
            assert meta["codec"] == "vp9" and meta["fps"] == 15.0  # Atari's 60 Hz over 4 skipped frames
            video = iio.imread(clip, extension=".webm")
            assert video.shape == (SEGMENT, 336, 336, 3)  # one frame a step, 4x nearest-neighbour
            # the clip shows the stored segment, each step's newest frame, and not the other side's
            shown = video.reshape(SEGMENT, 84, 4, 84, 4, 3).mean((2, 4, 5))
            errors = [np.abs(shown - frames[s, 3:]).mean() for s in (side, 1 - side)]
            assert errors[0] < 3 and errors[0] < errors[1], errors

    # the saved reward ensemble learnt from these answers: every member agrees with each decided answer in its
    # bootstrap resample (a member does not train on the pairs it holds out for validation)
    model = torch.load(next(run_dir.glob("*.cleanrl_model")), weights_only=False)
    ensemble = RewardEnsemble(3, 0.0)
    ensemble.load_state_dict(model["reward_ensemble"])
    ensemble.eval()
    with torch.no_grad():
        returns = ensemble.segment_returns(torch.from_numpy(np.stack([frames_of(row) for row in labels])))
    mu = torch.tensor([row[2] for row in labels])
    agrees = (returns[..., 0] > returns[..., 1]).float() == mu
    trained_on = (model["bootstrap_counts"].T > 0) & (mu != 0.5)
    assert trained_on.sum() >= 2 and agrees[trained_on].all(), (returns, mu, model["bootstrap_counts"])


def kill_9(run: Run) -> None:
    os.kill(run.proc.pid, signal.SIGKILL)
    run.proc.wait()


def test_kill_9_while_labeling_then_resume_keeps_every_label_and_continues(tmp_path):
    # killed while RL waits for the initial labels: nothing is learnt yet, the resumed run collects its random
    # rollouts again and asks only the initial label still missing
    # no assertion reads the reward model: one epoch of pre-training, not 30, in each of the runs that pre-train
    run = Run(tmp_path, *TINY_HUMAN, "--checkpoint-interval", "0", "--pretrain-epochs", "1", script=SCRIPT)
    for answer in ["left", "right"]:
        assert run.answer(run.next_query(), answer)[0] == 200
    kill_9(run)
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert [mu for _, _, mu, _, _ in stored_labels(run_dir)] == [1.0, 0.0]

    resumed = Run(tmp_path, "--resume", f"runs/{run_dir.name}", script=SCRIPT)
    assert "at global_step=0 with 2 labels, the random-policy phase again" in resumed.wait_for("resumed ")
    assert resumed.answer(resumed.next_query(), "equal")[0] == 200  # the third initial label: RL starts
    assert resumed.answer(resumed.next_query(), "left")[0] == 200  # the fourth, asked in RL
    resumed.next_query()  # the fifth is asked (after 42 RL rollouts): killed before it is answered
    kill_9(resumed)
    kept = stored_labels(run_dir)
    assert [mu for _, _, mu, _, _ in kept] == [1.0, 0.0, 0.5, 1.0]
    # the resumed run's random-policy phase drew new random numbers: it did not ask an answered pair again
    assert not any(np.array_equal(frames_of(kept[2]), frames_of(row)) for row in kept[:2])

    # resumed in RL, from the checkpoint of the last iteration (--checkpoint-interval 0): the one of the rollout that
    # asked the fifth label or a later one, whose schedule wants it; the run asks again once its segment pool, which
    # starts empty, holds a segment
    again = Run(tmp_path, "--resume", f"runs/{run_dir.name}", script=SCRIPT)
    resumed_at = int(re.search(r"at global_step=(\d+) with 4 labels", again.wait_for("resumed ")).group(1))
    assert resumed_at >= 540  # 15 random rollouts, then the fifth label is due at RL rollout 40 (1,600 frames)
    assert again.answer(again.next_query(), "right")[0] == 200
    output = again.finish()
    assert "random-policy phase" not in output and "global_step=2500, SPS=" in output  # it ran to the end
    kept = stored_labels(run_dir)
    assert [mu for _, _, mu, _, _ in kept] == [1.0, 0.0, 0.5, 1.0, 0.0]
    assert len(list((tmp_path / "runs").iterdir())) == 1  # the same run, continued in its own folder

    # --preferences: a new oracle run starts from these labels, adds its own to its own database; killed in RL and
    # resumed, it neither copies them again nor asks a label twice
    flags = [*TINY, "--num-labels", "8", "--initial-labels", "6", "--pretrain-epochs", "2", "--exp-name", "reuse",
             "--checkpoint-interval", "0"]  # fmt: skip
    new_run = Run(tmp_path, *flags, "--preferences", str(run_dir / "preferences.sqlite"), script=SCRIPT, page=False)
    new_run.wait_for("global_step=400, SPS=")  # in RL, after 30 random rollouts
    kill_9(new_run)
    (new_dir,) = (tmp_path / "runs").glob("*reuse*")
    resumed = Run(tmp_path, "--resume", str(new_dir), script=SCRIPT, page=False)
    assert "with 6 labels" in resumed.wait_for("resumed ")
    assert "global_step=2500, SPS=" in resumed.finish()
    new_labels = stored_labels(new_dir)
    assert [row[1:] for row in new_labels[:5]] == [row[1:] for row in kept]
    assert len(new_labels) == 8 and {row[1] for row in new_labels[5:]} == {"oracle"}


@pytest.mark.parametrize(
    "problem",
    ["not a database", "other game", "other segment length", "corrupt label", "resume and preferences",
     "no checkpoint", "another script's run", "port in use"],
)  # fmt: skip
def test_bad_label_files_resume_and_port_give_one_line_errors(run_script, tmp_path, problem):
    bad = tmp_path / "bad.sqlite"
    busy = socket.create_server(("127.0.0.1", 0))
    args = ["--preferences", str(bad)]
    if problem == "not a database":
        bad.write_bytes(b"these are not labels" * 100)
        message = "is not a preference database"
    elif problem in ["other game", "other segment length"]:
        game, length = ("breakout", SEGMENT) if problem == "other game" else ("pong", 50)
        preference_store(str(bad), length, game)
        message = "holds segments of"
    elif problem == "corrupt label":
        store = preference_store(str(bad), SEGMENT, "pong")
        frames, actions, true_returns = np.zeros((1, 2, 27, 84, 84)), np.zeros((1, 2, SEGMENT)), np.zeros((1, 2))
        store.persist("human", [1.0], obs=frames, actions=actions, true_returns=true_returns)
        message = "holds damaged labels: label 1 of"  # one frame short
    elif problem == "resume and preferences":
        args, message = ["--resume", "runs/x", "--preferences", str(bad)], "give one of them"
    elif problem == "no checkpoint":
        args, message = ["--resume", str(tmp_path / "nowhere")], "no checkpoint at"
    elif problem == "another script's run":
        (tmp_path / "other").mkdir()
        torch.save({"args": {"env_id": "Hopper-v5", "fixed_horizon": True}}, tmp_path / "other" / "checkpoint.pt")
        args, message = ["--resume", str(tmp_path / "other")], "cannot be read"
    else:
        args, message = ["--teacher", "human", "--label-port", str(busy.getsockname()[1])], "cannot listen on"
    proc = run_script(SCRIPT, *TINY, "--num-labels", "8", *args, check=False, timeout=120)
    assert_one_line_error(proc, message)
    busy.close()
