"""The UR5 backend: two real (or simulated) UR5 arms, a top-down RGB-D camera.

``start(action)`` runs the same pipeline as the sim backend up to the point where
something moves:

1. read both arms (every arm must be connected, not stopped, and where the model says:
   forward kinematics of its reported joints through the calibration must land within
   ``motion.max_model_error_m`` of the TCP the controller reports);
2. plan the action with :func:`funnels.robots.plans.plan_action` from the arms' EE
   positions;
3. check the sampled plan with :class:`funnels.robots.kinematics.DualArm` (reach, joint
   limits, top-down tilt, workspace, table, arm-arm clearance). A refused plan fails its
   Motion with the reason; nothing is sent;
4. compile it into steps (:func:`compile_plan`): one ``moveL`` path per arm per step,
   speeds from the plan's timing, scaled down uniformly over both arms where a cap
   (TCP speed, TCP acceleration, joint speed) would be exceeded so the arms keep the
   relative timing the clearance check assumed; gripper steps between them. A gripper
   the driver reports closed (a failed motion stops the arms holding what they hold) is
   opened first, before anything moves: every plan grasps and lets go within itself, and
   a gripper closed already would neither grasp at the pick nor let go of what it holds.

The :class:`UR5Motion` polls both drivers. A protective or emergency stop, a lost
connection, a driver error or a step running past ``timeout_factor * expected +
timeout_margin_s`` fails the Motion with the reason and stops both arms; any exception
(Ctrl-C included) stops both arms and propagates. ``close()`` (also on exit, and by the
context manager) stops and disconnects everything.

``dry_run=True`` connects to no arm: it plans, checks and compiles every motion exactly
as above, then replays the checked joint trajectories on the backend's clock and
reports them to the log (``log.arms``), so a tree can be rehearsed against the real
calibration and camera before the arms are trusted with it.
"""

from __future__ import annotations

import atexit
import math
import sys
import time
import weakref
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ..base import Action, DoneMotion, MotionStatus, Observation, PickPlace, WallClock
from .calibration import Calibration, CalibrationError, require_calibration
from .camera import CalibratedCamera, CameraError, FrameSource, intrinsics_change, open_source
from .config import UR5Config, config_from_node, load_config
from .driver import (
    AddressGuard,
    ArmDriver,
    ArmState,
    DriverError,
    Limits,
    Waypoint,
    matrix_to_pose,
    model_base_pose,
    placed_kinematics,
)

ARMS = ("left", "right")
_MIN_SPEED = 0.005  # m/s: slower "moves" are rounding, not intent


# ------------------------------------------------------------------------- drivers
def make_driver(
    arm: str, cfg: UR5Config, guard: AddressGuard, *, clock: Callable[[], float] | None = None,
    initial_q: Sequence[float] | None = None, **factories: Any,
) -> ArmDriver:
    """The driver a config's ``arms.<arm>.driver`` section names (not yet connected).

    Args:
        arm: ``"left"`` / ``"right"``.
        cfg: the robot config.
        guard: the address guard every driver checks before it connects.
        clock: monotonic seconds (tests inject a fake one).
        initial_q: the simulated arm's starting joints.
        factories: ``control_factory``, ``receive_factory``, ``io_factory``,
            ``socket_factory`` for the ur_rtde driver (tests inject fakes).
    """
    a = getattr(cfg.arms, arm)
    clk = clock or time.monotonic
    limits = cfg.limits.limits()
    if a.driver.type == "rtde":
        from .rtde_driver import RTDEArmDriver, make_gripper

        gripper = make_gripper(a.gripper, a.host, guard, io_factory=factories.get("io_factory"),
                               socket_factory=factories.get("socket_factory"), clock=clk)
        return RTDEArmDriver(arm, a.host, limits=limits, tcp_offset=a.tcp_offset, gripper=gripper, guard=guard,
                             frequency=a.driver.frequency, control_factory=factories.get("control_factory"),
                             receive_factory=factories.get("receive_factory"), clock=clk)
    if a.driver.type == "sim":
        from .sim_driver import SimArmDriver

        return SimArmDriver(arm, a.host, limits=limits, guard=guard, clock=clk, step=a.driver.step,
                            initial_q=initial_q, tool_length=a.tcp_offset[2],
                            drop_connection_after=a.driver.drop_connection_after,
                            protective_stop_after=a.driver.protective_stop_after,
                            gripper_time=None if a.gripper.type == "none" else _gripper_time(a.gripper))
    raise ValueError(f"unknown driver type {a.driver.type!r}")


def _gripper_time(g: Any) -> float:
    """How long a gripper command is expected to take (s)."""
    if g.type == "digital_output":
        return float(g.settle_s)
    if g.type == "robotiq":
        return 0.6  # a 2F-85 closes fully in ~0.6 s at full speed
    return 0.0


# ----------------------------------------------------------------------- compiling
@dataclass
class MoveStep:
    """Both arms move along their paths at once (an arm without a path holds still).

    Attributes:
        paths: arm -> waypoints in its controller base frame.
        events: arm -> [(waypoint index, close)]: gripper commands fired while moving,
            once the arm has passed that waypoint (a fling's release).
        t0, t1: the plan-time interval this step covers.
        expected: seconds it should take at the scaled speeds.
    """

    paths: dict[str, list[Waypoint]]
    events: dict[str, list[tuple[int, bool]]]
    t0: float
    t1: float
    expected: float

    def describe(self) -> str:
        return f"move over plan time {self.t0:.2f}-{self.t1:.2f} s"


@dataclass
class GripperStep:
    """Grippers close or open with the arms at rest; the step waits for them."""

    commands: dict[str, bool]
    t: float
    expected: float

    def describe(self) -> str:
        what = ", ".join(f"{arm} {'close' if c else 'open'}" for arm, c in self.commands.items())
        return f"gripper {what} at plan time {self.t:.2f} s"


@dataclass
class WaitStep:
    """Nothing moves for ``expected`` seconds (a plan's dwell)."""

    t0: float
    t1: float
    expected: float

    def describe(self) -> str:
        return f"wait {self.expected:.2f} s"


Step = MoveStep | GripperStep | WaitStep


def _segment_time(length: float, speed: float, accel: float) -> float:
    """Duration of a rest-to-rest move of ``length`` with a trapezoidal profile."""
    if length <= 0:
        return 0.0
    if length >= speed * speed / accel:
        return length / speed + speed / accel
    return 2.0 * math.sqrt(length / accel)


@dataclass
class SegmentProfile:
    """How one arm moves over one plan segment, measured from the plan's interpolation.

    Attributes:
        length: straight-line length (m); the path between waypoints is a line.
        peak_speed / peak_acceleration: the largest speed and acceleration on it.
        rest_start / rest_end: whether the arm is at rest at either end.
    """

    length: float
    peak_speed: float
    peak_acceleration: float
    rest_start: bool
    rest_end: bool


def segment_profile(path: Any, t0: float, t1: float, n: int = 48) -> SegmentProfile:
    """Measure a segment of an :class:`funnels.robots.plans.ArmPath` by sampling ``at``.

    Measuring (rather than knowing the plan's mode names) keeps this right for any
    interpolation the plans use.
    """
    dt = max(t1 - t0, 1e-9)
    ts = np.linspace(t0, t1, n + 1)
    ps = np.array([path.at(t) for t in ts])
    length = float(np.linalg.norm(ps[-1] - ps[0]))
    if length < 1e-6:
        return SegmentProfile(0.0, 0.0, 0.0, True, True)
    h = dt / n
    v = np.linalg.norm(np.diff(ps, axis=0), axis=1) / h
    a = np.abs(np.diff(v)) / h if len(v) > 1 else np.zeros(1)
    mean = length / dt
    # The first/last sample interval of a curve starting at rest has speed ~ O(1/n) of the mean.
    rest = 4.0 / n * mean
    return SegmentProfile(length, float(v.max()), float(a.max()) if len(a) else 0.0,
                          bool(v[0] < rest), bool(v[-1] < rest))


def compile_plan(
    plan: Any,
    times: np.ndarray,
    q: Mapping[str, np.ndarray],
    arms: Mapping[str, Any],
    limits: Limits,
    *,
    blend_radius: float,
    gripper_times: Mapping[str, float],
) -> list[Step]:
    """Turn a checked plan into steps of controller commands.

    Each plan segment gets, per arm, the speed and acceleration its interpolation peaks
    at; then one factor ``f >= 1`` per segment, the largest any arm needs to respect the
    TCP speed and acceleration caps and the joint speed cap, scales every arm's speed by
    ``1/f`` and acceleration by ``1/f**2``: that stretches the segment's duration by
    exactly ``f`` for all arms, so they stay in the relative timing the clearance check
    assumed. The arms stop where the plan comes to rest; there a step ends and both arms
    are resynchronised. Where the plan keeps moving through a waypoint the waypoint is
    blended, and a gripper event there fires in flight (a fling's release).

    Args:
        plan: a :class:`funnels.robots.plans.Plan`.
        times: the sample times the plan was checked at (every waypoint time among them).
        q: arm -> checked joint trajectory (T, 6) at ``times``.
        arms: arm -> object with ``fk(q) -> (position, rotation)`` in the table frame
            (the kinematics model) and ``controller_base`` (4x4 controller base -> table).
        limits: the caps.
        blend_radius: blend where the plan does not stop.
        gripper_times: arm -> expected gripper duration (s).

    Returns:
        The steps, in order.
    """
    names = [a for a in ARMS if a in plan.paths]
    wt = np.asarray(plan.paths[names[0]].times, dtype=np.float64)
    for a in names[1:]:
        if len(plan.paths[a].times) != len(wt) or not np.allclose(plan.paths[a].times, wt):
            raise ValueError("the plan's arms have different waypoint times (plans move the arms in lock-step)")
    K = len(wt)

    def sample_index(t: float) -> int:
        i = int(np.searchsorted(times, t - 1e-7))
        if i >= len(times) or abs(times[i] - t) > 1e-6:
            raise ValueError(f"plan waypoint time {t} is not among the checked samples")
        return i

    idx = [sample_index(t) for t in wt]
    points = {a: [np.asarray(p, float) for p in plan.paths[a].points] for a in names}
    # Controller-frame poses of every waypoint: position from the plan, orientation from
    # the checked IK solution there (so the controller's IK lands on the checked branch).
    poses: dict[str, list[tuple[float, ...]]] = {}
    for a in names:
        base = np.asarray(arms[a].controller_base, float)
        inv = np.linalg.inv(base)
        out = []
        for k in range(K):
            _, rot = arms[a].fk(q[a][idx[k]])
            t = np.eye(4)
            t[:3, :3] = base[:3, :3].T @ rot
            t[:3, 3] = inv[:3, :3] @ points[a][k] + inv[:3, 3]
            out.append(tuple(float(v) for v in matrix_to_pose(t)))
        poses[a] = out

    prof = {a: [segment_profile(plan.paths[a], wt[k], wt[k + 1]) for k in range(K - 1)] for a in names}
    speed = {a: [0.0] * (K - 1) for a in names}
    acc = {a: [0.0] * (K - 1) for a in names}
    seg_time: list[float] = []
    for k in range(K - 1):
        dt = max(wt[k + 1] - wt[k], 1e-6)
        f = 1.0
        for a in names:
            pr = prof[a][k]
            if pr.length <= 0:
                continue
            f = max(f, pr.peak_speed / limits.tcp_speed, math.sqrt(pr.peak_acceleration / limits.tcp_acceleration))
            # Joint rate per metre along the segment (checked samples) against the joint cap.
            qs = q[a][idx[k]: idx[k + 1] + 1]
            ps = np.array([plan.paths[a].at(t) for t in times[idx[k]: idx[k + 1] + 1]])
            if len(qs) > 1:
                dq = np.abs(np.diff(qs, axis=0)).max(axis=1)
                dp = np.linalg.norm(np.diff(ps, axis=0), axis=1)
                rate = float(np.max(np.where(dp > 1e-6, dq / np.maximum(dp, 1e-6), 0.0)))
                f = max(f, pr.peak_speed * rate / limits.joint_speed)
        durations = [dt * f]
        for a in names:
            pr = prof[a][k]
            if pr.length <= 0:
                continue
            speed[a][k] = min(max(pr.peak_speed / f, _MIN_SPEED), limits.tcp_speed)
            # A constant-speed segment still needs acceleration at its ends and blends.
            acc[a][k] = min(max(pr.peak_acceleration / f**2, 0.25 * limits.tcp_acceleration), limits.tcp_acceleration)
            durations.append(_segment_time(pr.length, speed[a][k], acc[a][k]) if pr.rest_start and pr.rest_end
                             else pr.length / speed[a][k])
        seg_time.append(max(durations))

    def stops_at(m: int) -> bool:
        """Whether the arms come to rest at waypoint m (an arm holding still there does
        not count: it neither stops nor starts)."""
        if m <= 0 or m >= K - 1:
            return True
        before = [prof[a][m - 1] for a in names if prof[a][m - 1].length > 0]
        after = [prof[a][m] for a in names if prof[a][m].length > 0]
        return any(p.rest_end for p in before) or any(p.rest_start for p in after) or not before or not after

    events_at: dict[int, list[Any]] = {}
    for ev in plan.events:
        events_at.setdefault(int(np.argmin(np.abs(wt - ev.t))), []).append(ev)

    def gripper_step(m: int) -> GripperStep:
        cmds = {ev.arm: bool(ev.close) for ev in events_at[m]}
        return GripperStep(cmds, float(wt[m]), max(gripper_times.get(a, 0.5) for a in cmds))

    steps: list[Step] = []
    if 0 in events_at:
        steps.append(gripper_step(0))
    k = 0
    while k < K - 1:
        j = k + 1
        while not stops_at(j):
            j += 1
        moving = [a for a in names if sum(p.length for p in prof[a][k:j]) > 5e-4]
        if not moving:
            steps.append(WaitStep(float(wt[k]), float(wt[j]), float(sum(seg_time[k:j]))))
        else:
            paths: dict[str, list[Waypoint]] = {}
            inflight: dict[str, list[tuple[int, bool]]] = {}
            for a in moving:
                wps: list[Waypoint] = []
                for m in range(k + 1, j + 1):
                    if not (prof[a][m - 1].length <= 5e-4 and m < j):  # else it holds still here
                        blend = blend_radius if m < j else 0.0  # inside a step the plan keeps moving
                        wps.append(Waypoint(poses[a][m], speed[a][m - 1] or _MIN_SPEED, acc[a][m - 1] or
                                            0.25 * limits.tcp_acceleration, blend))
                    if m < j:
                        # Fired once the arm has passed its latest waypoint (-1: at the start).
                        for ev in events_at.get(m, []):
                            if ev.arm == a:
                                inflight.setdefault(a, []).append((len(wps) - 1, bool(ev.close)))
                paths[a] = wps
            for m in range(k + 1, j):
                for ev in events_at.get(m, []):
                    if ev.arm not in moving:  # an arm at rest mid-run: fire it as the move starts
                        inflight.setdefault(ev.arm, []).append((-1, bool(ev.close)))
            steps.append(MoveStep(paths, inflight, float(wt[k]), float(wt[j]), float(sum(seg_time[k:j]))))
        if j in events_at and j > 0:
            steps.append(gripper_step(j))
        k = j
    return steps


# ------------------------------------------------------------------------- motions
class UR5Motion:
    """Executes compiled steps on the drivers; see the module docstring for failures.

    ``poll()`` never blocks longer than the pacing sleep (``motion.poll_period_s``).
    """

    def __init__(self, backend: "UR5Backend", steps: list[Step], description: str) -> None:
        self.b = backend
        self.steps = steps
        self.description = description
        self.status = MotionStatus.RUNNING
        self.reason = ""
        self._i = 0
        self._started = False
        self._t_step = 0.0
        self._fired: set[tuple[str, int, bool]] = set()

    # ------------------------------------------------------------------ lifecycle
    def poll(self) -> MotionStatus:
        if self.status is not MotionStatus.RUNNING:
            return self.status
        try:
            self.b._pace()
            states = self.b._states()
            self.b._log_arms({a: s.q for a, s in states.items()})
            for arm, st in states.items():
                if not st.ok:
                    return self._fail(f"{arm} arm: {st.problem()}")
            while self._i < len(self.steps):
                step = self.steps[self._i]
                now = self.b.time()
                if not self._started:
                    self._start(step, states)
                    self._started, self._t_step = True, now
                    return self.status
                limit = self.b.cfg.motion.timeout_factor * step.expected + self.b.cfg.motion.timeout_margin_s
                if now - self._t_step > limit:
                    return self._fail(
                        f"timed out: {step.describe()} took more than {limit:.1f} s (expected {step.expected:.1f} s)"
                    )
                if not self._update(step, states, now):
                    return self.status
                self._i += 1
                self._started = False
            self.status = MotionStatus.SUCCESS
            self.b._motion_done(self)
            return self.status
        except DriverError as exc:
            return self._fail(str(exc))
        except BaseException:
            # Ctrl-C or a bug: stop both arms first, then let it propagate.
            self.b.stop_all()
            self.status, self.reason = MotionStatus.FAILURE, "stopped by an exception"
            self.b._motion_done(self)
            raise

    def cancel(self) -> None:
        if self.status is MotionStatus.RUNNING:
            self.b.stop_all()
            self.status, self.reason = MotionStatus.FAILURE, "cancelled"
            self.b._motion_done(self)

    def closes_ahead(self) -> bool:
        """Whether a gripper close is still to be sent (the simulated cell forgives a cloth
        blow-up only once the last grasp has been let go)."""
        for k, step in enumerate(self.steps[self._i:]):
            sent = k == 0 and self._started
            if isinstance(step, GripperStep) and not sent and any(step.commands.values()):
                return True
            if isinstance(step, MoveStep) and any(close and (arm, idx, close) not in self._fired
                                                  for arm, evs in step.events.items() for idx, close in evs):
                return True
        return False

    def _fail(self, reason: str) -> MotionStatus:
        self.b.stop_all()
        self.status, self.reason = MotionStatus.FAILURE, f"{self.description}: {reason}; both arms stopped"
        self.b._motion_done(self)
        return self.status

    # ---------------------------------------------------------------------- steps
    def _start(self, step: Step, states: Mapping[str, ArmState]) -> None:
        drivers = self.b.drivers
        if isinstance(step, MoveStep):
            for arm, evs in step.events.items():
                for idx, close in evs:
                    if idx < 0:
                        drivers[arm].set_gripper(close)
                        self._fired.add((arm, idx, close))
            for arm, wps in step.paths.items():
                drivers[arm].move_path(wps)
        elif isinstance(step, GripperStep):
            for arm, close in step.commands.items():
                drivers[arm].set_gripper(close)

    def _update(self, step: Step, states: Mapping[str, ArmState], now: float) -> bool:
        if isinstance(step, WaitStep):
            return now - self._t_step >= step.expected
        if isinstance(step, GripperStep):
            return now - self._t_step > 0 and not any(states[a].gripper_busy for a in step.commands)
        done = True
        for arm in step.paths:
            st = states[arm]
            for idx, close in step.events.get(arm, []):
                key = (arm, idx, close)
                if key not in self._fired and (not st.moving or st.progress > idx):
                    self.b.drivers[arm].set_gripper(close)  # in flight: the fling's release
                    self._fired.add(key)
            done = done and not st.moving
        return done


class DryRunMotion:
    """Replays a checked plan's joint trajectories on the backend clock; sends nothing.

    The replay follows the compiled steps' expected durations, so a dry run takes as
    long (on the run clock) as the real motion should.
    """

    def __init__(self, backend: "UR5Backend", steps: list[Step], times: np.ndarray,
                 q: Mapping[str, np.ndarray], description: str) -> None:
        self.b, self.steps, self.times, self.q = backend, steps, times, dict(q)
        self.description = description
        self.status = MotionStatus.RUNNING
        self.reason = ""
        self.t0 = backend.time()
        # Schedule: (elapsed start, elapsed end, plan t0, plan t1) per step.
        self.schedule = []
        e = 0.0
        for s in steps:
            t0, t1 = (s.t, s.t) if isinstance(s, GripperStep) else (s.t0, s.t1)
            self.schedule.append((e, e + s.expected, t0, t1))
            e += s.expected
        self.duration = e

    def plan_time(self, elapsed: float) -> float:
        for e0, e1, t0, t1 in self.schedule:
            if elapsed < e1:
                f = 0.0 if e1 <= e0 else (elapsed - e0) / (e1 - e0)
                return t0 + (t1 - t0) * f
        return float(self.times[-1])

    def joints(self, t: float) -> dict[str, np.ndarray]:
        out = {}
        for arm, qs in self.q.items():
            out[arm] = np.array([np.interp(t, self.times, qs[:, j]) for j in range(qs.shape[1])])
        return out

    def poll(self) -> MotionStatus:
        if self.status is not MotionStatus.RUNNING:
            return self.status
        elapsed = self.b.time() - self.t0
        q = self.joints(self.plan_time(elapsed))
        self.b._dry_q = q
        self.b._log_arms(q)
        if elapsed >= self.duration:
            self.status = MotionStatus.SUCCESS
            self.b._motion_done(self)
        return self.status

    def cancel(self) -> None:
        if self.status is MotionStatus.RUNNING:
            self.status, self.reason = MotionStatus.FAILURE, "cancelled"
            self.b._motion_done(self)


# ------------------------------------------------------------------------- backend
@dataclass
class _ArmModel:
    """One arm's kinematics model plus its calibrated controller base (for compile_plan)."""

    model: Any
    controller_base: np.ndarray

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.model.fk(q)


class UR5Backend:
    """Two UR5 arms and the camera, behind the :class:`funnels.robots.base.Backend` seam.

    Args:
        config: a :class:`~.config.UR5Config`, or the path of a robot config file.
        config_path: where ``config`` was read from (relative paths resolve next to it).
        dry_run: plan, check and log every motion; connect to no arm, send nothing.
        clock: seconds (default: wall clock; a dry run without one uses a virtual clock
            advanced by :meth:`advance`). With an injected clock nothing sleeps.
        drivers: arm -> :class:`~.driver.ArmDriver` to use instead of the config's (tests);
            each must still have an address from the config.
        camera: a :class:`~.camera.FrameSource` instead of the config's camera.
        log: the run's log (``arms(...)`` is called with joint states); see
            :meth:`attach_log`.
        prompt: asks the operator to set up a garment in :meth:`reset` (default: ``input``
            when stdin is a terminal, else only a log line).
        plan_config: a :class:`funnels.robots.plans.PlanConfig`.

    Raises:
        CalibrationError: no calibration file, or one whose residuals are out of tolerance.
        UnknownAddressError: a driver with an address that is not in the config.
        DriverError / CameraError: an arm or the camera cannot be reached.
    """

    name = "ur5"
    Config = UR5Config  # the CLI validates the --config file with this model
    config_from_node = staticmethod(config_from_node)  # ... through this, for value positions

    def __init__(
        self,
        config: UR5Config | str | Path,
        config_path: str | Path | None = None,
        *,
        dry_run: bool = False,
        clock: Callable[[], float] | None = None,
        drivers: Mapping[str, ArmDriver] | None = None,
        camera: FrameSource | None = None,
        log: Any = None,
        prompt: Callable[[str], Any] | None = None,
        plan_config: Any = None,
    ) -> None:
        from funnels.robots.kinematics import DualArm
        from funnels.robots.plans import PlanConfig

        self.cfg = _as_config(config, config_path)
        self.dry_run = dry_run
        self.guard = AddressGuard(self.cfg.hosts())
        self.drivers: dict[str, ArmDriver] = {}
        self.log = log
        self._closed = False
        self._active: Any = None
        self._prepared: tuple | None = None  # the last (action and joints, _prepare result)
        self._logged_bases = False
        self._last_poll = 0.0
        self._prompt = prompt
        self.plan_config = plan_config or PlanConfig()
        self._virtual: float | None = None  # a dry run's own clock, when none is injected
        if clock is not None:
            self._clock, self._pacing = clock, False
        elif dry_run:
            self._virtual = 0.0
            self._clock, self._pacing = (lambda: float(self._virtual)), False
        else:
            self._clock, self._pacing = WallClock().time, True

        # 1. Calibration first: without a good one nothing is opened.
        self.calibration: Calibration = require_calibration(self.cfg)
        self.controller_bases = {a: np.asarray(self.calibration.arms[a].base_pose, float) for a in ARMS}
        arms_cfg = dict(self.cfg.arms.items())
        tool = {a: arms_cfg[a].tcp_offset[2] for a in ARMS}
        if abs(tool["left"] - tool["right"]) > 1e-9:
            raise ValueError("both arms must have the same tool length (tcp_offset z): the kinematics model has one")
        self.kin = DualArm(placed_kinematics(
            self.controller_bases, tool_length=tool["left"], workspace_min=self.cfg.workspace.min,
            workspace_max=self.cfg.workspace.max, homes={a: arms_cfg[a].home for a in ARMS},
            min_clearance=self.cfg.motion.min_clearance,
        ))
        self.models = {a: _ArmModel(self.kin.arms[a], self.controller_bases[a]) for a in ARMS}
        self.model_bases = {a: model_base_pose(self.controller_bases[a]) for a in ARMS}
        self._dry_q = self.kin.home_q()

        # 2. Drivers: every address must be one of the config's.
        try:
            if not dry_run:
                if drivers is not None:
                    for arm, d in drivers.items():
                        self.guard.check(d.host, f"{arm} arm")
                        if d.host != arms_cfg[arm].host:
                            raise ValueError(f"{arm} arm driver talks to {d.host}, the config says {arms_cfg[arm].host}")
                    self.drivers = dict(drivers)
                else:
                    home = self.kin.home_q()
                    self.drivers = {a: make_driver(a, self.cfg, self.guard, clock=clock, initial_q=home[a])
                                    for a in ARMS}
                for arm in ARMS:
                    self.drivers[arm].connect()
            # 3. The camera, with the calibration's intrinsics.
            src = camera if camera is not None else open_source(self.cfg.camera, self.cfg.resolve)
            cam = self.calibration.camera
            assert cam is not None
            change = intrinsics_change(src.intrinsics(), cam.intrinsics)
            if change > self.cfg.calibration.max_intrinsics_change_px:
                src.close()
                raise CalibrationError([
                    f"the camera's intrinsics differ from the calibration's by {change:.1f} px (allowed "
                    f"{self.cfg.calibration.max_intrinsics_change_px}); another resolution or camera? "
                    "recalibrate with `funnels calibrate camera`"
                ])
            self.camera = CalibratedCamera(src, cam.intrinsics, cam.pose)
        except BaseException:
            self._close_drivers()
            raise
        ref = weakref.ref(self)
        self._atexit = lambda: (b := ref()) is not None and b.close()
        atexit.register(self._atexit)

    # ------------------------------------------------------------------- context
    def __enter__(self) -> "UR5Backend":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def attach_log(self, log: Any) -> None:
        """Where joint states go (the runner calls this with its tick log)."""
        self.log = log
        self._logged_bases = False

    # ---------------------------------------------------------------------- clock
    def time(self) -> float:
        return self._clock()

    def advance(self, dt: float) -> None:
        """A dry run's virtual clock moves by ``dt``; real time moves by itself."""
        if self._virtual is not None:
            self._virtual += dt

    def _pace(self) -> None:
        if not self._pacing:
            return
        period = self.cfg.motion.poll_period_s
        now = time.monotonic()
        wait = self._last_poll + period - now
        if wait > 0:
            time.sleep(wait)
        self._last_poll = time.monotonic()

    # ------------------------------------------------------------------ sensing
    def observe(self) -> Observation:
        frame, model = self.camera.read()
        return Observation(rgb=frame.rgb, depth=frame.depth, camera=model, time=self.time())

    def _states(self) -> dict[str, ArmState]:
        return {a: self.drivers[a].state() for a in ARMS}

    def joint_positions(self) -> dict[str, np.ndarray]:
        """Both arms' joints now (a dry run: where its last motion left them)."""
        if self.dry_run:
            return {a: q.copy() for a, q in self._dry_q.items()}
        return {a: s.q for a, s in self._states().items()}

    def _log_arms(self, q: Mapping[str, np.ndarray]) -> None:
        if self.log is None or not hasattr(self.log, "arms"):
            return
        bases = None if self._logged_bases else self.model_bases
        self.log.arms({a: np.asarray(v, float) for a, v in q.items()}, bases)
        self._logged_bases = True

    def model_error(self, arm: str, st: ArmState) -> float:
        """Distance (m) between the model's EE for the reported joints and the reported TCP."""
        p_model, _ = self.models[arm].fk(st.q)
        base = self.controller_bases[arm]
        p_ctrl = base[:3, :3] @ np.asarray(st.tcp_pose[:3], float) + base[:3, 3]
        return float(np.linalg.norm(p_model - p_ctrl))

    # ------------------------------------------------------------------- motions
    def start(self, action: Action) -> Any:
        """Plan, check and start ``action``; a refused action fails at once, unmoved."""
        try:
            return self._start(action)
        except BaseException:
            self.stop_all()
            raise

    def check(self, action: Action) -> str | None:
        """Why :meth:`start` would refuse ``action`` now (None: it would start). The same
        checks (arm states, reach, plan, IK, joint limits), nothing moves; the solution is
        kept for a ``start`` of the same action from the same joints."""
        if self._closed:
            return "the UR5 backend is closed"
        prepared = self._prepare(action)
        return prepared if isinstance(prepared, str) else None

    def _start(self, action: Action) -> Any:
        if self._closed:
            return DoneMotion(MotionStatus.FAILURE, "the UR5 backend is closed")
        if self._active is not None:
            return DoneMotion(MotionStatus.FAILURE, f"refused {type(action).__name__}: another motion is running")
        prepared = self._prepare(action)
        if isinstance(prepared, str):
            return DoneMotion(MotionStatus.FAILURE, prepared)
        plan, times, q, steps = prepared
        if not self.dry_run:
            closed = [a for a, st in self._states().items() if st.gripper_closed]
            if closed:
                expected = max(_gripper_time(getattr(self.cfg.arms, a).gripper) for a in closed)
                steps = [GripperStep({a: False for a in closed}, 0.0, expected), *steps]
        if self.dry_run:
            motion: Any = DryRunMotion(self, steps, times, q, type(action).__name__)
        else:
            motion = UR5Motion(self, steps, type(action).__name__)
        self._active = motion
        self.last_plan = plan
        self.last_steps = steps
        return motion

    def _prepare(self, action: Action) -> tuple[Any, np.ndarray, Any, list[Step]] | str:
        """(plan, sample times, joint path, controller steps) from the arms' joints now, or
        why ``action`` is refused."""
        what = type(action).__name__
        if self.dry_run:
            q_start = {a: q.copy() for a, q in self._dry_q.items()}
        else:
            states = self._states()
            for arm, st in states.items():
                if not st.ok:
                    return f"refused {what}: {arm} arm: {st.problem()}"
                err = self.model_error(arm, st)
                if err > self.cfg.motion.max_model_error_m:
                    return (
                        f"refused {what}: the {arm} controller's TCP is {err * 100:.1f} cm from where the model puts "
                        f"it (check arms.{arm}.tcp_offset and the TCP set on the pendant, and the calibration)"
                    )
            q_start = {a: s.q for a, s in states.items()}
        # A check and the start that follows it read the same joints (exactly, on the
        # dry run and the simulated cell): one IK solve serves both.
        stamp = (action, tuple(np.asarray(q_start[a], float).round(6).tobytes() for a in ARMS))
        if self._prepared is not None and self._prepared[0] == stamp:
            return self._prepared[1]
        prepared = self._plan_and_solve(action, what, q_start)
        self._prepared = (stamp, prepared)
        return prepared

    def _plan_and_solve(self, action: Action, what: str,
                        q_start: Mapping[str, np.ndarray]) -> tuple[Any, np.ndarray, Any, list[Step]] | str:
        from funnels.robots.plans import away_from_home, plan_action

        start = {a: self.kin.arms[a].fk(q_start[a])[0] for a in ARMS}
        home = self.kin.home_positions()
        arm, reason = self._choose_arm(action)
        if reason:
            return f"refused {what}: {reason}"
        # As the sim backend: from where a failed motion stopped, home first if need be.
        first = ""
        for via_home in (False, True) if away_from_home(start, home) else (False,):
            try:
                plan = plan_action(action, start, home, self.plan_config, arm=arm, via_home=via_home)
            except (TypeError, ValueError) as exc:
                return f"refused {what}: {exc}"
            for ev in plan.events:
                if getattr(self.cfg.arms, ev.arm).gripper.type == "none":
                    return f"refused {what}: the plan uses the {ev.arm} gripper, which the config says is none"
            times, paths = plan.sample(self.cfg.motion.check_dt)
            q, reason = self.kin.solve(times, paths, q_start)
            if not reason:
                break
            first = first or reason
        if reason:
            return f"refused {what}: {first}; nothing moved"
        gt = {a: _gripper_time(getattr(self.cfg.arms, a).gripper) for a in ARMS}
        steps = compile_plan(plan, times, q, self.models, self.cfg.limits.limits(),
                             blend_radius=self.cfg.motion.blend_radius, gripper_times=gt)
        return plan, times, q, steps

    def _choose_arm(self, action: Action) -> tuple[str | None, str]:
        if isinstance(action, PickPlace) and action.arm == "auto":
            ok = {}
            why = {}
            for a in ARMS:
                r1 = self.kin.reachable(a, np.asarray(action.pick, float))
                r2 = self.kin.reachable(a, np.asarray(action.place, float))
                ok[a] = r1[0] and r2[0]
                why[a] = r1[1] or r2[1]
            if not any(ok.values()):
                return None, f"neither arm reaches pick and place ({why['left']}; {why['right']})"
            choices = [a for a in ARMS if ok[a]]
            pick = np.asarray(action.pick, float)[:2]
            return min(choices, key=lambda a: float(np.linalg.norm(self.controller_bases[a][:2, 3] - pick))), ""
        return None, ""

    def _motion_done(self, motion: Any) -> None:
        if self._active is motion:
            self._active = None

    # ---------------------------------------------------------------------- safety
    def stop_all(self) -> list[str]:
        """Stop both arms now. Never raises; returns what could not be stopped."""
        problems = []
        for arm, d in self.drivers.items():
            try:
                d.stop()
            except Exception as exc:  # noqa: BLE001 - the other arm must still be stopped
                problems.append(f"{arm}: {exc}")
        return problems

    def reset(self, task: Any = None) -> None:
        """Ask the operator to lay out a garment (a real robot cannot conjure one)."""
        msg = "lay out the garment" + (f" for task {task!r}" if task is not None else "") + \
            ", keep clear of the arms, then press Enter"
        if self.log is not None and hasattr(self.log, "text"):
            self.log.text("/robot/operator", msg)
        prompt = self._prompt
        if prompt is None and sys.stdin is not None and sys.stdin.isatty():
            prompt = input
        if prompt is not None:
            prompt(msg + " ")

    def _close_drivers(self) -> None:
        self.stop_all()
        for d in self.drivers.values():
            try:
                d.close()
            except Exception:  # noqa: BLE001 - closing the rest matters more
                pass

    def close(self) -> None:
        """Stop both arms, disconnect everything. Safe to call twice."""
        if self._closed:
            return
        self._closed = True
        if self._active is not None:
            self._active.cancel()
        self._close_drivers()
        cam = getattr(self, "camera", None)
        if cam is not None:
            try:
                cam.close()
            except Exception:  # noqa: BLE001
                pass
        atexit.unregister(self._atexit)


def _as_config(config: UR5Config | str | Path | Mapping[str, Any], config_path: str | Path | None) -> UR5Config:
    if isinstance(config, UR5Config):
        if config_path is not None and not config.base_dir:
            return config.model_copy(update={"base_dir": str(Path(config_path).resolve().parent)})
        return config
    if isinstance(config, (str, Path)):
        return load_config(config)
    if isinstance(config, Mapping):
        base = {"base_dir": str(Path(config_path).resolve().parent)} if config_path else {}
        return UR5Config.model_validate({**config, **base})
    raise TypeError(f"config must be a UR5Config or a path, not {type(config).__name__}")


# ---------------------------------------------------------------------- check-robot
def check_robot_report(
    config: UR5Config | str | Path, *, drivers: Mapping[str, ArmDriver] | None = None,
    camera: FrameSource | None = None,
) -> tuple[str, bool]:
    """Connect read-only to everything, read it, report. Moves nothing, sends nothing.

    Returns:
        ``(report, ok)``: the report text and whether everything needed for a run is in
        order (calibration, both arms, camera).
    """
    from .calibration import check_calibration, detect_corners, load_calibration
    from .config import ConfigError

    cfg = _as_config(config, None)
    lines: list[str] = [f"robot config: arms left {cfg.arms.left.host}, right {cfg.arms.right.host}; "
                        f"caps {cfg.limits.tcp_speed} m/s, {cfg.limits.tcp_acceleration} m/s^2, "
                        f"{cfg.limits.joint_speed} rad/s"]
    problems: list[str] = []
    cal = None
    try:
        cal = load_calibration(cfg.calibration_path)
    except FileNotFoundError:
        pass
    except ConfigError as exc:
        problems.append(f"calibration file is malformed: {exc}")
    cal_problems = check_calibration(cal, cfg) if cal is not None or not problems else []
    problems += cal_problems
    if cal is not None:
        if cal.camera is not None:
            lines.append(f"calibration: camera table residual {cal.camera.table_rms_mm:.2f} mm "
                         f"(max {cfg.calibration.max_camera_residual_mm})")
        for a, ac in cal.arms.items():
            lines.append(f"calibration: {a} arm residual {ac.rms_mm:.2f} mm over {len(ac.touches)} points "
                         f"(max {cfg.calibration.max_arm_residual_mm})")
    lines += [f"  PROBLEM: {p}" for p in cal_problems]

    guard = AddressGuard(cfg.hosts())
    kin = None
    if cal is not None and all(a in cal.arms for a in ARMS):
        from funnels.robots.kinematics import UR5Arm

        arms_cfg = dict(cfg.arms.items())
        pk = placed_kinematics({a: cal.arms[a].base_pose for a in ARMS}, tool_length=arms_cfg["left"].tcp_offset[2],
                               workspace_min=cfg.workspace.min, workspace_max=cfg.workspace.max)
        kin = {a: UR5Arm(a, pk) for a in ARMS}
    for arm in ARMS:
        d = (drivers or {}).get(arm) or make_driver(arm, cfg, guard)
        try:
            guard.check(d.host, f"{arm} arm")
            d.connect(read_only=True)
            st = d.state()
            info = d.describe()
            state = "connected" if st.connected else f"NOT CONNECTED ({st.fault})"
            lines.append(f"{arm} arm {d.host}: {state}")
            if "robot_mode" in info:
                from .rtde_driver import ROBOT_MODES, SAFETY_MODES

                lines.append(f"  robot mode {ROBOT_MODES.get(int(info['robot_mode']), info['robot_mode'])}, "
                             f"safety mode {SAFETY_MODES.get(int(info['safety_mode']), info['safety_mode'])}, "
                             f"speed slider {float(info['speed_scaling']) * 100:.0f} %")
            lines.append(f"  joints (deg) {np.round(np.degrees(st.q), 1).tolist()}")
            lines.append(f"  TCP in base (m, rotvec) {np.round(st.tcp_pose, 4).tolist()}")
            lines.append(f"  {info.get('gripper', 'gripper ?')}")
            if not st.ok:
                problems.append(f"{arm} arm: {st.problem()}")
                lines.append(f"  PROBLEM: {st.problem()}")
            if kin is not None and st.connected:
                base = cal.arms[arm].base_pose
                p_ctrl = base[:3, :3] @ st.tcp_pose[:3] + base[:3, 3]
                p_model, _ = kin[arm].fk(st.q)
                err = float(np.linalg.norm(p_model - p_ctrl))
                lines.append(f"  TCP in table {np.round(p_ctrl, 4).tolist()}; model agrees within {err * 1000:.1f} mm")
                if err > cfg.motion.max_model_error_m:
                    msg = (f"{arm} arm: the model's EE is {err * 100:.1f} cm from the controller's TCP (check "
                           "tcp_offset, the pendant's TCP and the calibration)")
                    problems.append(msg)
                    lines.append(f"  PROBLEM: {msg}")
                lo, hi = np.array(cfg.workspace.min), np.array(cfg.workspace.max)
                if np.any(p_ctrl < lo) or np.any(p_ctrl > hi):
                    lines.append("  note: the TCP is outside the workspace box; the first motion will be refused")
        except Exception as exc:  # noqa: BLE001 - report it and go on to the next part
            problems.append(f"{arm} arm: {exc}")
            lines.append(f"{arm} arm {d.host}: PROBLEM: {exc}")
        finally:
            try:
                d.close()
            except Exception:  # noqa: BLE001
                pass
    try:
        src = camera if camera is not None else open_source(cfg.camera, cfg.resolve)
        try:
            intr = src.intrinsics()
            frame = src.read()
            valid = float(np.mean(frame.depth > 0))
            med = float(np.median(frame.depth[frame.depth > 0])) if valid > 0 else float("nan")
            lines.append(f"camera {cfg.camera.type}: {intr.width}x{intr.height}, fx {intr.K[0, 0]:.1f}; depth valid "
                         f"{valid * 100:.0f} %, median {med:.3f} m")
            px, _ = detect_corners(frame.rgb, cfg.board)
            lines.append(f"  board corners in view: {len(px)}")
            if cal is not None and cal.camera is not None:
                change = intrinsics_change(intr, cal.camera.intrinsics)
                if change > cfg.calibration.max_intrinsics_change_px:
                    msg = f"camera intrinsics differ from the calibration's by {change:.1f} px"
                    problems.append(msg)
                    lines.append(f"  PROBLEM: {msg}")
        finally:
            src.close()
    except (CameraError, OSError) as exc:
        problems.append(f"camera: {exc}")
        lines.append(f"camera: PROBLEM: {exc}")
    ok = not problems
    lines.append("RESULT: OK, ready for a dry run" if ok else f"RESULT: {len(problems)} problem(s)")
    return "\n".join(lines), ok


def check_robot(config: UR5Config | str | Path, **kwargs: Any) -> str:
    """The report of :func:`check_robot_report` (its last line says OK or the count of problems)."""
    return check_robot_report(config, **kwargs)[0]
