"""Primitive geometry: each Action becomes timed end-effector paths for both arms.

Pure functions (no simulator, no robot): the sim backend and the real UR5 backend both
execute these plans, so a fling or a pick&place has one definition. A :class:`Plan` is
a list of waypoints per arm (time, xyz) with the interpolation of each segment, and the
gripper events (close at a grasp point, open). Every plan starts at the arms' current
EE positions and ends with both arms at home, so the camera sees the cloth unoccluded.

Fling (after FlingBot / the public implementation): grasp two points, lift to ``height``
with the grasp line centred ``lay_travel`` beyond ``place`` (along ``direction``),
stretch to ``width``, swing ``swing`` m further forward, then pull back and down to
``release_height`` in one move that ends at ``place`` still moving, release, and follow
through. The hanging cloth trails behind the pull-back and lands extending from the
release line towards ``direction`` (measured in the sim).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from .base import Action, DualPickPlace, Fling, Home, IronStroke, PickPlace, SettingError, unit

ARMS = ("left", "right")


@dataclass
class PlanConfig:
    """Speeds and clearances of the primitives (m, m/s, s).

    Attributes:
        travel_speed: free moves with nothing grasped.
        carry_speed: moves while holding cloth (pick&place).
        lift_speed: fling lift.
        approach: height above a grasp point the arm comes down from.
        release_height: EE height above the place point at release (pick&place).
        fling_swing: forward swing distance of the fling.
        fling_swing_time: duration of the forward swing (~0.8 m/s as in the paper).
        fling_lay_travel: how far back the lay-down moves along -direction.
        fling_lay_time: duration of the back-and-down lay-down.
        fling_release_height: EE height at release.
        fling_width: grasp spacing at the top when the action does not give one.
        fling_max_width: the widest spread the arms are asked for.
        stretch_time: duration of the spread to width at the top.
        follow_through: distance moved on after a fling release.
        iron_speed: EE speed along an ironing stroke.
        iron_height: EE height above the iron's sole (the iron's height).
        grasp_dwell: time spent closed at the grasp point before lifting.
        fold_carry_profile: how a two-arm pick&place (a fold) moves while holding:
            ``"cruise"``, one move through the two corners (rounded, ``fold_carry_blend``)
            at the speed after a ``fold_carry_ramp`` start, the way a robot's blended
            linear moves go; ``"smooth"``, lift, carry and lower each from rest to rest,
            peaking at the speed (mean 1/1.5 of it). On 16 funnelled hard shirts side by
            side both folded 15 (mean R_unf 0.093 / 0.096) and the cruise took 0.75x the
            physics steps (bench/fold_speed.py, session 23).
        fold_carry_blend: corner radius of the cruise (m), at most half either side.
        fold_carry_ramp: the cruise's time from rest to its speed and back (s).
        pick_place_carry_profile: the same for a one-arm pick&place (the funnel's
            corrections): ``"smooth"`` or ``"cruise"`` (with the fold's blend and ramp).
    """

    travel_speed: float = 0.6
    carry_speed: float = 0.2
    lift_speed: float = 0.6
    approach: float = 0.08
    release_height: float = 0.02
    fling_swing: float = 0.15  # more puts the lift out of the UR5s' reach at 0.7 m (measured)
    fling_swing_time: float = 0.3
    fling_lay_travel: float = 0.05
    fling_lay_time: float = 0.9
    fling_release_height: float = 0.1
    fling_width: float = 0.45
    fling_max_width: float = 0.6
    stretch_time: float = 0.3
    follow_through: float = 0.06
    iron_speed: float = 0.2
    iron_height: float = 0.06
    grasp_dwell: float = 0.05
    min_segment_time: float = 0.05
    fold_carry_profile: str = "cruise"
    fold_carry_blend: float = 0.04
    fold_carry_ramp: float = 0.2
    pick_place_carry_profile: str = "smooth"

    def __post_init__(self) -> None:
        for name in ("fold_carry_profile", "pick_place_carry_profile"):
            if getattr(self, name) not in ("smooth", "cruise"):
                raise SettingError((name,), f"expected 'smooth' or 'cruise', got {getattr(self, name)!r}")
        if not self.fold_carry_ramp > 0:
            raise SettingError(("fold_carry_ramp",), f"expected a time > 0 (s), got {self.fold_carry_ramp!r}")


@dataclass(frozen=True)
class GripperEvent:
    """Close (grasp at ``point``) or open one arm's gripper at time ``t``."""

    t: float
    arm: str
    close: bool
    point: tuple[float, float, float] | None = None


@dataclass
class ArmPath:
    """Waypoints of one arm: ``times`` (K,), ``points`` (K, 3); ``modes[k]`` is the
    interpolation of segment k -> k+1: ``"smooth"`` (zero speed at both ends),
    ``"ease_in"`` (from rest to its mean speed: a move that must not stop at its end, like
    a fling's lay-down), ``"ease_out"`` (the reverse) or ``"linear"`` (constant speed)."""

    times: list[float] = field(default_factory=list)
    points: list[np.ndarray] = field(default_factory=list)
    modes: list[str] = field(default_factory=list)

    def add(self, t: float, p: np.ndarray, mode: str = "smooth") -> None:
        if self.times:
            self.modes.append(mode)
        self.times.append(float(t))
        self.points.append(np.asarray(p, dtype=np.float64).copy())

    def at(self, t: float) -> np.ndarray:
        """Position at time ``t`` (held at the ends)."""
        ts = self.times
        if t <= ts[0]:
            return self.points[0].copy()
        if t >= ts[-1]:
            return self.points[-1].copy()
        k = int(np.searchsorted(ts, t, side="right")) - 1
        k = min(k, len(ts) - 2)
        s = (t - ts[k]) / max(ts[k + 1] - ts[k], 1e-9)
        mode = self.modes[k]
        if mode == "smooth":
            s = s * s * (3 - 2 * s)
        elif mode == "ease_in":  # starts at rest, ends at the mean speed (still moving)
            s = s * s * (2 - s)
        elif mode == "ease_out":  # starts at its mean speed, ends at rest
            s = s + s * s - s * s * s
        return self.points[k] + (self.points[k + 1] - self.points[k]) * s


@dataclass
class Plan:
    """Both arms' EE paths and gripper events for one action.

    ``phases`` names time spans (for logs and the sim's stretch/settle logic);
    ``holder`` is the arm that carries a tool (ironing) or None.
    """

    action: Action
    paths: dict[str, ArmPath]
    events: list[GripperEvent]
    duration: float
    phases: list[tuple[float, float, str]] = field(default_factory=list)
    tool: str | None = None
    tool_arm: str | None = None

    def positions(self, t: float) -> dict[str, np.ndarray]:
        return {a: p.at(t) for a, p in self.paths.items()}

    def sample(self, dt: float) -> tuple[np.ndarray, dict[str, np.ndarray]]:
        """Times (T,) every ``dt`` (plus every waypoint) and EE positions (T, 3) per arm."""
        ts = set(np.arange(0.0, self.duration, dt).round(9).tolist())
        for p in self.paths.values():
            ts.update(round(t, 9) for t in p.times)
        ts.add(round(self.duration, 9))
        times = np.array(sorted(ts))
        return times, {a: np.array([p.at(t) for t in times]) for a, p in self.paths.items()}

    def phase_at(self, t: float) -> str:
        for t0, t1, name in self.phases:
            if t0 <= t < t1:
                return name
        return "done"


class _Builder:
    """Appends moves to both arms in lock-step or one arm at a time."""

    def __init__(self, start: dict[str, np.ndarray], cfg: PlanConfig) -> None:
        self.cfg = cfg
        self.t = 0.0
        self.paths = {a: ArmPath() for a in ARMS}
        for a in ARMS:
            self.paths[a].add(0.0, start[a])
        self.events: list[GripperEvent] = []
        self.phases: list[tuple[float, float, str]] = []

    def pos(self, arm: str) -> np.ndarray:
        return self.paths[arm].points[-1]

    def move(self, targets: dict[str, np.ndarray], *, speed: float | None = None,
             duration: float | None = None, mode: str = "smooth", phase: str = "") -> None:
        """Move the named arms to their targets together; the others hold still."""
        if duration is None:
            dist = max(float(np.linalg.norm(np.asarray(p) - self.pos(a))) for a, p in targets.items())
            # Smooth segments peak at 1.5x their mean speed: keep the peak at ``speed``.
            factor = {"smooth": 1.5, "ease_in": 1.34}.get(mode, 1.0)
            duration = factor * dist / (speed or self.cfg.travel_speed)
        duration = max(duration, self.cfg.min_segment_time)
        t1 = self.t + duration
        for a in ARMS:
            self.paths[a].add(t1, targets.get(a, self.pos(a)), mode)
        if phase:
            self.phases.append((self.t, t1, phase))
        self.t = t1

    def wait(self, duration: float, phase: str = "") -> None:
        self.move({a: self.pos(a) for a in ARMS}, duration=duration, phase=phase)

    def grip(self, arm: str, close: bool, point: np.ndarray | None = None) -> None:
        pt = None if point is None else tuple(float(v) for v in point)
        self.events.append(GripperEvent(self.t, arm, close, pt))

    def build(self, action: Action, **kw) -> Plan:
        return Plan(action, self.paths, self.events, self.t, self.phases, **kw)


def _p(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


HOME_TOLERANCE = 0.01  # m: an EE farther than this from its home position is away from home


def away_from_home(start: dict[str, np.ndarray], home: dict[str, np.ndarray]) -> bool:
    """Whether an arm's EE is away from its home position (where a failed motion stopped):
    then a plan that cannot start from there may go ``via_home``."""
    return max(float(np.linalg.norm(np.asarray(start[a]) - home[a])) for a in home) > HOME_TOLERANCE


def plan_action(
    action: Action,
    start: dict[str, np.ndarray],
    home: dict[str, np.ndarray],
    cfg: PlanConfig | None = None,
    *,
    arm: str | None = None,
    via_home: bool = False,
) -> Plan:
    """Plan ``action`` from the arms' current EE positions ``start``.

    ``arm`` overrides a PickPlace's ``"auto"`` (the backend picks it by reachability).
    ``via_home``: both arms first move home (phase "recover"), and the action is planned
    from there; the backends ask for it when a plan cannot start from where a failed
    motion left the arms.
    """
    cfg = cfg or PlanConfig()
    if via_home and not isinstance(action, Home):
        return _after_recovery(plan_action(action, home, home, cfg, arm=arm), start, home, cfg)
    if isinstance(action, PickPlace):
        return plan_pick_place(action, start, home, cfg, arm=arm or action.arm)
    if isinstance(action, DualPickPlace):
        return plan_dual_pick_place(action, start, home, cfg)
    if isinstance(action, Fling):
        return plan_fling(action, start, home, cfg)
    if isinstance(action, IronStroke):
        return plan_iron(action, start, home, cfg, arm=arm or "right")
    if isinstance(action, Home):
        b = _Builder(start, cfg)
        b.move(home, phase="home")
        return b.build(action)
    raise TypeError(f"no plan for action {action!r}")


def _after_recovery(plan: Plan, start: dict[str, np.ndarray], home: dict[str, np.ndarray], cfg: PlanConfig) -> Plan:
    """``plan`` (which starts at ``home``) after a move of both arms from ``start`` home."""
    b = _Builder(start, cfg)
    b.move(home, phase="recover")
    d = b.t
    paths = {}
    for a, path in plan.paths.items():
        moved = b.paths[a]
        for t, p, mode in zip(path.times[1:], path.points[1:], path.modes):
            moved.add(t + d, p, mode)
        paths[a] = moved
    events = [dataclasses.replace(e, t=e.t + d) for e in plan.events]
    phases = [(0.0, d, "recover")] + [(t0 + d, t1 + d, name) for t0, t1, name in plan.phases]
    return dataclasses.replace(plan, paths=paths, events=events, duration=plan.duration + d, phases=phases)


PICK_PLACE_PHASES = ("approach", "descend", "grasp", "lift", "carry", "lower", "release", "retreat", "home")


def _pick_and_place(b: _Builder, moves: dict[str, tuple[np.ndarray, np.ndarray]], lift: float,
                    carry_speed: float, cruise: bool = False) -> None:
    cfg = b.cfg
    up = np.array([0.0, 0.0, 1.0])
    b.move({a: pk + up * cfg.approach for a, (pk, _) in moves.items()}, phase="approach")
    b.move({a: pk for a, (pk, _) in moves.items()}, speed=carry_speed, phase="descend")
    for a, (pk, _) in moves.items():
        b.grip(a, True, pk)
    b.wait(cfg.grasp_dwell, phase="grasp")
    corners = {a: [pk + up * lift, pl + up * lift, pl + up * cfg.release_height] for a, (pk, pl) in moves.items()}
    if cruise:
        _cruise(b, corners, carry_speed, ("lift", "carry", "lower"))
    else:
        for k, phase in enumerate(("lift", "carry", "lower")):
            b.move({a: c[k] for a, c in corners.items()}, speed=carry_speed, phase=phase)
    for a in moves:
        b.grip(a, False)
    b.wait(cfg.grasp_dwell, phase="release")
    b.move({a: b.pos(a) + up * cfg.approach for a in moves}, phase="retreat")


def _cruise(b: _Builder, corners: dict[str, list[np.ndarray]], speed: float, phases: tuple[str, ...],
            dt: float = 0.02) -> None:
    """The arms from where they are through ``corners`` in one move: each arm's polyline
    with its corners rounded (quadratic Bezier, ``fold_carry_blend``), timed by a
    trapezoidal speed profile along the longest arm's arc (the others keep the same fraction
    of theirs), sampled every ``dt`` as linear segments. A robot's blended linear moves
    (moveL with a blend radius) go the same way; by hand because neither pinocchio nor
    numpy times a path."""
    cfg = b.cfg
    curves, lengths, marks = {}, {}, {}
    for a, pts in corners.items():
        poly = [b.pos(a), *[np.asarray(p, dtype=np.float64) for p in pts]]
        dense = [poly[0]]
        ends = []  # arc index where each straight piece ends (phase boundaries)
        for k in range(1, len(poly)):
            p0, p1 = dense[-1], poly[k]
            if k < len(poly) - 1:  # round the corner at p1
                r = min(cfg.fold_carry_blend, 0.5 * np.linalg.norm(poly[k] - poly[k - 1]),
                        0.5 * np.linalg.norm(poly[k + 1] - poly[k]))
                u_in, u_out = _direction(poly[k] - poly[k - 1]), _direction(poly[k + 1] - poly[k])
                a0, a1 = p1 - u_in * r, p1 + u_out * r
                dense += list(np.linspace(p0, a0, 20)[1:])
                ends.append(len(dense) + 9)  # the corner's middle
                w = np.linspace(0.0, 1.0, 21)[1:, None]
                dense += list((1 - w) ** 2 * a0 + 2 * w * (1 - w) * p1 + w ** 2 * a1)
            else:
                dense += list(np.linspace(p0, p1, 20)[1:])
                ends.append(len(dense) - 1)
        dense = np.array(dense)
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
        curves[a], lengths[a], marks[a] = (dense, arc), arc[-1], [arc[min(e, len(arc) - 1)] for e in ends]
    longest = max(lengths, key=lengths.get)
    total, v, ramp = lengths[longest], speed, cfg.fold_carry_ramp
    if total < 1e-6:  # nothing to move (a zero lift onto the pick point): hold still
        for phase in phases:
            b.wait(cfg.min_segment_time, phase=phase)
        return
    if total < v * ramp:  # too short to reach the speed: a triangle
        ramp = math.sqrt(total * ramp / v)
        v = total / ramp
    duration = max(total / v + ramp, cfg.min_segment_time)

    def travelled(t: float) -> float:  # along the longest arc, trapezoidal speed
        acc = v / ramp
        if t < ramp:
            return 0.5 * acc * t * t
        if t > duration - ramp:
            return total - 0.5 * acc * (duration - t) ** 2
        return 0.5 * v * ramp + v * (t - ramp)

    t0 = b.t
    times = [*np.arange(dt, duration, dt), duration]
    for t in times:
        f = min(travelled(t) / total, 1.0)
        for a in ARMS:
            if a in curves:
                dense, arc = curves[a]
                p = np.array([np.interp(f * lengths[a], arc, dense[:, j]) for j in range(3)])
            else:
                p = b.pos(a)
            b.paths[a].add(t0 + t, p, "linear")
    start = t0
    for phase, mark in zip(phases, marks[longest]):
        # the time the longest arm passes the mark, from the profile (bisection)
        lo, hi = 0.0, duration
        for _ in range(40):
            mid = (lo + hi) / 2
            lo, hi = (mid, hi) if travelled(mid) < mark else (lo, mid)
        end = t0 + hi if phase != phases[-1] else t0 + duration
        b.phases.append((start, end, phase))
        start = end
    b.t = t0 + duration


def _direction(v: np.ndarray) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v / n if n > 1e-9 else np.zeros(3)


def plan_pick_place(a: PickPlace, start, home, cfg: PlanConfig, *, arm: str) -> Plan:
    """One arm: above pick, down, grasp, lift, carry, lower, release, retreat, home."""
    if arm not in ARMS:
        raise ValueError(f"PickPlace needs arm 'left' or 'right' here, got {arm!r}")
    b = _Builder(start, cfg)
    _pick_and_place(b, {arm: (_p(a.pick), _p(a.place))}, a.lift, cfg.carry_speed,
                    cruise=cfg.pick_place_carry_profile == "cruise")
    b.move(home, phase="home")
    return b.build(a)


def plan_dual_pick_place(a: DualPickPlace, start, home, cfg: PlanConfig) -> Plan:
    """Both arms pick and place at once (a fold)."""
    b = _Builder(start, cfg)
    _pick_and_place(b, {"left": (_p(a.left[0]), _p(a.left[1])), "right": (_p(a.right[0]), _p(a.right[1]))}, a.lift,
                    cfg.carry_speed if a.speed is None else a.speed, cruise=cfg.fold_carry_profile == "cruise")
    b.move(home, phase="home")
    return b.build(a)


def fling_frame(a: Fling) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(direction d, grasp-line axis n from left to right grasp, release midpoint) in xy."""
    d = np.array(unit(a.direction))
    # n is d rotated -90 deg (so the left arm is on the left looking along d) ...
    n = np.array([d[1], -d[0]])
    left, right = _p(a.left)[:2], _p(a.right)[:2]
    # ... unless the grasps say otherwise: keep each grasp on its own side.
    if np.dot(right - left, n) < 0:
        n = -n
    mid = (left + right) / 2 if a.place is None else _p(a.place)[:2]
    return d, n, mid


def plan_fling(a: Fling, start, home, cfg: PlanConfig) -> Plan:
    """Grasp, lift, stretch, swing, lay down while moving, release, follow through, home."""
    b = _Builder(start, cfg)
    up = np.array([0.0, 0.0, 1.0])
    gl, gr = _p(a.left), _p(a.right)
    d, n, place = fling_frame(a)
    width = min(a.width if a.width is not None else cfg.fling_width, cfg.fling_max_width)
    b.move({"left": gl + up * cfg.approach, "right": gr + up * cfg.approach}, phase="approach")
    b.move({"left": gl, "right": gr}, speed=cfg.carry_speed, phase="descend")
    b.grip("left", True, gl)
    b.grip("right", True, gr)
    b.wait(cfg.grasp_dwell, phase="grasp")

    def line(centre_xy: np.ndarray, z: float, w: float) -> dict[str, np.ndarray]:
        return {
            "left": np.r_[centre_xy - n * w / 2, z],
            "right": np.r_[centre_xy + n * w / 2, z],
        }

    # Measured: with these speeds the hanging cloth trails behind the lay-down move and
    # is laid on the table behind the grippers. So swing forward (+d) first, then lay
    # down moving back (-d), ending at ``place``: the cloth lands on the +d side.
    top = place + d * cfg.fling_lay_travel
    w0 = float(np.linalg.norm(gr[:2] - gl[:2]))
    lift_w = min(max(w0, 0.1), width)  # don't spread while lifting; keep the grasp safe
    b.move(line(top, a.height, lift_w), speed=cfg.lift_speed, phase="lift")
    b.move(line(top, a.height, width), duration=cfg.stretch_time, phase="stretch")
    b.move(line(top + d * cfg.fling_swing, a.height, width), duration=cfg.fling_swing_time, phase="swing")
    # Back and down in one straight move that does not stop at the release.
    b.move(line(place, cfg.fling_release_height, width), duration=cfg.fling_lay_time, mode="ease_in", phase="lay")
    b.grip("left", False)
    b.grip("right", False)
    lay = line(place, cfg.fling_release_height, width)["left"] - line(top + d * cfg.fling_swing, a.height, width)["left"]
    speed = float(np.linalg.norm(lay)) / cfg.fling_lay_time  # the lay-down's end speed
    b.move(line(place - d * cfg.follow_through, cfg.fling_release_height + 0.03, width),
           duration=max(cfg.follow_through / max(speed, 1e-3), 0.05), mode="ease_out", phase="follow")
    b.move(home, phase="home")
    return b.build(a)


def plan_iron(a: IronStroke, start, home, cfg: PlanConfig, *, arm: str) -> Plan:
    """The iron arm presses along ``path`` and back; the other arm stays home."""
    if len(a.path) < 2:
        raise ValueError("IronStroke.path needs at least two points")
    b = _Builder(start, cfg)
    up = np.array([0.0, 0.0, 1.0])
    pts = [_p(p) + up * (cfg.iron_height - a.pressure_height) for p in a.path]
    b.move({arm: pts[0] + up * cfg.approach}, phase="approach")
    b.move({arm: pts[0]}, speed=cfg.iron_speed, phase="press")
    for p in pts[1:] + pts[-2::-1]:
        b.move({arm: p}, speed=cfg.iron_speed, mode="smooth", phase="stroke")
    b.move({arm: pts[0] + up * cfg.approach}, speed=cfg.iron_speed, phase="lift")
    b.move(home, phase="home")
    return b.build(a, tool="iron", tool_arm=arm)
