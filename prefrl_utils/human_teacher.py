"""The script's side of `--teacher human`: it starts the labeling page (labeling.py), puts the picked queries on it,
keeps a few waiting, and holds RL back until the initial labels are in (App. A.1: they are the reward model's first
training set). The page commits each answer to the preference database from its own thread; the script's D loads
them with its next `sync`."""

import math
import time

import torch

from prefrl_utils import fail


def start(args, store, make_renderer=None):
    """The labeling page, listening on --label-host:--label-port; an answer is stored with the payload of its query
    (a dict of the store's blobs). `make_renderer()`, in the page's render thread, makes what draws a query's clips
    (MuJoCo's by default: `render.SegmentRenderer`, from simulator states)."""
    from prefrl_utils.render import SegmentRenderer

    try:
        import labeling
    except ImportError as e:
        fail(f"--teacher human needs the labeling page's packages, see requirements.txt ({e})")

    def save_label(payload, mu):
        store.persist("human", [mu], **{name: [blob] for name, blob in payload.items()})

    guide = labeling.guide_for(args.env_id, args.label_guide)
    try:
        teacher = labeling.HumanTeacher(
            make_renderer or (lambda: SegmentRenderer(args.env_id)),
            save_label,
            args.label_host,
            args.label_port,
            guide=guide,
        )
    except OSError as e:
        fail(f"the labeling page cannot listen on {args.label_host}:{args.label_port} ({e}); try --label-port 0")
    teacher.status["budget"] = args.num_labels
    port = teacher.url.rsplit(":", 1)[1]
    print(f"label at {teacher.url}  (ssh -L {port}:127.0.0.1:{port} host, from a laptop)", flush=True)
    return teacher


def num_new(teacher, wanted: int, store) -> int:
    """How many queries to add to the page: a few waiting at most, so that the rater gets fresh ones, no backlog.
    The waiting ones are counted before the labels in the preference database `store`: an answer the page commits in
    between then counts twice (one query fewer now), never zero times (one more than the schedule wants)."""
    waiting = teacher.waiting()
    return min(wanted - len(store), teacher.max_waiting) - waiting


def page_teacher(teacher, clips):
    """The human's page, called as the scripts' `oracle_teacher` is: puts each picked query on the page, with what is
    stored with its answer (its segments, their true returns); what `clips(queries)` gives is what its clips are drawn
    from. It answers none now: the page's thread commits each answer, and D's next `sync` loads it."""

    def label(queries, pool):
        payload = dict(obs=queries.obs, actions=queries.actions, true_returns=queries.rewards.sum(-1))
        for i, clip in enumerate(clips(queries).numpy()):
            teacher.ask({name: column[i].numpy() for name, column in payload.items()}, clip)
        return torch.zeros(0), torch.zeros(len(queries.rewards), dtype=torch.bool)  # no label yet, none answered

    return label


def wait_for_labels(teacher, labels, wanted: int, ask_more) -> int:
    """Asks (`ask_more`, which returns how many it asked) until `labels` holds `wanted`: the preference database, or a
    D that holds every label; returns how many were asked."""
    num_asked, last_print = 0, 0.0
    while len(labels) < wanted:
        teacher.status.update(labels=len(labels), wanted=wanted, message="RL waits for the initial labels.")
        if time.time() - last_print > 30:
            print(f"waiting for the initial labels before RL starts: {len(labels)}/{wanted}, at {teacher.url}")
            last_print = time.time()
        time.sleep(0.5)
        num_asked += ask_more()
    return num_asked


def update_status(teacher, num_labels: int, wanted: int, val_accuracy: float):
    message = "RL is running; labels are welcome at any time."
    val_accuracy = val_accuracy if math.isfinite(val_accuracy) else None  # NaN, which JSON lacks, before any fit
    teacher.status.update(labels=num_labels, wanted=wanted, val_accuracy=val_accuracy, message=message)
