"""The preference database on disk: every label is committed to an SQLite file before it counts, so that a run killed
at any moment keeps its labels (`--resume`), another run can start from them (`--preferences`), and the human
teacher's page can write answers from its own thread. The script keeps D in memory and loads the new rows with
`sync` (MuJoCo's D, every row) or `unread_rows` and `decode` (Atari's, the newest rows one at a time); this module
knows only rows of named arrays stored as blobs, whatever the script stores in them, but for MuJoCo's layout
(`mujoco_preference_store`)."""

import contextlib
import sqlite3
import time
import zlib

import numpy as np
import torch

from prefrl_utils import fail


class PreferenceDB:
    """Labels on disk: per row the time, the teacher, mu = P(first segment preferred), and blobs of the given per-row
    shapes: float32 arrays (NaN where a writer gives none) unless `dtypes` names another type, zlib-compressed where
    `compressed` names them. `shape` (the segments' sizes) must match for another run's file to be read."""

    def __init__(self, path: str, shape: dict, blobs: dict[str, tuple[int, ...]], dtypes=None, compressed=()):
        self.path, self.shape, self.blobs, self.compressed = path, shape, blobs, set(compressed)
        self.dtypes = {name: (dtypes or {}).get(name, np.float32) for name in blobs}
        self.columns = ", ".join(["time", "teacher", "mu", *blobs])
        self.last_row = 0  # the rows up to this id are in the script's D
        blob_columns = "".join(f", {name} BLOB" for name in blobs)
        with self.connect() as con:
            con.execute("CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value INTEGER)")
            columns = f"id INTEGER PRIMARY KEY, time REAL, teacher TEXT, mu REAL{blob_columns}"
            con.execute(f"CREATE TABLE IF NOT EXISTS labels ({columns})")
            con.executemany("INSERT OR IGNORE INTO meta VALUES (?, ?)", shape.items())
        self.check(path)

    @classmethod
    def open(cls, path: str, shape: dict, blobs: dict, copy_from=None, **kwargs):
        """The database at `path`, made if new; with `copy_from`, it starts with another run's labels. A file of
        another shape is a one-line error."""
        try:
            store = cls(path, shape, blobs, **kwargs)
            if copy_from:
                store.copy_from(copy_from)
        except ValueError as e:
            fail(str(e))
        return store

    def __len__(self):
        """The labels on disk: every one given, by any writer."""
        with self.connect() as con:
            return con.execute("SELECT COUNT(*) FROM labels").fetchone()[0]

    @contextlib.contextmanager
    def connect(self, path=None):
        """A connection that commits at the end of the `with` block (or rolls back on an error), then closes; with
        `path`, read-only."""
        con = sqlite3.connect(f"file:{path}?mode=ro" if path else self.path, uri=bool(path), timeout=60)
        try:
            with con:
                yield con
        finally:
            con.close()

    def check(self, path):
        """Raises ValueError, with what to do, unless `path` is a preference database of rows of this shape."""
        try:
            with self.connect(path) as con:
                shape = dict(con.execute("SELECT key, value FROM meta").fetchall())
                con.execute(f"SELECT id, {self.columns} FROM labels LIMIT 1").fetchall()
        except sqlite3.Error as e:
            raise ValueError(f"{path} is not a preference database written by this script ({e})") from e
        if shape != self.shape:
            raise ValueError(f"{path} holds segments of {shape}, this run needs {self.shape}")

    def encode(self, name: str, array) -> bytes:
        blob = np.asarray(array, self.dtypes[name]).tobytes()
        return zlib.compress(blob) if name in self.compressed else blob

    def decode(self, name: str, blob: bytes, row_id: int) -> np.ndarray:
        """The array of row `row_id`'s blob `name`; ValueError if it is not one of this database's shape."""
        try:
            blob = zlib.decompress(blob) if name in self.compressed else blob
            return np.frombuffer(blob, self.dtypes[name]).reshape(self.blobs[name])
        except (zlib.error, ValueError, TypeError) as e:
            raise ValueError(f"label {row_id} of {self.path} is not a pair of {self.shape} ({e})") from e

    def persist(self, teacher: str, mu, **blobs):
        """Commits labelled rows to disk; safe to call from any thread."""
        blobs = {name: blobs.get(name, np.full((len(mu), *shape), np.nan)) for name, shape in self.blobs.items()}
        rows = [
            (time.time(), teacher, float(m), *(self.encode(name, x) for name, x in zip(blobs, row, strict=True)))
            for m, *row in zip(mu, *blobs.values(), strict=True)
        ]
        with self.connect() as con:
            con.executemany(f"INSERT INTO labels ({self.columns}) VALUES ({', '.join('?' * (3 + len(blobs)))})", rows)

    def copy_from(self, path):
        """Adds every label of another run's database (`--preferences`)."""
        self.check(path)
        with self.connect() as con:
            con.execute("ATTACH DATABASE ? AS earlier", (f"file:{path}?mode=ro",))
            con.execute(f"INSERT INTO labels ({self.columns}) SELECT {self.columns} FROM earlier.labels ORDER BY id")

    def unread_rows(self, limit: int = -1, blobs=None) -> tuple[int, list[tuple]]:
        """The rows committed since the last call: how many, and the newest `limit` of them (all by default), oldest
        first, each (id, mu, its encoded blobs of the names `blobs`, all by default)."""
        with self.connect() as con:
            (last,) = con.execute("SELECT MAX(id) FROM labels").fetchone()
            if last is None or last == self.last_row:
                return 0, []
            new = (self.last_row, last)  # rows committed after `last` wait for the next call
            (num_new,) = con.execute("SELECT COUNT(*) FROM labels WHERE id > ? AND id <= ?", new).fetchone()
            query = f"SELECT id, mu, {', '.join(blobs or self.blobs)} FROM labels WHERE id > ? AND id <= ?"
            rows = con.execute(f"{query} ORDER BY id DESC LIMIT ?", (*new, limit)).fetchall()[::-1]
        self.last_row = last
        return num_new, rows

    def sync(self, D) -> int:
        """Adds the rows committed since the last call, by any writer (this run, the human's page, an earlier run), to
        prefppo_continuous.py's D as tensors, `D.add(mu=(n,), **each blob (n, *shape))`; returns how many."""
        _, rows = self.unread_rows()
        if not rows:
            return 0
        ids, mu, *blobs = zip(*rows, strict=True)
        loaded = {
            name: torch.from_numpy(np.stack([self.decode(name, blob, i) for i, blob in zip(ids, column, strict=True)]))
            for name, column in zip(self.blobs, blobs, strict=True)
        }
        D.add(mu=torch.tensor(mu, dtype=torch.float32), **loaded)
        return len(rows)


def mujoco_preference_store(path: str, segment_length: int, obs_dim: int, act_dim: int, copy_from=None) -> PreferenceDB:
    """prefppo_continuous.py's database of D's rows: both segments' raw obs and actions, their true and anchors'
    returns."""
    blobs = dict(true_returns=(2,), obs=(2, segment_length, obs_dim), actions=(2, segment_length, act_dim))
    shape = dict(segment_length=segment_length, obs_dim=obs_dim, act_dim=act_dim)
    return PreferenceDB.open(path, shape, blobs | dict(anchor_returns=(2,)), copy_from)
