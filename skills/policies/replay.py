"""An on-disk replay buffer of funnel-policy transitions.

Each transition holds what is needed to recompute the chosen pixel's value and its
target, and nothing more: the *transformed view* the action was chosen in (C, R, R: the
image channels and the positional grid of that one view, exactly as the network saw
it), the primitive, the (row, col) pixel, and the delta rewards ``(dR_C, dR_A)`` of the
action (:func:`funnels.perception.reward.delta_rewards`, before minus after, divided by
the delta scale). dR_CA and dR_unf, the episode, step, and where the action came from
(exploration, greedy, expert) ride along for curves and analysis.

Layout of the directory::

    index.json          {"format": "funnels.replay", "version": 1, "view_shape": [C, R, R],
                         "dtype": "float16", "capacity": N, "count": total ever added,
                         "shards": [{"file": "shard_000000.npz", "start": 0, "n": 64}, ...]}
    shard_000000.npz    one array per field, ``n`` rows, uncompressed (read speed)

Transitions are kept in memory until ``shard_size`` of them are waiting, or until
:meth:`ReplayBuffer.flush` (the trainer flushes before every checkpoint, so a checkpoint's
``count`` always matches what is on disk). ``index.json`` is replaced atomically. When the
stored transitions exceed ``capacity`` the oldest shards are deleted (a ring at shard
granularity). Reopening with ``count=`` (a checkpoint's replay position) drops any shard
written after that checkpoint, so a resumed run sees exactly the data its weights saw.

Views are stored as float16 by default: half the disk, and an error (~1e-3 relative)
far below what a convolutional network resolves in RGB in [0, 1] and a grid in [-1, 1].
"""

from __future__ import annotations

import json
import os
import tempfile
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Literal, Sequence

import numpy as np

REPLAY_FORMAT = "funnels.replay"
REPLAY_VERSION = 1
#: Where a transition's action came from.
SOURCES: tuple[str, ...] = ("explore", "greedy", "expert", "refused")
_FIELDS = ("views", "primitive", "row", "col", "target", "delta_ca", "delta_unf", "episode", "step",
           "source", "view")


class ReplayError(RuntimeError):
    """The replay directory is unreadable or does not fit what the trainer expects."""


@dataclass
class Transition:
    """One action and its measured outcome.

    Attributes:
        view: (C, R, R) float32, the transformed view the action was chosen in.
        primitive: Index into ``PRIMITIVES`` (0 fling, 1 pick&place).
        row, col: The chosen pixel in that view.
        target: (dR_C, dR_A), the training targets (scaled delta rewards, + = better).
        delta_ca: Scaled dR_CA of the action (for curves).
        delta_unf: Scaled dR_unf of the action (for curves).
        episode: Episode index (global, over the whole training run).
        step: Step within the episode.
        source: "explore", "greedy", "expert", or "refused" (an action the backend refused,
            stored with a fixed target: ``refusal_target`` in the training config).
        view_index: Index of the view in the stack (rotation-major).
    """

    view: np.ndarray
    primitive: int
    row: int
    col: int
    target: tuple[float, float]
    delta_ca: float
    delta_unf: float
    episode: int
    step: int
    source: str
    view_index: int = 0


@dataclass
class Batch:
    """A training batch (numpy; the learner moves it to its device)."""

    views: np.ndarray  # (B, C, R, R) float32
    primitive: np.ndarray  # (B,) int64
    row: np.ndarray  # (B,) int64
    col: np.ndarray  # (B,) int64
    target: np.ndarray  # (B, 2) float32
    extra: dict[str, np.ndarray] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.primitive)


class ReplayBuffer:
    """Transitions on disk, in shards, with an index (see the module docstring).

    Args:
        root: The directory (created if missing).
        view_shape: (C, R, R) of every stored view; checked against an existing index.
        capacity: Most transitions kept; the oldest shards go first.
        shard_size: Transitions per full shard.
        dtype: Storage type of the views.
        count: Replay position to reopen at (a checkpoint's); None: whatever is on disk.
        cache_shards: Shards kept decoded in memory for sampling.

    Raises:
        ReplayError: An index of another format, view shape or dtype, or a missing shard.
    """

    def __init__(self, root: str | os.PathLike[str], view_shape: Sequence[int], *, capacity: int = 100_000,
                 shard_size: int = 64, dtype: Literal["float16", "float32"] = "float16",
                 count: int | None = None, cache_shards: int = 64) -> None:
        self.root = Path(root)
        self.view_shape = tuple(int(s) for s in view_shape)
        self.capacity = int(capacity)
        self.shard_size = int(shard_size)
        self.dtype = dtype
        self.cache_shards = int(cache_shards)
        self.shards: list[dict[str, Any]] = []
        self.count = 0
        self._pending: list[Transition] = []
        self._cache: OrderedDict[str, dict[str, np.ndarray]] = OrderedDict()
        self.root.mkdir(parents=True, exist_ok=True)
        index = self.root / "index.json"
        if index.is_file():
            self._open(index, count)
        elif count:
            raise ReplayError(f"replay {self.root}: no index.json, but the checkpoint expects {count} transitions")
        else:
            self._write_index()

    # ------------------------------------------------------------------ reading
    def _open(self, index: Path, count: int | None) -> None:
        try:
            data = json.loads(index.read_text())
        except (OSError, ValueError) as exc:
            raise ReplayError(f"replay {index}: unreadable ({exc})") from None
        if not isinstance(data, dict) or data.get("format") != REPLAY_FORMAT:
            raise ReplayError(f"replay {index}: not a funnels replay index")
        diffs = []
        if tuple(data.get("view_shape", ())) != self.view_shape:
            diffs.append(f"view_shape: expected {list(self.view_shape)}, found {data.get('view_shape')}")
        if data.get("dtype") != self.dtype:
            diffs.append(f"dtype: expected {self.dtype!r}, found {data.get('dtype')!r}")
        if diffs:
            raise ReplayError(f"replay {self.root} does not match the training config: " + "; ".join(diffs))
        self.shards = list(data.get("shards", []))
        self.count = int(data.get("count", 0))
        if count is not None and count != self.count:
            if count > self.count:
                raise ReplayError(f"replay {self.root} holds {self.count} transitions, "
                                  f"the checkpoint expects {count}")
            # Written after the checkpoint (a crash between flush and save): drop it.
            keep = []
            for s in self.shards:
                if s["start"] + s["n"] <= count:
                    keep.append(s)
                elif s["start"] < count:
                    keep.append(self._truncate(s, count - s["start"]))
                else:
                    self._remove(s)
            self.shards, self.count = keep, count
            self._write_index()
        for s in self.shards:
            if not (self.root / s["file"]).is_file():
                raise ReplayError(f"replay {self.root}: shard {s['file']} is missing")

    def _load(self, shard: dict[str, Any]) -> dict[str, np.ndarray]:
        name = shard["file"]
        if name in self._cache:
            self._cache.move_to_end(name)
            return self._cache[name]
        try:
            with np.load(self.root / name, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
        except (OSError, ValueError) as exc:
            raise ReplayError(f"replay {self.root}: shard {name} is unreadable ({exc})") from None
        self._cache[name] = arrays
        while len(self._cache) > self.cache_shards:
            self._cache.popitem(last=False)
        return arrays

    def __len__(self) -> int:
        """Transitions available for sampling (on disk and pending)."""
        return sum(s["n"] for s in self.shards) + len(self._pending)

    def _rows(self) -> list[tuple[int, int | None]]:
        """(shard position or -1 for pending, size) of every block, in order."""
        return [(i, s["n"]) for i, s in enumerate(self.shards)] + [(-1, len(self._pending))]

    def get(self, indices: Iterable[int]) -> Batch:
        """Transitions by position among those available (0 = oldest kept)."""
        idx = np.asarray(list(indices), dtype=np.int64)
        sizes = np.array([n for _, n in self._rows()], dtype=np.int64)  # blocks: shards, then pending
        starts = np.concatenate([[0], np.cumsum(sizes)])
        if idx.size and (idx.min() < 0 or idx.max() >= starts[-1]):
            raise IndexError(f"replay index out of range (0..{starts[-1] - 1})")
        block = np.searchsorted(starts, idx, side="right") - 1
        blocks = self._rows()
        cols: dict[str, list[Any]] = {k: [] for k in _FIELDS}
        for b, i in zip(block, idx - starts[block]):
            pos = blocks[b][0]
            if pos == -1:
                t = self._pending[int(i)]
                row = _as_row(t, self.dtype)
            else:
                arrays = self._load(self.shards[pos])
                row = {k: arrays[k][int(i)] for k in _FIELDS}
            for k in _FIELDS:
                cols[k].append(row[k])
        if not idx.size:
            empty = np.zeros((0, *self.view_shape), np.float32)
            return Batch(empty, np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64),
                         np.zeros((0, 2), np.float32))
        return Batch(
            views=np.stack(cols["views"]).astype(np.float32),
            primitive=np.asarray(cols["primitive"], np.int64),
            row=np.asarray(cols["row"], np.int64),
            col=np.asarray(cols["col"], np.int64),
            target=np.stack(cols["target"]).astype(np.float32),
            extra={k: np.asarray(cols[k]) for k in ("delta_ca", "delta_unf", "episode", "step", "source", "view")},
        )

    def sample(self, batch_size: int, rng: np.random.Generator) -> Batch:
        """A uniform random batch (with replacement when fewer are stored)."""
        n = len(self)
        if n == 0:
            raise ReplayError("cannot sample from an empty replay buffer")
        idx = rng.integers(0, n, size=batch_size) if n < batch_size else rng.choice(n, size=batch_size,
                                                                                     replace=False)
        return self.get(np.sort(idx))

    # ------------------------------------------------------------------ writing
    def add(self, transition: Transition) -> None:
        """Add one transition (written to disk once a shard is full)."""
        v = np.asarray(transition.view)
        if v.shape != self.view_shape:
            raise ValueError(f"view shape {v.shape} does not match the buffer's {self.view_shape}")
        if transition.source not in SOURCES:
            raise ValueError(f"source must be one of {SOURCES}, not {transition.source!r}")
        self._pending.append(transition)
        if len(self._pending) >= self.shard_size:
            self.flush()

    def extend(self, transitions: Iterable[Transition]) -> None:
        for t in transitions:
            self.add(t)

    def flush(self) -> None:
        """Write pending transitions as one shard, trim to capacity, update the index."""
        if self._pending:
            rows = [_as_row(t, self.dtype) for t in self._pending]
            arrays = {k: np.stack([r[k] for r in rows]) for k in _FIELDS}
            name = f"shard_{self.count:09d}.npz"
            _atomic_savez(self.root / name, arrays)
            self.shards.append({"file": name, "start": self.count, "n": len(rows)})
            self.count += len(rows)
            self._pending = []
        while self.shards and sum(s["n"] for s in self.shards) - self.shards[0]["n"] >= self.capacity:
            self._remove(self.shards.pop(0))
        self._write_index()

    def _remove(self, shard: dict[str, Any]) -> None:
        self._cache.pop(shard["file"], None)
        try:
            (self.root / shard["file"]).unlink()
        except FileNotFoundError:
            pass

    def _truncate(self, shard: dict[str, Any], n: int) -> dict[str, Any]:
        arrays = {k: v[:n] for k, v in self._load(shard).items()}
        self._cache.pop(shard["file"], None)
        _atomic_savez(self.root / shard["file"], arrays)
        return {**shard, "n": n}

    def _write_index(self) -> None:
        data = {"format": REPLAY_FORMAT, "version": REPLAY_VERSION, "view_shape": list(self.view_shape),
                "dtype": self.dtype, "capacity": self.capacity, "count": self.count, "shards": self.shards}
        _atomic_write(self.root / "index.json", json.dumps(data, indent=1).encode())


def _as_row(t: Transition, dtype: str) -> dict[str, np.ndarray]:
    return {
        "views": np.asarray(t.view, dtype=dtype),
        "primitive": np.int8(t.primitive), "row": np.int16(t.row), "col": np.int16(t.col),
        "target": np.asarray(t.target, np.float32), "delta_ca": np.float32(t.delta_ca),
        "delta_unf": np.float32(t.delta_unf), "episode": np.int64(t.episode), "step": np.int16(t.step),
        "source": np.int8(SOURCES.index(t.source)), "view": np.int32(t.view_index),
    }


def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=path.name, suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _atomic_savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    fd, tmp = tempfile.mkstemp(prefix=path.name, suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
