"""The backend seam: the only interface skills see of a simulator or a robot.

Skills call ``observe()``, ``start(action)`` and poll the returned :class:`Motion`; they
never import a backend module. Actions are plain dataclasses in the *table frame*
(metres, x to the right of the camera image, y up the image, z up from the table top,
origin at the table centre), so the same tree runs on the sim and on two real UR5 arms.
"""

from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np


class MotionStatus(enum.Enum):
    """What a :class:`Motion` reports when polled (mirrors py_trees' statuses)."""

    RUNNING = "RUNNING"
    SUCCESS = "SUCCESS"
    FAILURE = "FAILURE"


# ----------------------------------------------------------------------------- actions
Point = tuple[float, float, float]


@dataclass(frozen=True)
class Pose2D:
    """A planar pose on the table: position (m) and heading ``theta`` (radians, CCW from +x).

    A garment at its canonical pose ``Pose2D(0, 0, 0)`` lies centred on the table with its
    top (neck, waist band) towards +y.
    """

    x: float = 0.0
    y: float = 0.0
    theta: float = 0.0

    def matrix(self) -> np.ndarray:
        """The 3x3 homogeneous transform taking garment-frame (x, y) to table (x, y)."""
        c, s = math.cos(self.theta), math.sin(self.theta)
        return np.array([[c, -s, self.x], [s, c, self.y], [0.0, 0.0, 1.0]])

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Move (N, 2) or (N, 3) garment-frame points to this pose (z unchanged)."""
        pts = np.asarray(points, dtype=np.float64)
        out = pts.copy()
        c, s = math.cos(self.theta), math.sin(self.theta)
        out[:, 0] = c * pts[:, 0] - s * pts[:, 1] + self.x
        out[:, 1] = s * pts[:, 0] + c * pts[:, 1] + self.y
        return out


@dataclass(frozen=True)
class PickPlace:
    """One arm: grasp ``pick``, lift ``lift`` m, move above ``place``, lower, release.

    ``arm`` is ``"left"``, ``"right"`` or ``"auto"`` (the backend picks the arm that reaches).
    """

    pick: Point
    place: Point
    lift: float = 0.25
    arm: str = "auto"


@dataclass(frozen=True)
class DualPickPlace:
    """Both arms at once (folding): ``left`` and ``right`` are (pick, place) pairs.

    ``speed``: the peak EE speed while holding the cloth (lift, carry, lower; m/s); None
    is the backend's ``PlanConfig.carry_speed``. The fold skills set it (``FoldParams.speed``).
    """

    left: tuple[Point, Point]
    right: tuple[Point, Point]
    lift: float = 0.15
    speed: float | None = None


@dataclass(frozen=True)
class Fling:
    """Grasp two points, lift, stretch, swing and lay the cloth down while moving.

    ``direction`` is the unit (x, y) the cloth is swung towards and laid down along;
    ``place`` is where the midpoint of the grasp line is released (None: where grasped);
    ``width`` the grasp spacing at the top (None: stretch until taut).
    """

    left: Point
    right: Point
    height: float = 0.7
    direction: tuple[float, float] = (0.0, 1.0)
    place: tuple[float, float] | None = None
    width: float | None = None


@dataclass(frozen=True)
class IronStroke:
    """The iron-holding arm presses along ``path`` (table-frame points) and back."""

    path: tuple[Point, ...]
    pressure_height: float = 0.0


@dataclass(frozen=True)
class Home:
    """Both arms to their home configuration, grippers open."""


Action = PickPlace | DualPickPlace | Fling | IronStroke | Home


# ------------------------------------------------------------------------- observation
@dataclass
class CameraModel:
    """A pinhole camera looking at the table; maps pixels to table-frame points.

    ``pose`` is the 4x4 camera-to-table transform (camera looks along its +z).
    """

    intrinsics: np.ndarray  # 3x3
    pose: np.ndarray  # 4x4 camera -> table
    width: int
    height: int

    def pixel_to_table(self, uv: np.ndarray, depth: np.ndarray | None = None) -> np.ndarray:
        """Lift pixels (N, 2) as (col, row) to table points (N, 3).

        With ``depth`` (the depth image), each pixel is lifted along its ray by the depth
        read at that pixel; without it, the ray is intersected with the table plane z=0.
        """
        uv = np.atleast_2d(np.asarray(uv, dtype=np.float64))
        fx, fy = self.intrinsics[0, 0], self.intrinsics[1, 1]
        cx, cy = self.intrinsics[0, 2], self.intrinsics[1, 2]
        rays = np.stack([(uv[:, 0] - cx) / fx, (uv[:, 1] - cy) / fy, np.ones(len(uv))], axis=1)
        rot, origin = self.pose[:3, :3], self.pose[:3, 3]
        rays_table = rays @ rot.T
        if depth is not None:
            cols = np.clip(np.round(uv[:, 0]).astype(int), 0, self.width - 1)
            rows = np.clip(np.round(uv[:, 1]).astype(int), 0, self.height - 1)
            z = depth[rows, cols].astype(np.float64)
            return origin + rays_table * z[:, None]
        t = -origin[2] / rays_table[:, 2]
        return origin + rays_table * t[:, None]

    def metres_per_pixel(self) -> float:
        """Table distance between two neighbouring pixels at the image centre."""
        c = np.array([[self.width / 2, self.height / 2], [self.width / 2 + 1, self.height / 2]])
        a, b = self.pixel_to_table(c)
        return float(np.linalg.norm(a[:2] - b[:2]))

    def table_to_pixel(self, points: np.ndarray) -> np.ndarray:
        """Project table points (N, 3) to pixels (N, 2) as (col, row), floats."""
        points = np.atleast_2d(np.asarray(points, dtype=np.float64))
        rot, origin = self.pose[:3, :3], self.pose[:3, 3]
        cam = (points - origin) @ rot
        uvw = cam @ self.intrinsics.T
        return uvw[:, :2] / uvw[:, 2:3]


@dataclass
class Observation:
    """What a backend sees. ``truth`` is privileged sim state (None on a real robot).

    ``truth`` keys on the sim: ``vertices`` (N, 3), ``goal_vertices`` (N, 3) at the goal
    pose, ``mask`` (H, W) bool, ``keypoints`` {name: (3,)}, ``category``.
    """

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32, metres along the camera's z
    camera: CameraModel
    time: float  # the backend's clock, seconds
    truth: dict[str, Any] | None = None


class PrivilegedStateMissing(RuntimeError):
    """A skill asked for sim-only truth on a backend that has none."""


def require_truth(obs: Observation, key: str, who: str) -> Any:
    """Return ``obs.truth[key]`` or fail with a message naming the skill and backend."""
    if obs.truth is None or key not in obs.truth:
        raise PrivilegedStateMissing(
            f"{who} needs the simulator's privileged state '{key}', which this backend "
            "does not provide; use a perception-based alternative on a real robot"
        )
    return obs.truth[key]


# ----------------------------------------------------------------------------- motion
class Motion(Protocol):
    """A running action. ``poll`` advances it (one tick's worth) and reports its status."""

    reason: str

    def poll(self) -> MotionStatus: ...

    def cancel(self) -> None: ...


class DoneMotion:
    """A motion that has already finished (instant actions, refused actions)."""

    def __init__(self, status: MotionStatus, reason: str = "") -> None:
        self.status = status
        self.reason = reason

    def poll(self) -> MotionStatus:
        return self.status

    def cancel(self) -> None:
        pass


# ---------------------------------------------------------------------------- backend
@runtime_checkable
class Backend(Protocol):
    """What every backend offers. ``time()`` is the clock time-based decorators read."""

    name: str

    def time(self) -> float: ...

    def advance(self, dt: float) -> None:
        """Called by the runner once per tick when no motion moved the clock."""

    def observe(self) -> Observation: ...

    def start(self, action: Action) -> Motion: ...

    def reset(self, task: Any = None) -> None: ...

    def close(self) -> None: ...


class NullBackend:
    """No world at all: a clock that advances ``tick_period`` per tick, motions that
    succeed at once. Lets generic trees run and be tested without a simulator."""

    name = "null"

    def __init__(self, *, tick_period: float = 0.1, image_size: int = 64, **_: Any) -> None:
        self.tick_period = tick_period
        self.image_size = image_size
        self._time = 0.0
        self.actions: list[Action] = []

    def time(self) -> float:
        return self._time

    def advance(self, dt: float) -> None:
        self._time += dt

    def observe(self) -> Observation:
        n = self.image_size
        k = np.array([[n, 0, n / 2], [0, n, n / 2], [0, 0, 1]], dtype=np.float64)
        pose = np.eye(4)
        pose[:3, :3] = np.diag([1.0, -1.0, -1.0])  # looking straight down
        pose[2, 3] = 1.0
        return Observation(
            rgb=np.zeros((n, n, 3), np.uint8),
            depth=np.ones((n, n), np.float32),
            camera=CameraModel(k, pose, n, n),
            time=self._time,
        )

    def start(self, action: Action) -> Motion:
        self.actions.append(action)
        return DoneMotion(MotionStatus.SUCCESS)

    def reset(self, task: Any = None) -> None:
        self._time = 0.0

    def close(self) -> None:
        pass


class SettingError(ValueError):
    """A backend setting refused before anything is built: ``path`` names it (``("world",
    "material", "friction")``), so a config file's reader can point at its line; ``known``,
    for a name the backend does not have, lists the names it does."""

    def __init__(self, path: tuple[str, ...], message: str, known: set[str] | None = None) -> None:
        super().__init__(message)
        self.path = path
        self.known = known


# --------------------------------------------------------------------------- registry
BackendFactory = Callable[..., Backend]
# name -> "module:attribute", imported only when chosen (pybullet and ur_rtde are heavy).
_BACKENDS: dict[str, str | BackendFactory] = {
    "null": NullBackend,
    "sim": "funnels.robots.sim.backend:SimBackend",
    "ur5": "funnels.robots.ur5.backend:UR5Backend",
    "ur5-sim": "funnels.robots.ur5.sim_cell:SimulatedCellBackend",  # the UR5 code on simulated arms
}


def register_backend(name: str, factory: str | BackendFactory) -> None:
    """Make ``--backend name`` build ``factory(**config)`` (a callable or "module:attr")."""
    _BACKENDS[name] = factory


def backend_names() -> list[str]:
    return sorted(_BACKENDS)


def make_backend(name: str, config: dict[str, Any] | None = None) -> Backend:
    """Build the backend called ``name`` with keyword ``config``.

    Raises ``KeyError`` naming the known backends when ``name`` is unknown.
    """
    if name not in _BACKENDS:
        raise KeyError(f"unknown backend '{name}' (known: {', '.join(backend_names())})")
    factory = _BACKENDS[name]
    if isinstance(factory, str):
        import importlib

        module, _, attr = factory.partition(":")
        factory = getattr(importlib.import_module(module), attr)
    return factory(**(config or {}))


class WallClock:
    """Real time, for backends that drive hardware."""

    def __init__(self) -> None:
        self._t0 = time.monotonic()

    def time(self) -> float:
        return time.monotonic() - self._t0


def unit(v: tuple[float, float]) -> tuple[float, float]:
    n = math.hypot(*v)
    return (v[0] / n, v[1] / n) if n > 0 else (0.0, 1.0)
