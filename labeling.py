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


@dataclass
class Query:
    id: str
    payload: Any  # what `save_label` stores: the segments' observations, actions, ...
    frames: tuple  # per side: the clip's frames, (T, H, W, 3) uint8, or what `render` turns into them
    clips: list[bytes] = field(default_factory=list)  # per side, WebM, filled in by the render thread
    fps: float = 30.0


class HumanTeacher:
    """Queries wait in a render queue, then in `ready` until answered. `render(frames) -> (frames, fps)` runs in the
    render thread, which is made by `make_render()` there (an OpenGL context belongs to the thread that made it)."""

    def __init__(self, make_render, save_label, host="127.0.0.1", port=8765, max_waiting=10):
        self.make_render, self.save_label, self.max_waiting = make_render, save_label, max_waiting
        self.to_render: queue.Queue[Query] = queue.Queue()
        self.ready: dict[str, Query] = {}  # insertion order: the oldest query is asked first
        self.answered: set[str] = set()
        self.asked = self.failed = 0
        self.lock = threading.Lock()
        self.status = {"labels": 0, "wanted": 0, "val_accuracy": None, "message": "starting"}  # set by the script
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

    def close(self):
        """Stops the page and the render thread, which closes its renderer itself (an OpenGL context torn down by
        another thread at exit can crash the interpreter)."""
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
            return jsonify(self.status | {"waiting": self.waiting(), "ready": len(self.ready)})

        @app.get("/api/query")
        def next_query():
            with self.lock:
                query = next(iter(self.ready.values()), None)
            if query is None:
                return jsonify({"id": None})
            return jsonify({"id": query.id, "left": f"/clip/{query.id}/0", "right": f"/clip/{query.id}/1"})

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
</style></head>
<body>
<h2>Which clip shows the better behaviour?</h2>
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
  const s = await (await fetch("/api/status")).json();
  const acc = s.val_accuracy === null ? "n/a" : s.val_accuracy.toFixed(3);
  document.getElementById("status").textContent =
    `labels given: ${s.labels}, wanted by the schedule now: ${s.wanted}, queries waiting: ${s.waiting}` +
    ` (${s.ready} ready), reward model validation accuracy: ${acc}. ${s.message}`;
}
document.querySelectorAll("button").forEach(b => b.onclick = () => answer(b.dataset.answer));
document.addEventListener("keydown", e => { if (keys[e.key]) { e.preventDefault(); answer(keys[e.key]); } });
loadQuery(); showStatus(); setInterval(showStatus, 2000);
</script>
</body></html>
"""
