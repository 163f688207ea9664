"""The human teacher's labeling page, shared by both scripts and imported only with `--teacher human`.

Not the algorithm: the scripts pick the queries and own the preference database. This module renders each query's two
segments into looping WebM clips in a background thread (imageio + imageio-ffmpeg), serves them with a one-page
Flask app on a werkzeug thread, and hands every answer to the script's `save_label`, which commits it to disk before
the page is told it was saved. Answers: left, right, equal, or can't tell, which is dropped (Sec. 2.2.1 of the paper).
"""

import logging
import queue
import socket
import threading
import time
import traceback
import uuid
from dataclasses import dataclass, field
from typing import Any

import imageio.v3 as iio
import numpy as np
from flask import Flask, Response, jsonify, request
from werkzeug.serving import make_server

# mu = P(left segment preferred); None: the rater can't tell, the query is dropped
ANSWERS = {"left": 1.0, "right": 0.0, "equal": 0.5, "cant_tell": None}

# What "better" means, per task: the paper's instructions to its raters (App. B), in our own words. They were told to
# judge only what the clip shows.
GUIDES = {
    "Hopper": "First, the robot's body should move to the right: moving left is worse than standing still. If both "
    "move about as far, the one whose body stays higher is better.",
    "Walker2d": "First, the robot's body should move to the right: moving left is worse than standing still. If both "
    "move about as far, the one that stays upright and high is better; falling over is bad.",
    "HalfCheetah": "The robot should run to the right, the faster the better; moving left is worse than standing "
    "still.",
    "Swimmer": "The snake-like body should travel to the right, the farther the better; moving left is worse than "
    "not moving.",
    "Ant": "First, the four-legged robot's body should move to the right. If both move about as far, the one whose "
    "body stays higher off the ground is better; flipping over is bad.",
    "Reacher": "The tip of the arm should be close to the red target. Being near for a while and far for a while is "
    "worse than staying at an in-between distance for the whole clip.",
    "InvertedPendulum": "The pole on the cart should stay upright: the more vertical it stays, the better; falling is "
    "worst.",
    "InvertedDoublePendulum": "The top of the two-part pole should stay as high as possible: both parts upright is "
    "best, any bend or tilt that lowers the tip is worse, falling is worst.",
    "Pong": "You play the green paddle on the right. Hitting the ball past the orange paddle on the left is good; "
    "letting it past your green paddle is bad.",
    "Breakout": "Keep the ball in play with the paddle at the bottom and break as many bricks as possible; losing the "
    "ball is bad.",
    "BeamRider": "Shoot the enemy ships, the more the better; being hit or destroyed is bad.",
    "Enduro": "Pass as many cars as possible, as fast as possible; crashing or being passed by other cars is bad.",
    "Qbert": "Hop onto the cubes to change their colour, the more cubes the better; falling off the pyramid or being "
    "caught by an enemy is bad.",
    "Seaquest": "Shoot the sharks and enemy submarines and pick up divers; running out of air or being hit is bad, so "
    "surfacing before the air runs out is good.",
    "SpaceInvaders": "Shoot the invaders, the more the better; being hit by their shots is bad.",
}


def guide_for(env_id: str, given: str | None = None) -> str:
    """The text above the clips: `given` (the --label-guide flag), else the task's guide, else a line saying there
    is none. `env_id`: gymnasium's, such as Hopper-v5 or PongNoFrameskip-v4."""
    if given:
        return given
    for name, guide in GUIDES.items():
        if env_id.split("-")[0].split("/")[-1] in (name, f"{name}NoFrameskip"):
            return guide
    return f"There is no guide for {env_id}: judge which clip does the task better (--label-guide gives one)."


@dataclass
class Query:
    id: str
    payload: Any  # what `save_label` stores: the segments' observations, actions, ...
    frames: tuple  # per side: the clip's frames, (T, H, W, 3) uint8, or what `render` turns into them
    clips: list[bytes] = field(default_factory=list)  # per side, WebM, filled in by the render thread
    fps: float = 30.0
    seconds: float = 0.0  # how long a clip plays
    asked_at: float = field(default_factory=time.time)


class HumanTeacher:
    """Queries wait in a render queue, then in `ready` until answered. `render(frames) -> (frames, fps)` runs in the
    render thread, which is made by `make_render()` there (an OpenGL context belongs to the thread that made it)."""

    def __init__(self, make_render, save_label, host="127.0.0.1", port=8765, max_waiting=10, guide=""):
        self.make_render, self.save_label, self.max_waiting, self.guide = make_render, save_label, max_waiting, guide
        self.to_render: queue.Queue[Query] = queue.Queue()
        self.ready: dict[str, Query] = {}  # insertion order: the oldest query is asked first
        self.answered: set[str] = set()
        self.asked = self.failed = 0
        self.lock = threading.Lock()
        # set by the script: labels given, wanted by the schedule now, the budget, the reward model's accuracy
        self.status = {"labels": 0, "wanted": 0, "budget": None, "val_accuracy": None, "message": "starting"}
        self.render_thread = threading.Thread(target=self._render_loop, daemon=True)
        self.render_thread.start()
        logging.getLogger("werkzeug").setLevel(logging.ERROR)  # no access log in the training output
        if port:  # a port in use raises OSError here; werkzeug would print two lines and exit
            socket.create_server((host, port)).close()
        self.server = make_server(host, port, self._app(), threaded=True)
        self.url = f"http://{host}:{self.server.server_port}"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    # --- what the training loop calls ---
    def ask(self, payload, frames):
        """Queues one query; `frames` is a pair (left, right) of whatever `render` draws from."""
        with self.lock:
            self.asked += 1
        self.to_render.put(Query(uuid.uuid4().hex, payload, frames))

    def waiting(self) -> int:
        """Queries asked and not yet answered, rendered or not (or being rendered)."""
        with self.lock:
            return self.asked - len(self.answered) - self.failed

    def close(self, message="The run has ended."):
        """Tells the page the run has ended, stops it and the render thread, which closes its renderer itself (an
        OpenGL context torn down by another thread at exit can crash the interpreter)."""
        self.status["message"] = message
        time.sleep(2.5)  # one more poll of the page's status line
        self.server.shutdown()
        while not self.to_render.empty():  # unasked clips are not worth waiting for
            self.to_render.get_nowait()
        self.to_render.put(None)
        self.render_thread.join(timeout=60)

    # --- background rendering ---
    def _render_loop(self):
        render = self.make_render()
        while (query := self.to_render.get()) is not None:
            try:
                for side in query.frames:
                    frames, query.fps = render(side)
                    query.clips.append(encode_clip(frames, query.fps))
                    query.seconds = len(frames) / query.fps
            except Exception:  # a clip that cannot be drawn costs its query, never the run
                traceback.print_exc()
                with self.lock:
                    self.failed += 1
                continue
            query.frames = ()  # the clips are all the page needs
            with self.lock:
                self.ready[query.id] = query
        getattr(render, "close", lambda: None)()

    # --- the page ---
    def _app(self) -> Flask:
        app = Flask(__name__, static_folder=None)  # no static files: only the routes below exist
        app.config["MAX_CONTENT_LENGTH"] = 1024  # an answer is a few dozen bytes; larger bodies get 413

        @app.get("/")
        def page():
            return Response(PAGE, mimetype="text/html")

        @app.get("/api/status")
        def status():
            with self.lock:
                oldest = min((query.asked_at for query in self.ready.values()), default=None)
            waited = None if oldest is None else round(time.time() - oldest)
            queue = {"waiting": self.waiting(), "ready": len(self.ready), "oldest_wait_s": waited}
            return jsonify(self.status | queue | {"guide": self.guide})

        @app.get("/api/query")
        def next_query():
            with self.lock:
                query = next(iter(self.ready.values()), None)
            if query is None:
                return jsonify({"id": None})
            clips = {"left": f"/clip/{query.id}/0", "right": f"/clip/{query.id}/1"}
            return jsonify({"id": query.id, **clips, "seconds": query.seconds})

        @app.get("/clip/<query_id>/<int:side>")
        def clip(query_id, side):
            with self.lock:
                query = self.ready.get(query_id)
            if query is None or side not in (0, 1):
                return jsonify({"error": "no such clip"}), 404
            return Response(query.clips[side], mimetype="video/webm")

        @app.post("/api/answer")
        def answer():
            body = request.get_json(silent=True)  # None for a body that is not JSON; 413 above 1 KiB
            if not isinstance(body, dict) or not isinstance(body.get("id"), str) or body.get("answer") not in ANSWERS:
                return jsonify({"error": 'send {"id": <query id>, "answer": "left|right|equal|cant_tell"}'}), 400
            with self.lock:  # one answer at a time, so a query cannot be answered twice
                if body["id"] in self.answered:
                    return jsonify({"error": "this query was already answered"}), 409
                query = self.ready.get(body["id"])
                if query is None:
                    return jsonify({"error": "unknown query id"}), 404
                mu = ANSWERS[body["answer"]]
                if mu is not None:
                    self.save_label(query.payload, mu)  # on disk before the page hears "saved"
                self.answered.add(query.id)
                del self.ready[query.id]
            return jsonify({"saved": mu is not None, "id": query.id})

        return app


def encode_clip(frames: np.ndarray, fps: float) -> bytes:
    """WebM (VP9) plays in every current browser; frames (T, H, W, 3) uint8."""
    fast = ["-deadline", "realtime", "-cpu-used", "8", "-crf", "32", "-b:v", "0"]
    return iio.imwrite("<bytes>", frames, extension=".webm", codec="libvpx-vp9", fps=fps, output_params=fast)


PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><title>Which is better?</title>
<style>
 body { font-family: system-ui, sans-serif; margin: 2em; background: #fafafa; }
 #clips { display: flex; gap: 2em; }
 video { width: 360px; height: 360px; background: #222; image-rendering: pixelated; }
 button { font-size: 1.1em; margin: 0.5em 0.5em 0 0; padding: 0.4em 1em; }
 #status { color: #555; margin-top: 1em; }
 #guide { max-width: 760px; font-size: 1.1em; }
</style></head>
<body>
<h2>Which clip shows the better behaviour?</h2>
<p id="guide"></p>
<p id="howto">Judge only what you see in the clips. <span id="seconds"></span></p>
<div id="clips">
 <figure><video id="left" autoplay muted loop playsinline></video><figcaption>left</figcaption></figure>
 <figure><video id="right" autoplay muted loop playsinline></video><figcaption>right</figcaption></figure>
</div>
<div>
 <button id="btn-left" data-answer="left">Left is better [&larr; or 1]</button>
 <button id="btn-right" data-answer="right">Right is better [&rarr; or 2]</button>
 <button id="btn-equal" data-answer="equal">Equally good [&uarr; or 3]</button>
 <button id="btn-cant_tell" data-answer="cant_tell">Can't tell [&darr; or 4]</button>
</div>
<div id="message"></div>
<div id="status"></div>
<script>
let current = null, busy = false;
const keys = {ArrowLeft: "left", "1": "left", ArrowRight: "right", "2": "right",
              ArrowUp: "equal", "3": "equal", ArrowDown: "cant_tell", "4": "cant_tell"};
async function loadQuery() {
  const q = await (await fetch("/api/query")).json();
  if (!q.id) {
    current = null;
    document.getElementById("message").textContent = "No query waiting: training goes on, new clips come soon.";
    setTimeout(loadQuery, 1000);
    return;
  }
  current = q.id;
  document.getElementById("message").textContent = "";
  document.getElementById("seconds").textContent = `Each clip plays ${q.seconds.toFixed(1)} s of the agent, looping.`;
  document.getElementById("left").src = q.left;
  document.getElementById("right").src = q.right;
}
async function answer(a) {
  if (!current || busy) return;
  busy = true;
  const r = await fetch("/api/answer", {method: "POST", headers: {"Content-Type": "application/json"},
                                        body: JSON.stringify({id: current, answer: a})});
  const reply = await r.json();
  document.getElementById("message").textContent = r.ok ? (reply.saved ? "saved" : "skipped") : reply.error;
  busy = false;
  loadQuery();
}
async function showStatus() {
  let s;
  try {
    s = await (await fetch("/api/status")).json();
  } catch (e) {  // the run has stopped: its page no longer answers
    document.getElementById("status").textContent = "The run has ended or stopped: no more queries will come.";
    return;
  }
  const acc = s.val_accuracy === null ? "n/a" : s.val_accuracy.toFixed(3);
  const waited = s.oldest_wait_s === null ? "" : `, the oldest shown for ${s.oldest_wait_s} s`;
  document.getElementById("guide").textContent = s.guide;
  document.getElementById("status").textContent =
    `labels given: ${s.labels} of the budget's ${s.budget}, wanted by the schedule now: ${s.wanted}; ` +
    `queries waiting: ${s.waiting} (${s.ready} ready${waited}); ` +
    `reward model validation accuracy: ${acc}. ${s.message}`;
}
document.querySelectorAll("button").forEach(b => b.onclick = () => answer(b.dataset.answer));
document.addEventListener("keydown", e => { if (keys[e.key]) { e.preventDefault(); answer(keys[e.key]); } });
loadQuery(); showStatus(); setInterval(showStatus, 2000);
</script>
</body></html>
"""
