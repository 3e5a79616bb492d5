"""Tasks: a garment instance, a start state, a goal pose; generation and task files.

Generation follows the paper (REFERENCE "Task generation"):
    * ``hard``: rotate the canonical garment by a random angle, grasp a random vertex,
      lift it to 0.5-1.5 m (the cloth hangs), release, let it fall and settle, then
      translate the result 0-0.2 m in a random direction.
    * ``easy``: start from the settled canonical garment, grasp a random vertex and drag
      it 0.5-1 m along the table in a random direction, release and settle.

The goal is the canonical garment *after it has settled flat on the table* (as the
public implementation does: the unsettled mesh caps IoU at ~0.91), centred, then moved
to the task's goal pose (x, y, theta). The settled canonical is computed once per
instance and process (:func:`settled_canonical`) and stored in every task, so resetting
a task never re-simulates it.

Task files are ``.npz``: per task ``{i}_vertices`` and ``{i}_goal`` arrays plus a JSON
``meta`` list (category, instance seed, kind, split, goal pose, generation parameters).
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .garments import CATEGORIES, Garment, make_garment, seeds_for_split, split_of
from .world import SimWorld, WorldConfig, rest_edge_lengths, yaw_matrix

KINDS = ("hard", "easy")


@dataclass
class Task:
    """One start state of one garment instance, and where it should end up.

    Attributes:
        category: garment category.
        instance_seed: the garment instance (:func:`~.garments.make_garment`).
        kind: ``"hard"``, ``"easy"`` or ``"canonical"``.
        split: ``"train"`` or ``"test"`` (fixed by the instance).
        vertices: (N, 3) start positions, table frame.
        goal_pose: (x, y, theta) of the goal in the table frame.
        goal_canonical: (N, 3) the settled canonical garment centred at the origin.
        seed: the seed the task was generated from.
        vertex_budget: the mesh budget the instance was built with.
        scene: ``"table"`` or ``"ironing"``.
        params: generation parameters (rotation, grasped vertex, lift height, ...).
    """

    category: str
    instance_seed: int
    kind: str
    split: str
    vertices: np.ndarray
    goal_pose: tuple[float, float, float]
    goal_canonical: np.ndarray
    seed: int = 0
    vertex_budget: int = 480
    scene: str = "table"
    params: dict[str, Any] = field(default_factory=dict)

    def garment(self) -> Garment:
        return make_garment(self.category, self.instance_seed, self.vertex_budget)

    def goal_vertices(self) -> np.ndarray:
        """The settled canonical garment at the goal pose (same vertex order)."""
        return place(self.goal_canonical, self.goal_pose)


def place(vertices: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    """Rotate (about z, around the origin) and translate vertices to ``pose``."""
    x, y, theta = pose
    return vertices @ yaw_matrix(theta).T + np.array([x, y, 0.0])


@dataclass
class GenerationConfig:
    """Knobs of task generation (defaults: the paper's ranges).

    ``settle_time`` caps each settle; ``settle_speed`` is the mean vertex speed (m/s)
    below which the cloth counts as settled.
    """

    lift_range: tuple[float, float] = (0.5, 1.5)
    translate_max: float = 0.2
    drag_range: tuple[float, float] = (0.5, 1.0)
    lift_speed: float = 2.0
    drag_speed: float = 0.6
    drag_height: float = 0.04
    hang_time: float = 0.2
    settle_time: float = 1.2
    settle_speed: float = 0.08
    min_settle: float = 0.25
    max_retries: int = 3
    keep_on_table: float = 0.55  # drags end within this |x|, |y|


# ------------------------------------------------------------------------ simulation
class _Runner:
    """Steps a world with blow-up checks and a mean-speed settle test."""

    def __init__(self, world: SimWorld, garment: Garment) -> None:
        self.w = world
        self.edges, self.rest = rest_edge_lengths(garment)
        self.prev = world.vertices()
        # Falling cloth hits the table at ~5 m/s and spikes briefly; a blow-up is faster.
        self.max_speed = 30.0

    def step(self, n: int = 1) -> np.ndarray:
        dt = self.w.config.time_step
        for _ in range(n):
            self.w.step()
            v = self.w.vertices()
            if not np.all(np.isfinite(v)):
                raise BlowUp("non-finite vertices")
            if v[:, 2].min() < -0.15:
                raise BlowUp(f"cloth fell through the table (z {v[:, 2].min():.2f} m)")
            sp = np.linalg.norm(v - self.prev, axis=1).max() / dt
            if sp > self.max_speed:
                raise BlowUp(f"vertex speed {sp:.1f} m/s")
            self.prev = v
        return self.prev

    def settle(self, max_time: float, speed: float, min_time: float) -> float:
        """Step until the mean speed over 0.1 s is below ``speed``; returns the time taken."""
        dt = self.w.config.time_step
        chunk = max(1, int(round(0.1 / dt)))
        t = 0.0
        while t < max_time:
            before = self.prev.copy()
            v = self.step(chunk)
            t += chunk * dt
            mean = float(np.linalg.norm(v - before, axis=1).mean() / (chunk * dt))
            if t >= min_time and mean < speed:
                break
        return t


class BlowUp(RuntimeError):
    """The cloth blew up during generation (retried with a new draw)."""


_SETTLED: dict[tuple, np.ndarray] = {}


def settled_canonical(garment: Garment, world: SimWorld | None = None, gen: GenerationConfig | None = None) -> np.ndarray:
    """The canonical garment settled flat on the table, re-centred at the origin.

    Cached for the life of the process per garment, world config and settling settings
    (a key without all of them handed one test the shape another test's settings made).
    """
    gen = gen or GenerationConfig()
    own = world is None
    world = world or SimWorld()
    key = (garment.category, garment.seed, garment.n_vertices, repr(world.config), gen.settle_time,
           gen.settle_speed, gen.min_settle)
    try:
        if key not in _SETTLED:
            world.load(garment)
            r = _Runner(world, garment)
            r.settle(gen.settle_time, gen.settle_speed, gen.min_settle)
            v = world.vertices()
            shift = v[:, :2].mean(0) - garment.vertices[:, :2].mean(0)
            v[:, :2] -= shift
            _SETTLED[key] = v
        return _SETTLED[key].copy()
    finally:
        if own:
            world.close()


def make_task(
    category: str,
    kind: str,
    instance_seed: int,
    seed: int,
    *,
    world: SimWorld | None = None,
    vertex_budget: int = 480,
    goal_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
    gen: GenerationConfig | None = None,
    scene: str = "table",
) -> Task:
    """Generate one task by simulation (see the module docstring)."""
    if kind not in KINDS and kind != "canonical":
        raise ValueError(f"kind must be one of {KINDS + ('canonical',)}, not {kind!r}")
    gen = gen or GenerationConfig()
    own = world is None
    world = world or SimWorld(WorldConfig())
    try:
        garment = make_garment(category, instance_seed, vertex_budget)
        goal = settled_canonical(garment, world, gen)
        last: Exception | None = None
        for attempt in range(gen.max_retries):
            rng = np.random.default_rng([seed, attempt, CATEGORIES.index(category)])
            try:
                verts, params = _generate(world, garment, goal, kind, rng, gen, scene)
                params["attempt"] = attempt
                return Task(category, instance_seed, kind, split_of(category, instance_seed), verts,
                            tuple(float(g) for g in goal_pose), goal, seed, vertex_budget, scene, params)
            except BlowUp as exc:  # not reproducible from the same positions: redraw
                last = exc
        raise BlowUp(f"task generation blew up {gen.max_retries} times ({last})")
    finally:
        if own:
            world.close()


def _generate(world: SimWorld, garment: Garment, goal: np.ndarray, kind: str,
              rng: np.random.Generator, gen: GenerationConfig, scene: str) -> tuple[np.ndarray, dict]:
    if kind == "canonical":
        return goal.copy(), {}
    vertex = int(rng.integers(garment.n_vertices))
    if kind == "hard":
        theta = float(rng.uniform(0, 2 * math.pi))
        height = float(rng.uniform(*gen.lift_range))
        start = goal @ yaw_matrix(theta).T
        world.load(garment, start, scene)
        r = _Runner(world, garment)
        top = start[vertex].copy()
        top[2] = height
        # Lift, hang briefly (damps the swing like a hand does), drop.
        r.w.grasp("left", start[vertex], radius=1e-6, fallback=1e-3)
        _move(r, start[vertex], top, gen.lift_speed)
        r.step(max(1, int(gen.hang_time / world.config.time_step)))
        world.release_all()
        r.settle(gen.settle_time + 0.5, gen.settle_speed, gen.min_settle + 0.5)  # includes the fall
        v = world.vertices()
        ang = float(rng.uniform(0, 2 * math.pi))
        dist = float(rng.uniform(0, gen.translate_max))
        shift = np.array([math.cos(ang), math.sin(ang), 0.0]) * dist
        # Keep the cloth near the centre of the workspace before the translation.
        centre = np.r_[v[:, :2].mean(0), 0.0]
        v = v - centre + shift
        return v, dict(rotation=theta, vertex=vertex, lift_height=height, translation=shift[:2].tolist())
    # easy: drag a random point along the table
    world.load(garment, goal, scene)
    r = _Runner(world, garment)
    ang = float(rng.uniform(0, 2 * math.pi))
    dist = float(rng.uniform(*gen.drag_range))
    p0 = goal[vertex].copy()
    d = np.array([math.cos(ang), math.sin(ang), 0.0])
    p1 = p0 + d * dist
    lim = gen.keep_on_table
    p1[:2] = np.clip(p1[:2], -lim, lim)
    lifted0 = p0 + np.array([0, 0, gen.drag_height])
    lifted1 = np.r_[p1[:2], p0[2] + gen.drag_height]
    r.w.grasp("left", p0, radius=1e-6, fallback=1e-3)
    _move(r, p0, lifted0, gen.drag_speed)
    _move(r, lifted0, lifted1, gen.drag_speed)
    world.release_all()
    r.settle(gen.settle_time, gen.settle_speed, gen.min_settle)
    return world.vertices(), dict(vertex=vertex, drag_angle=ang, drag_distance=float(np.linalg.norm(lifted1 - lifted0)))


def _move(r: _Runner, a: np.ndarray, b: np.ndarray, speed: float) -> None:
    dt = r.w.config.time_step
    n = max(1, int(math.ceil(np.linalg.norm(b - a) / (speed * dt))))
    for k in range(1, n + 1):
        r.w.move_gripper("left", a + (b - a) * k / n)
        r.step()


def generate_tasks(
    category: str,
    kind: str,
    split: str,
    n: int,
    seed: int = 0,
    *,
    vertex_budget: int = 480,
    gen: GenerationConfig | None = None,
    goal_pose: tuple[float, float, float] = (0.0, 0.0, 0.0),
    progress: bool = False,
) -> list[Task]:
    """``n`` tasks of ``kind`` on distinct instances of ``split`` (seeded; reproducible when
    generated in a fresh process, docs/sim.md). ``progress``: a bar on stderr (a task
    costs 5-10 s)."""
    if category not in CATEGORIES:
        raise KeyError(f"unknown garment category {category!r} (known: {', '.join(CATEGORIES)})")
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, not {kind!r}")
    # Spare instances: a mesh whose canonical settling or every drop blows up is skipped
    # (one of 50 fell through the table while settling flat, measured) rather than ending
    # the whole generation.
    instances = seeds_for_split(category, split, 2 * n + 10, start=seed * 1000)
    world = SimWorld()
    tasks: list[Task] = []
    skipped: list[str] = []
    bar = None
    if progress:
        from funnels.behaviours.progress import progress_bar

        bar = progress_bar(n, f"generating {kind} {category} tasks", "task")
    try:
        for i, inst in enumerate(instances):
            if len(tasks) == n:
                break
            try:
                tasks.append(make_task(category, kind, inst, seed * 100003 + i, world=world,
                                       vertex_budget=vertex_budget, gen=gen, goal_pose=goal_pose))
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix_str(f"instance {inst}")
            except RuntimeError as exc:  # BlowUp, or a mesh pybullet loaded wrong (world.py)
                skipped.append(f"instance {inst}: {exc}")
                warnings.warn(f"{category} instance {inst} skipped: {exc}", stacklevel=2)
    finally:
        world.close()
        if bar is not None:
            bar.close()
    if len(tasks) < n:
        raise RuntimeError(f"only {len(tasks)} of {n} {category} tasks could be generated; " + "; ".join(skipped))
    return tasks


# ------------------------------------------------------------------------- task files
def save_tasks(tasks: list[Task], path: str | Path) -> Path:
    """Write tasks to an ``.npz`` task file (see the module docstring)."""
    path = Path(path)
    arrays: dict[str, np.ndarray] = {}
    meta = []
    for i, t in enumerate(tasks):
        arrays[f"{i}_vertices"] = np.asarray(t.vertices, dtype=np.float64)
        arrays[f"{i}_goal"] = np.asarray(t.goal_canonical, dtype=np.float64)
        d = asdict(t)
        d.pop("vertices")
        d.pop("goal_canonical")
        meta.append(d)
    arrays["meta"] = np.array(json.dumps({"version": 1, "tasks": meta}))
    # Generating tasks takes minutes: a missing folder must not lose them at the end, and
    # an interrupted write must not leave a file that looks whole.
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name, suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def load_tasks(path: str | Path) -> list[Task]:
    """Read a task file written by :func:`save_tasks`."""
    with np.load(Path(path), allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        out = []
        for i, d in enumerate(meta["tasks"]):
            d = dict(d)
            d["goal_pose"] = tuple(d["goal_pose"])
            out.append(Task(vertices=z[f"{i}_vertices"], goal_canonical=z[f"{i}_goal"], **d))
    return out
