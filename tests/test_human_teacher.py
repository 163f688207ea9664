"""The human teacher: a real run's labeling page in headless Chromium, bad requests, and a run killed with kill -9
in the middle of labeling, then resumed. Each run is tiny and real: HalfCheetah-v5, MuJoCo rendering with EGL."""

import json
import os
import re
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import imageio.v3 as iio
import numpy as np
import pytest
import torch
from conftest import REPO, assert_one_line_error, stored_preferences

import labeling
from prefppo_continuous import RewardEnsemble, make_env
from prefrl_utils import human_teacher
from prefrl_utils.preference_db import PreferenceDB, mujoco_preference_store
from prefrl_utils.render import SegmentRenderer

# 16 labels: 4 before RL starts, from two random-policy rollouts of 128 steps (2 x 30 steps x 4 segments); then RL.
TINY_HUMAN = ["--env-id", "HalfCheetah-v5", "--teacher", "human", "--label-port", "0", "--num-labels", "16",
              "--num-steps", "128", "--num-minibatches", "2", "--update-epochs", "1", "--total-timesteps", "768",
              "--pretrain-epochs", "100", "--eval-episodes", "0", "--save-model"]  # fmt: skip
OBS_DIM, ACT_DIM, SEGMENT = 17, 6, 30


class Run:
    """A script running in the background; its output is collected by a thread so that it never blocks. With
    `page`, it has a labeling page, whose address it waits for."""

    def __init__(self, cwd: Path, *args: str, script: str = "prefppo_continuous.py", page: bool = True):
        env = dict(os.environ, OMP_NUM_THREADS="1", MUJOCO_GL="egl", PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(
            [sys.executable, str(REPO / script), "--no-cuda", *args], cwd=cwd, env=env,
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        self.lines: list[str] = []
        threading.Thread(target=lambda: self.lines.extend(self.proc.stdout), daemon=True).start()
        self.url = re.search(r"label at (http://\S+)", self.wait_for("label at ")).group(1) if page else None

    @property
    def output(self) -> str:
        return "".join(self.lines)

    def wait_for(self, text: str, timeout: float = 180) -> str:
        deadline = time.time() + timeout
        while time.time() < deadline:
            line = next((line for line in self.lines if text in line), None)
            if line is not None:
                return line
            assert self.proc.poll() is None or text in self.output, self.output[-3000:]
            time.sleep(0.2)
        raise AssertionError(f"no {text!r} within {timeout} s:\n{self.output[-3000:]}")

    def finish(self, timeout: float = 300) -> str:
        assert self.proc.wait(timeout) == 0, self.output[-3000:]
        time.sleep(0.2)
        return self.output

    def request(self, path: str, body: bytes | None = None, content_type="application/json"):
        """(status, parsed JSON or raw bytes)."""
        headers = {"Content-Type": content_type} if body is not None else {}
        try:
            with urllib.request.urlopen(urllib.request.Request(self.url + path, body, headers), timeout=30) as reply:
                status, data = reply.status, reply.read()
        except urllib.error.HTTPError as e:
            status, data = e.code, e.read()
        try:
            return status, json.loads(data)
        except ValueError:
            return status, data

    def answer(self, query_id: str, answer: str):
        return self.request("/api/answer", json.dumps({"id": query_id, "answer": answer}).encode())

    def next_query(self, timeout: float = 180) -> str:
        """The id of the oldest query whose clips are ready."""
        deadline = time.time() + timeout
        while time.time() < deadline:
            status, query = self.request("/api/query")
            assert status == 200
            if query["id"]:
                return query["id"]
            time.sleep(0.3)
        raise AssertionError("no query became ready")


def stored_labels(run_dir: Path) -> list[tuple]:
    with sqlite3.connect(run_dir / "preferences.sqlite") as con:
        return con.execute("SELECT id, teacher, mu, obs, actions FROM labels ORDER BY id").fetchall()


def answer_in_chromium(run: Run, answers: list[tuple[str, str]], on_query=None) -> dict:
    """Answers the run's queries on its page in headless Chromium, each once both its clips play, by ("click",
    selector) or ("key", key); `on_query(query_id)` sees each query first. Returns the page's /api/status after."""
    from playwright.sync_api import sync_playwright

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    assert chromium, "the browser test needs Debian's chromium package: apt-get install chromium"
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
        page = browser.new_page()
        page.goto(run.url)
        previous = None
        for kind, what in answers:
            page.wait_for_function(
                """previous => current && current !== previous && ["left", "right"].every(side => {
                       const video = document.getElementById(side);
                       return !video.paused && video.readyState >= 2 && video.currentTime > 0 && video.videoWidth > 0;
                   })""",
                arg=previous, timeout=180_000,
            )  # fmt: skip
            previous = page.evaluate("current")
            if on_query:
                on_query(previous)
            with page.expect_response(lambda response: response.url.endswith("/api/answer")) as reply:
                page.click(what) if kind == "click" else page.keyboard.press(what)
            assert reply.value.ok
        status = page.evaluate("fetch('/api/status').then(r => r.json())")
        page.wait_for_function("document.getElementById('status').textContent.includes('budget')")
        status["page"] = {part: page.inner_text(f"#{part}") for part in ("guide", "howto", "status")}  # as shown
        browser.close()
    return status


def test_chromium_shows_two_playing_clips_and_answers_reach_the_reward_model(tmp_path):
    run = Run(tmp_path, *TINY_HUMAN)
    # clicks and keys: left, right, can't tell, equal, left; can't tell is dropped, so 4 labels are saved
    answers = [("click", "#btn-left"), ("key", "ArrowRight"), ("key", "4"), ("click", "#btn-equal"), ("key", "1")]
    clips = []

    def fetch_clips(query_id):
        clips.extend(run.request(f"/clip/{query_id}/{side}")[1] for side in (0, 1))

    status = answer_in_chromium(run, answers, fetch_clips)
    assert status["labels"] >= 3 and status["wanted"] >= 4  # the page's progress line has the schedule's numbers
    assert status["budget"] == 16 and "of the budget's 16" in status["page"]["status"]
    # the paper's guide for the task above the clips (App. B), and clips of 1.5 s (App. A.1): HalfCheetah's 30 steps
    # at 20 frames a second, one frame a step
    assert status["page"]["guide"] == labeling.GUIDES["HalfCheetah"]
    assert "Judge only what you see" in status["page"]["howto"] and "1.5 s" in status["page"]["howto"]
    for clip in clips:
        assert iio.immeta(clip, extension=".webm")["fps"] == 20.0
        assert iio.imread(clip, extension=".webm").shape[0] == SEGMENT
    output = run.finish()
    assert "waiting for the initial labels before RL starts: 0/4" in output

    (run_dir,) = (tmp_path / "runs").iterdir()
    labels = stored_labels(run_dir)
    assert [(teacher, mu) for _, teacher, mu, _, _ in labels] == [("human", 1.0), ("human", 0.0), ("human", 0.5),
                                                                   ("human", 1.0)]  # fmt: skip
    # the reward ensemble the run saved was trained on these answers: every member agrees with each decided answer
    # in its bootstrap resample (a member does not train on the pairs it holds out for validation)
    db = stored_preferences(run_dir / "preferences.sqlite")
    ensemble = RewardEnsemble(OBS_DIM, ACT_DIM, 3, 0.0)
    model = torch.load(next(run_dir.glob("*.cleanrl_model")), weights_only=False)
    ensemble.load_state_dict(model["reward_ensemble"])
    ensemble.eval()
    with torch.no_grad():
        returns = ensemble.segment_returns(db.obs, db.actions)  # (members, pairs, 2)
    agrees = (returns[..., 0] > returns[..., 1]).float() == db.mu
    trained_on = (model["bootstrap_counts"].T > 0) & (db.mu != 0.5)
    assert trained_on.sum() >= 3 and agrees[trained_on].all(), (returns, db.mu, model["bootstrap_counts"])


def test_bad_requests_get_4xx_and_change_nothing(tmp_path):
    run = Run(tmp_path, *TINY_HUMAN)
    query_id = run.next_query()
    (run_dir,) = (tmp_path / "runs").iterdir()
    before = stored_labels(run_dir)
    assert before == []
    bad = [
        (run.request("/api/answer", b"{not json"), 400),
        (run.request("/api/answer", b'["left"]'), 400),
        (run.request("/api/answer", json.dumps({"id": query_id}).encode()), 400),
        (run.answer(query_id, "up"), 400),
        (run.answer("0" * 32, "left"), 404),
        (run.request("/api/answer", json.dumps({"id": query_id, "answer": "left", "pad": "x" * 4096}).encode()), 413),
        (run.request("/api/answer", f"id={query_id}&answer=left".encode(), "application/x-www-form-urlencoded"), 400),
        (run.request("/../../etc/passwd"), 404),
        (run.request("/prefppo_continuous.py"), 404),
        (run.request(f"/clip/{query_id}/2"), 404),
        (run.request(f"/clip/{'0' * 32}/0"), 404),
        (run.request("/api/answer"), 405),  # GET
    ]
    assert [status for (status, _), _ in bad] == [wanted for _, wanted in bad]
    assert stored_labels(run_dir) == before
    status, clip = run.request(f"/clip/{query_id}/0")
    assert status == 200 and clip[:4] == b"\x1a\x45\xdf\xa3"  # a WebM (EBML) file

    assert run.answer(query_id, "left") == (200, {"saved": True, "id": query_id})
    assert len(stored_labels(run_dir)) == 1
    for answer in ["left", "right"]:  # a second answer to the same query
        assert run.answer(query_id, answer)[0] == 409
    assert [mu for _, _, mu, _, _ in stored_labels(run_dir)] == [1.0]
    run.proc.kill()


def test_kill_9_while_labeling_then_resume_keeps_every_label_and_continues(tmp_path):
    run = Run(tmp_path, *TINY_HUMAN)
    acknowledged = []
    for answer in ["left", "right", "equal"]:
        query_id = run.next_query()
        assert run.answer(query_id, answer)[0] == 200
        acknowledged.append({"left": 1.0, "right": 0.0, "equal": 0.5}[answer])
    os.kill(run.proc.pid, signal.SIGKILL)
    run.proc.wait()
    (run_dir,) = (tmp_path / "runs").iterdir()
    kept = stored_labels(run_dir)
    assert [mu for _, _, mu, _, _ in kept] == acknowledged

    resumed = Run(tmp_path, "--resume", f"runs/{run_dir.name}")
    assert "with 3 labels" in resumed.wait_for("resumed ")
    assert resumed.answer(resumed.next_query(), "right")[0] == 200  # the fourth initial label: RL starts
    output = resumed.finish()
    assert "global_step=768, SPS=" in output  # it ran to the end of the schedule
    labels = stored_labels(run_dir)
    assert labels[:3] == kept and [mu for _, _, mu, _, _ in labels] == [*acknowledged, 0.0]
    assert len(list((tmp_path / "runs").iterdir())) == 1  # the same run, continued in its own folder

    # --preferences: a new oracle run starts from these labels and adds its own to its own database
    new_run = subprocess.run(
        [sys.executable, str(REPO / "prefppo_continuous.py"), "--no-cuda", "--env-id", "HalfCheetah-v5",
         "--num-labels", "8", "--num-steps", "128", "--total-timesteps", "768", "--pretrain-epochs", "5",
         "--eval-episodes", "0", "--exp-name", "reuse", "--preferences", str(run_dir / "preferences.sqlite")],
        cwd=tmp_path, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"), timeout=300,
    )  # fmt: skip
    assert new_run.returncode == 0, new_run.stderr[-3000:]
    (new_dir,) = (tmp_path / "runs").glob("*reuse*")
    new_labels = stored_labels(new_dir)
    assert [row[1:] for row in new_labels[:4]] == [row[1:] for row in labels]
    assert len(new_labels) == 8 and {row[1] for row in new_labels[4:]} == {"oracle"}


@pytest.mark.parametrize(
    "problem",
    [
        "not a database",
        "other env",
        "corrupt label",
        "resume and preferences",
        "no checkpoint",
        "other script's run",
        "port in use",
    ],
)
def test_bad_label_files_resume_and_port_give_one_line_errors(run_script, tmp_path, problem):
    bad = tmp_path / "bad.sqlite"
    busy = socket.create_server(("127.0.0.1", 0))
    if problem == "port in use":
        args, message = ["--teacher", "human", "--label-port", str(busy.getsockname()[1])], "cannot listen on"
    elif problem == "not a database":
        bad.write_bytes(b"these are not labels" * 100)
        args, message = ["--preferences", str(bad)], "is not a preference database"
    elif problem == "other env":
        mujoco_preference_store(str(bad), SEGMENT, OBS_DIM, ACT_DIM)  # HalfCheetah-v5's segments, for a Hopper-v5 run
        args, message = ["--preferences", str(bad)], "holds segments of"
    elif problem == "corrupt label":
        store = mujoco_preference_store(str(bad), 60, 11, 3)  # Hopper-v5's segments, one step short in the label
        one_short = dict(obs=np.zeros((1, 2, 59, 11)), actions=np.zeros((1, 2, 60, 3)), true_returns=np.zeros((1, 2)))
        store.persist("human", [1.0], **one_short)
        args, message = ["--preferences", str(bad)], "holds damaged labels: label 1 of"
    elif problem == "resume and preferences":
        args, message = ["--resume", "runs/x", "--preferences", str(bad)], "give one of them"
    elif problem == "other script's run":
        (tmp_path / "other").mkdir()
        torch.save({"args": {"num_envs": 16, "initial_labels": 500}}, tmp_path / "other" / "checkpoint.pt")
        args, message = ["--resume", str(tmp_path / "other")], "cannot be read"
    else:
        args, message = ["--resume", str(tmp_path / "nowhere")], "no checkpoint at"
    tiny = ["--env-id", "Hopper-v5", "--num-labels", "8", "--num-steps", "128", "--total-timesteps", "768"]
    assert_one_line_error(run_script("prefppo_continuous.py", *tiny, *args, check=False), message)
    busy.close()


def agent_share_of_frame(renderer, states) -> float:
    """Share of the pixels of a segment's clip that show the agent: the frames drawn, then drawn again with the agent's
    geoms made invisible; the pixels that change are the agent's."""
    frames, _ = renderer(states)
    model = renderer.sim.model
    agent = model.geom_bodyid > 0  # every body but the world's (the floor)
    model.geom_rgba[agent, 3], model.geom_matid[agent] = 0.0, -1
    hidden, _ = renderer(states)
    return float((np.abs(frames.astype(int) - hidden.astype(int)).sum(-1) > 30).mean())


@pytest.mark.parametrize(
    "env_id", ["Hopper-v5", "Walker2d-v5", "HalfCheetah-v5", "Swimmer-v5", "Ant-v5", "InvertedDoublePendulum-v5"]
)
def test_clips_follow_the_agent_far_from_the_origin(env_id, tmp_path, monkeypatch):
    """A segment 3 m and 10 m along the x axis: the clip still shows the agent, as much of it as at the origin. With
    gymnasium's default camera the walkers leave the frame (checked for Hopper)."""
    renderer = SegmentRenderer(env_id, size=96)
    qpos, qvel = renderer.sim.init_qpos.copy(), renderer.sim.init_qvel
    states = {}
    for x in (0.0, 3.0, 10.0):
        qpos[0] = x  # the root's x (the cart's, for the pendulum; it cannot go far there, the rail stops it)
        states[x] = np.stack([np.concatenate([qpos, qvel])] * 3)
    at_origin = agent_share_of_frame(renderer, states[0.0])
    renderer.close()
    for x in (3.0, 10.0):
        renderer = SegmentRenderer(env_id, size=96)
        assert agent_share_of_frame(renderer, states[x]) > 0.5 * at_origin > 0, (x, at_origin)
        renderer.close()
    if env_id == "Hopper-v5":
        untracked = SegmentRenderer.__new__(SegmentRenderer)  # the same drawing, with gymnasium's own camera
        untracked.env = gym.make(env_id, render_mode="rgb_array", width=96, height=96)
        untracked.env.reset(seed=0)
        untracked.sim = untracked.env.unwrapped
        assert agent_share_of_frame(untracked, states[10.0]) < 0.001
        untracked.close()
    monkeypatch.chdir(tmp_path)  # RecordVideo writes videos/<run_name> here
    recorded = make_env(env_id, 0, True, "tracking", False)()  # --capture-video's env: the same tracking camera
    camera = recorded.unwrapped.mujoco_renderer
    assert camera.default_cam_config["trackbodyid"] == 1 and camera.camera_id is None
    recorded.close()


def test_the_page_guide_is_the_tasks_or_the_flags_or_says_there_is_none():
    assert labeling.guide_for("Hopper-v5").startswith("First, the robot's body should move to the right")
    assert labeling.guide_for("PongNoFrameskip-v4") == labeling.guide_for("ALE/Pong-v5") == labeling.GUIDES["Pong"]
    assert labeling.guide_for("InvertedPendulum-v5") != labeling.guide_for("InvertedDoublePendulum-v5")
    assert labeling.guide_for("Pusher-v5").startswith("There is no guide for Pusher-v5")
    assert labeling.guide_for("Hopper-v5", "Hop far.") == "Hop far."  # --label-guide
    paper_tasks = ["Hopper", "Walker2d", "HalfCheetah", "Swimmer", "Ant", "Reacher", "InvertedPendulum",
                   "InvertedDoublePendulum", "BeamRider", "Breakout", "Enduro", "Pong", "Qbert", "Seaquest",
                   "SpaceInvaders"]  # fmt: skip
    assert sorted(labeling.GUIDES) == sorted(paper_tasks)  # the paper's 8 MuJoCo tasks and 7 Atari games


def test_an_answer_committed_while_the_script_counts_asks_no_query_beyond_the_schedule(tmp_path, monkeypatch):
    # the page's thread commits answers while RL asks: whichever of the two counts (queries waiting, labels on disk) the
    # script reads first, an answer committed right after it must not free a slot on the page for a query the schedule
    # does not want yet (CI once saw the fifth query asked at RL step 110 instead of 420)
    store = mujoco_preference_store(str(tmp_path / "preferences.sqlite"), SEGMENT, OBS_DIM, ACT_DIM)
    page_flags = dict(label_guide=None, label_host="127.0.0.1", label_port=0, num_labels=4)
    flags = SimpleNamespace(env_id="HalfCheetah-v5", **page_flags)
    black = np.zeros((4, 16, 16, 3), np.uint8)
    page = human_teacher.start(flags, store, make_renderer=lambda: lambda side: (black, 15.0))
    payload = dict(obs=np.zeros((2, SEGMENT, OBS_DIM), np.float32), actions=np.zeros((2, SEGMENT, ACT_DIM), np.float32))
    page.ask(payload | dict(true_returns=np.zeros(2, np.float32)), ("left clip", "right clip"))
    deadline = time.time() + 60
    while not page.ready and time.time() < deadline:
        time.sleep(0.1)
    (query_id,) = page.ready

    def answer_once():
        if not store_rows():
            body = json.dumps({"id": query_id, "answer": "left"}).encode()
            request = urllib.request.Request(page.url + "/api/answer", body, {"Content-Type": "application/json"})
            with urllib.request.urlopen(request, timeout=30) as reply:
                assert json.loads(reply.read()) == {"saved": True, "id": query_id}

    def store_rows():  # not len(store), which the test patches
        with sqlite3.connect(store.path) as con:
            return con.execute("SELECT COUNT(*) FROM labels").fetchone()[0]

    def answered_after(count):
        def counted(*args):
            result = count(*args)
            answer_once()
            return result

        return counted

    monkeypatch.setattr(page, "waiting", answered_after(page.waiting))
    monkeypatch.setattr(PreferenceDB, "__len__", answered_after(PreferenceDB.__len__))
    assert human_teacher.num_new(page, wanted=1, store=store) <= 0  # 1 wanted: 1 waiting, then 1 answered
    assert store_rows() == 1
    assert human_teacher.num_new(page, wanted=1, store=store) == 0
    assert human_teacher.num_new(page, wanted=2, store=store) == 1
    page.close()
