"""Shared pieces of the tick-log tests: scripted trees, a tick loop, and a recording reader."""

from __future__ import annotations

import os
import signal
from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import py_trees
import rerun as rr
from py_trees.common import Status

from funnels.behaviours.tick_log import TickLog

S, F, R = Status.SUCCESS, Status.FAILURE, Status.RUNNING

# Names a user may well write in a tree file: slashes, spaces, colons, quotes, unicode.
ODD_NAMES = ("grasp/left shoulder", "fold: sleeves", 'say "hi"', "bügeln ★", "a\\b", "x*y[0]")


class ScriptedLeaf(py_trees.behaviour.Behaviour):
    """A leaf that returns the statuses of its script in turn and updates its feedback."""

    def __init__(self, name: str, script: Sequence[Status], *, raise_on: int | None = None,
                 interrupt_on: int | None = None) -> None:
        super().__init__(name=name)
        self.script = list(script)
        self.calls = 0
        self.raise_on = raise_on
        self.interrupt_on = interrupt_on

    def update(self) -> Status:
        k = self.calls
        self.calls += 1
        if self.raise_on is not None and k == self.raise_on:
            raise RuntimeError(f"{self.name} broke on call {k}")
        if self.interrupt_on is not None and k == self.interrupt_on:
            # A real Ctrl-C: Python's SIGINT handler raises KeyboardInterrupt right here.
            os.kill(os.getpid(), signal.SIGINT)
        status = self.script[k % len(self.script)]
        # Changes every other call, so the log must skip the calls where it stays the same.
        self.feedback_message = f"step {k // 2}"
        return status


def small_tree() -> py_trees.behaviour.Behaviour:
    """A 10-node tree with odd names whose statuses change from tick to tick."""
    leaves = [ScriptedLeaf(name, script) for name, script in zip(
        ODD_NAMES, ([R, S], [S], [F, S, R], [R, R, S], [S, F], [R]), strict=True)]
    left = py_trees.composites.Selector("choose", memory=False, children=leaves[:3])
    right = py_trees.composites.Sequence("then", memory=False, children=leaves[3:5])
    inv = py_trees.decorators.Inverter(name="not", child=leaves[5])
    return py_trees.composites.Parallel(
        "root/♥", policy=py_trees.common.ParallelPolicy.SuccessOnAll(synchronise=False),
        children=[left, right, inv],
    )


def wide_tree(
    n_nodes: int = 100, *, raise_on: int | None = None, interrupt_on: int | None = None
) -> py_trees.behaviour.Behaviour:
    """A tree of ``n_nodes`` nodes: a root parallel over sequences of scripted leaves.

    With ``raise_on`` / ``interrupt_on`` the root's first child is a leaf ``bomb``, ticked
    every tick, that raises RuntimeError / sends this process SIGINT (Ctrl-C) on that tick.
    """
    scripts = ([R, S], [S], [R, R, S], [S, F, S])
    n_groups = 9
    bomb = [ScriptedLeaf("bomb", [S], raise_on=raise_on, interrupt_on=interrupt_on)] if (
        raise_on is not None or interrupt_on is not None) else []
    n_leaves = n_nodes - 1 - n_groups - len(bomb)
    leaves = [ScriptedLeaf(f"leaf {i}", scripts[i % len(scripts)]) for i in range(n_leaves)]
    groups = [py_trees.composites.Sequence(f"group {g}", memory=False, children=leaves[g::n_groups])
              for g in range(n_groups)]
    return py_trees.composites.Parallel(
        "root", policy=py_trees.common.ParallelPolicy.SuccessOnAll(synchronise=False), children=bomb + groups
    )


@dataclass
class Ran:
    """What the tree did, tick by tick, as py_trees saw it."""

    statuses: dict[str, list[str]] = field(default_factory=lambda: defaultdict(list))
    feedback: dict[str, list[tuple[int, str]]] = field(default_factory=lambda: defaultdict(list))


def run(log: TickLog, root: py_trees.behaviour.Behaviour, n_ticks: int, *, dt: float = 0.1,
        during: Callable[[int], None] | None = None,
        blackboard: Callable[[int], Mapping[str, object]] | None = None) -> Ran:
    """Tick ``root`` the way the runner does, logging to ``log``; return what happened."""
    ran = Ran()
    last_feedback: dict[str, str] = {}
    log.set_tree(root)
    for k in range(n_ticks):
        log.begin_tick(k, k * dt)
        root.tick_once()
        if during is not None:
            during(k)
        log.end_tick(root, dict(blackboard(k)) if blackboard else {})
        for node in root.iterate():
            ran.statuses[node.name].append(node.status.name)
            if node.feedback_message != last_feedback.get(node.name, ""):
                last_feedback[node.name] = node.feedback_message
                ran.feedback[node.name].append((k, node.feedback_message))
    return ran


class Recording:
    """A .rrd read back with ``rr.chunk.RrdReader``: values by entity and component."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        reader = rr.chunk.RrdReader(self.path)
        # rows[entity][component] -> [(tick or None when static, value)]
        self.rows: dict[str, dict[str, list[tuple[int | None, Any]]]] = defaultdict(lambda: defaultdict(list))
        self.timelines: set[str] = set()
        self.sim_time: dict[int, float] = {}
        for chunk in reader.stream().to_chunks():
            batch = chunk.to_record_batch()
            names = batch.schema.names
            self.timelines.update(n for n in names if batch.schema.field(n).metadata
                                  and batch.schema.field(n).metadata.get(b"rerun:kind") == b"index")
            ticks = batch.column("tick").to_pylist() if "tick" in names else [None] * batch.num_rows
            if "tick" in names and "sim_time" in names:
                # As int64 nanoseconds: a sim clock of 6.6333... s is not a whole number
                # of microseconds, which to_pylist's timedelta cannot hold.
                nanos = batch.column("sim_time").cast(pa.int64()).to_pylist()
                for t, ns in zip(ticks, nanos, strict=True):
                    self.sim_time[t] = None if ns is None else ns / 1e9
            for name in names:
                meta = batch.schema.field(name).metadata or {}
                if meta.get(b"rerun:kind") != b"data":
                    continue
                component = meta[b"rerun:component"].decode()
                for t, value in zip(ticks, batch.column(name).to_pylist(), strict=True):
                    if value is not None:
                        self.rows[chunk.entity_path][component].append((t, value))
        self.blueprints = reader.blueprints()
        self._reader = reader

    def series(self, entity: str, component: str) -> list[tuple[int | None, Any]]:
        """All (tick, value) of one component of one entity, in tick order."""
        return sorted(self.rows.get(entity, {}).get(component, []), key=lambda tv: -1 if tv[0] is None else tv[0])

    def ticks(self, entity: str, component: str) -> list[int | None]:
        return [t for t, _ in self.series(entity, component)]

    def entities(self, prefix: str = "/") -> list[str]:
        return sorted(e for e in self.rows if e.startswith(prefix))

    def blueprint_views(self) -> dict[str, str]:
        """View display name -> view class, from the blueprint sent last (the one a viewer shows)."""
        latest: tuple[int, dict[str, str]] = (-1, {})
        for store in self.blueprints:
            views: dict[str, dict[str, Any]] = defaultdict(dict)
            sent = -1
            for chunk in self._reader.stream(store=store).to_chunks():
                batch = chunk.to_record_batch()
                if "log_time" in batch.schema.names:
                    sent = max(sent, max(batch.column("log_time").cast("int64").to_pylist()))
                if chunk.entity_path.startswith("/view/") and chunk.entity_path.count("/") == 2:
                    for name in batch.schema.names:
                        if name.startswith("ViewBlueprint:"):
                            views[chunk.entity_path][name] = batch.column(name).to_pylist()[-1]
            named = {v["ViewBlueprint:display_name"][0]: v["ViewBlueprint:class_identifier"][0]
                     for v in views.values() if "ViewBlueprint:display_name" in v}
            latest = max(latest, (sent, named), key=lambda x: x[0])
        return latest[1]


def synthetic_frame(k: int, size: int = 64) -> dict[str, np.ndarray]:
    """A camera frame that encodes its tick: rgb, depth and a square cloth mask."""
    rgb = np.zeros((size, size, 3), np.uint8)
    rgb[..., 0] = k
    depth = np.full((size, size), 1.0 + k / 100.0, np.float32)
    mask = np.zeros((size, size), bool)
    mask[size // 4: 3 * size // 4, size // 4: 3 * size // 4] = True
    return {"rgb": rgb, "depth": depth, "mask": mask}


def grid_mesh(n: int = 5, z: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """An n x n vertex grid of 0.1 m cells and its triangles."""
    xs, ys = np.meshgrid(np.arange(n) * 0.1, np.arange(n) * 0.1)
    vertices = np.stack([xs.ravel(), ys.ravel(), np.full(n * n, z)], axis=1).astype(np.float32)
    tris = []
    for r in range(n - 1):
        for c in range(n - 1):
            a = r * n + c
            tris += [(a, a + 1, a + n), (a + 1, a + n + 1, a + n)]
    return vertices, np.asarray(tris, np.uint32)


def write_showcase(path: str | Path, n_ticks: int = 10) -> Path:
    """A recording with something in every view of the default blueprint."""
    log = TickLog.open(tree_name="showcase", rrd_path=path, deterministic=True)
    vertices, triangles = grid_mesh(8)
    left, right = np.eye(4), np.eye(4)
    left[:3, 3], right[:3, 3] = [0.0, 0.5, 0.0], [1.0, 0.5, 0.0]

    def during(k: int) -> None:
        frame = synthetic_frame(k, 128)
        log.image("camera/rgb", frame["rgb"])
        log.depth("camera/depth", frame["depth"])
        log.mask("camera/mask", frame["mask"])
        log.points2d("keypoints", [[40, 40], [88, 40]], labels=["left shoulder", "right shoulder"])
        log.arrows2d("policy/action", [[64, 64]], [[20, -10]], labels=["fling"])
        log.tensor("policy/value_maps/fling", np.random.default_rng(k).random((4, 32, 32), dtype=np.float32))
        log.scalar("metrics/iou", 0.3 + 0.05 * k)
        log.scalar("metrics/coverage", 0.4 + 0.04 * k)
        log.text("skills/fling", f"fling {k}")
        log.mesh3d("world/cloth", vertices + np.float32([0.2, -0.35, 0.01 * k]), triangles)
        log.points3d("world/keypoints", vertices[:2], radii=0.01)
        log.arms({"left": np.array([0.1 * k, -1.2, 1.5, -1.8, -1.57, 0.0]),
                  "right": np.array([3.1, -1.2, 1.5, -1.8, -1.57, 0.0])}, {"left": left, "right": right})

    run(log, wide_tree(30), n_ticks, during=during,
        blackboard=lambda k: {"/fold/attempt": k // 3, "/fold/phase": f"phase {k // 3}"})
    log.close(summary="showcase: done")
    return Path(path)
