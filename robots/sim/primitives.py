"""Executing a :class:`~funnels.robots.plans.Plan` in the sim, one tick at a time.

:class:`SimMotion` is the :class:`~funnels.robots.base.Motion` the sim backend returns:
each ``poll()`` advances the simulation by one fixed slice of simulated time (the tick;
the poll that ends a refused motion also lets the restored cloth fall to rest), moving
the grippers along the plan, closing and opening them on the plan's events, and
checking the cloth after every physics step (:class:`ClothMonitor`). After the plan it
keeps stepping until the cloth has settled (mean vertex speed, not max: self-collision
jitter keeps the fastest vertex at 0.07-0.45 m/s for ever) or a time cap.

While nothing is held and the cloth has settled, physics is skipped and only the clock
and the arms move (the approach and the return home cost no physics): a settled cloth
that nothing touches does not move (the arms' links are not in the physics world).
"""

from __future__ import annotations

import collections
import math
import re
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from ..base import MotionStatus
from ..plans import Plan

if TYPE_CHECKING:  # the backend passes itself; no import cycle at run time
    from .backend import SimBackend


# A stretch fault's words, and their parser (bench/fold_table.py reads them back from rows).
# The stretch a moment before tells an edge creeping past the limit from a blow-up.
STRETCH_FAULT = "an edge stretched {stretch:.1f}x, limit {limit:.1f}; {before:.1f}x {ago:.3f} s before"
STRETCH_FAULT_PATTERN = re.compile(r"an edge stretched ([0-9.]+)x, limit ([0-9.]+)(?:; ([0-9.]+)x ([0-9.]+) s before)?")
STRETCH_LOOKBACK = 12  # steps (0.05 s at the world's 1/240 s)


@dataclass
class FaultLimits:
    """What counts as a blown-up or lost cloth.

    Attributes:
        max_speed: any vertex faster than this (m/s) for ``speed_steps`` steps in a row;
            flings move the cloth's free end at 2-4 m/s, a blow-up throws vertices at tens
            of m/s.
        speed_steps: consecutive fast steps that make a blow-up: a folded shirt's four
            layers pop single vertices to 15-18 m/s for one step and settle (measured),
            which restoring the last good state would wrongly undo.
        max_stretch: any edge longer than this many times its rest length (normal local
            stretch reaches 1.7-2.2x near seams and grasps, and 5x next to a grasp
            while a fling drags the cloth over the table, 8.5x while a fold carries the
            top half over the bottom one; blow-ups 13x to thousands).
        stuck_growth: a motion that starts with an edge already stretched near the limit
            (a vertex caught between layers, still there after a restore) may stretch it
            this much further before it counts: else every action from such a state
            failed at its first step and the funnel gave up (folding table, 2 of 50 hard
            shirts: 12.0-12.2x "blow-ups" at t = 0 of the approach).
        off_table: how far (m) beyond the table edge a vertex may hang.
        min_z: any vertex below this height (m) fell off the table or through it.
        hang_growth: a motion that starts with the cloth hanging near ``off_table`` or
            ``min_z`` (but within them) may let it hang this much further (m) before it
            counts, as ``stuck_growth`` for stretch: a cloth settled over the edge slid
            past the limit in the first steps of each later action, each was refused and
            put back there, and the funnel gave up (learned policy's fold row, session
            40, task 0: five refusals at t <= 0.05 s).
        recoveries_after_release: a blow-up once both grippers have let go is the
            stacked layers' self-collision, not the action (folds blew up in their
            retreat, measured): the last good state is restored and the motion goes on,
            this many times at most; before the release a blow-up fails the motion. An
            iron stroke, which never touches the cloth in this sim, is forgiven the same. Cloth
            that leaves the table always fails it (a fold that dragged the shirt off the
            table, restored to a state already sliding off, was measured as a fold), and
            goes back to where the motion started.
    """

    max_speed: float = 15.0
    speed_steps: int = 4
    max_stretch: float = 12.0
    stuck_growth: float = 1.25
    off_table: float = 0.3
    min_z: float = -0.15
    hang_growth: float = 0.1
    recoveries_after_release: int = 3


@dataclass
class SettleConfig:
    """When a motion counts the cloth as settled.

    Attributes:
        mean_speed: settled when the mean vertex speed, averaged over ``window``, is
            below this (m/s).
        window: averaging time (s) of the mean speed.
        max_time: the longest a motion waits for the cloth after its plan, or after
            the restore that ends a refused one (s).
    """

    mean_speed: float = 0.08
    window: float = 0.1
    max_time: float = 1.0


@dataclass(frozen=True)
class ClothFault:
    """What was wrong with the cloth after a physics step."""

    text: str
    blew_up: bool  # a numerical blow-up (forgivable after the release), not cloth off the table

    def __str__(self) -> str:
        return self.text


class ClothMonitor:
    """Tracks the cloth step by step: mean speed, faults, and the last good positions."""

    def __init__(self, backend: "SimBackend") -> None:
        self.b = backend
        self.prev: np.ndarray | None = None
        self.mean_speed = 0.0
        self.settled = True
        self._hold_unsettled = 0  # steps before the mean speed may call a restored cloth settled
        self.last_good: np.ndarray | None = None
        self._newer_good: np.ndarray | None = None
        self._since_good = 0
        self._fast = 0
        self.stretch_at_start = 0.0
        self.overhang_at_start, self.lowest_at_start = 0.0, 0.0
        self.recent_stretch: collections.deque[float] = collections.deque(maxlen=STRETCH_LOOKBACK)

    def reset(self, positions: np.ndarray, settled: bool = True) -> None:
        self.begin_motion(positions)
        self.prev = positions.copy()
        self.mean_speed = 0.0
        self.settled = settled
        # A restored state starts at rest, so the mean speed starts at 0 and called it
        # settled after one step: a cloth restored mid-air stayed there, not stepped, until
        # the next grasp (measured, 19 cm over the table). One averaging window first.
        self._hold_unsettled = 0 if settled else int(math.ceil(self.b.settle.window / self.b.world.config.time_step))
        self.last_good = positions.copy()
        self._newer_good = positions.copy()
        self._since_good = 0
        self._fast = 0

    def begin_motion(self, positions: np.ndarray) -> None:
        """A motion (or a restored state) starts from ``positions``: the stretch limit
        allows for what is already there."""
        self.stretch_at_start = self.stretch(positions)
        self.overhang_at_start, self.lowest_at_start = self.overhang(positions)
        self.recent_stretch.clear()
        self.recent_stretch.append(self.stretch_at_start)

    def stretch(self, v: np.ndarray) -> float:
        """The largest edge length over rest length."""
        e, rest = self.b.edges, self.b.rest_lengths
        return float((np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1) / rest).max())

    def overhang(self, v: np.ndarray) -> tuple[float, float]:
        """How far (m) the cloth reaches past the table's edge (0 when inside), and its
        lowest vertex's height."""
        hx, hy = self.b.world.config.table_half
        past = max(float(np.abs(v[:, 0]).max()) - hx, float(np.abs(v[:, 1]).max()) - hy, 0.0)
        return past, float(v[:, 2].min())

    def after_step(self, v: np.ndarray) -> ClothFault | None:
        """Update with the new positions; returns what is wrong with them, if anything."""
        b = self.b
        dt = b.world.config.time_step
        if not np.all(np.isfinite(v)):
            return ClothFault("the cloth blew up (non-finite vertex positions)", blew_up=True)
        speed = np.linalg.norm(v - self.prev, axis=1) / dt if self.prev is not None else np.zeros(len(v))
        self.prev = v
        lim = b.fault_limits
        vmax = float(speed.max())
        self._fast = self._fast + 1 if vmax > lim.max_speed else 0
        if self._fast >= lim.speed_steps:
            return ClothFault(f"the cloth blew up (a vertex moved at {vmax:.1f} m/s, limit {lim.max_speed})", True)
        stretch = self.stretch(v)
        before, ago = self.recent_stretch[0], len(self.recent_stretch) * dt
        self.recent_stretch.append(stretch)
        limit = max(lim.max_stretch, lim.stuck_growth * self.stretch_at_start)
        if stretch > limit:
            words = STRETCH_FAULT.format(stretch=stretch, limit=limit, before=before, ago=ago)
            return ClothFault(f"the cloth blew up ({words})", True)
        hx, hy = b.world.config.table_half
        # Grown only from a start within the limits: cloth already off the table stays off.
        past, low = lim.off_table, lim.min_z
        if self.overhang_at_start <= lim.off_table:
            past = max(past, self.overhang_at_start + lim.hang_growth)
        if self.lowest_at_start >= lim.min_z:
            low = min(low, self.lowest_at_start - lim.hang_growth)
        out = (np.abs(v[:, 0]) > hx + past) | (np.abs(v[:, 1]) > hy + past) | (v[:, 2] < low)
        if out.any():
            return ClothFault(f"the cloth left the table ({int(out.sum())} vertices off it)", blew_up=False)
        alpha = min(1.0, dt / max(b.settle.window, dt))
        self.mean_speed += alpha * (float(speed.mean()) - self.mean_speed)
        self._hold_unsettled = max(0, self._hold_unsettled - 1)
        self.settled = self.mean_speed < b.settle.mean_speed and not self._hold_unsettled
        self._since_good += 1
        if self._since_good >= 12 and not self._fast:  # keep a recent good state (every 0.05 s)
            # Restore the one before: the latest may already hold the stress (layers
            # pushed into each other) that blew up, and re-explodes at once (measured).
            self.last_good, self._newer_good = self._newer_good, v.copy()
            self._since_good = 0
        return None


class SimMotion:
    """A planned action running in the sim (see the module docstring).

    Args:
        backend: the sim backend (world, clock, arms, monitor, log).
        plan: the EE plan, already checked by the kinematics.
        times: (T,) sample times of the joint trajectories.
        q: arm -> (T, 6) joint trajectories along the plan.
        name: for reasons and logs.
        substeps: physics steps per world time step (finer for pick&place).
        coarse_phases: plan phases stepped with one physics step per time step whatever
            ``substeps`` says.
    """

    def __init__(self, backend: "SimBackend", plan: Plan, times: np.ndarray,
                 q: dict[str, np.ndarray], name: str, substeps: int = 1,
                 coarse_phases: frozenset[str] = frozenset()) -> None:
        self.b = backend
        self.substeps = substeps
        self.coarse_phases = coarse_phases
        self.plan = plan
        self.times = times
        self.q = q
        self.name = name
        self.reason = ""
        self.status = MotionStatus.RUNNING
        self.t = 0.0  # time into the plan
        self.settle_time = 0.0
        self._next_event = 0
        self.missed: list[str] = []
        self.recovered: list[str] = []  # faults undone and gone on from (FaultLimits, _lift_sunk_vertices)
        self._touched = False  # a gripper has closed on the cloth in this motion
        self._release_recoveries = 0
        self.ticks = 0
        self.steps = 0
        self.physics_steps = 0
        self._placed: dict[str, tuple[np.ndarray, np.ndarray]] = {}  # arm -> (vertex ids, release point xy)
        self.place_error: dict[str, float] = {}  # arm -> how far (m) its vertices rest from where it let go
        self._yaw = _stroke_yaw(plan)
        self.start_positions = backend.world.vertices()  # where cloth off the table is put back
        self.start_settled = backend.monitor.settled
        backend.monitor.begin_motion(self.start_positions)

    # ------------------------------------------------------------------ protocol
    def poll(self) -> MotionStatus:
        if self.status is not MotionStatus.RUNNING:
            return self.status
        b = self.b
        n_steps = max(1, int(round(b.tick_time / b.world.config.time_step)))
        try:
            for _ in range(n_steps):
                if self._advance_one():
                    break
        except Exception as exc:  # pybullet errors must end the motion, never hang it
            self._fail(f"{self.name}: simulator error: {exc}", settle=False)
        self.ticks += 1
        b._log_tick(self)
        return self.status

    def cancel(self) -> None:
        """Stop where it is: open the grippers, keep the cloth as it is (it falls freely)."""
        if self.status is MotionStatus.RUNNING:
            self.b.world.release_all()
            self.b.world.set_iron(None)
            self.status = MotionStatus.FAILURE
            self.reason = f"{self.name} cancelled at t={self.t:.2f} s ({self.plan.phase_at(self.t)})"
            self.b._motion_ended(self)

    # ------------------------------------------------------------------ internals
    def joint_positions(self, t: float | None = None) -> dict[str, np.ndarray]:
        t = self.t if t is None else t
        out = {}
        for arm, qs in self.q.items():
            out[arm] = np.array([np.interp(t, self.times, qs[:, j]) for j in range(qs.shape[1])])
        return out

    def _advance_one(self) -> bool:
        """One physics step (or a skipped one); True when the motion has ended."""
        b, w = self.b, self.b.world
        dt = w.config.time_step
        in_plan = self.t < self.plan.duration
        if in_plan:
            self.t = min(self.t + dt, self.plan.duration)
            pos = self.plan.positions(self.t)
            while self._next_event < len(self.plan.events) and self.plan.events[self._next_event].t <= self.t + 1e-9:
                self._handle(self.plan.events[self._next_event])
                self._next_event += 1
            for arm, p in pos.items():
                w.move_gripper(arm, p)
            if self.plan.tool == "iron":
                sole = pos[self.plan.tool_arm] - np.array([0.0, 0.0, b.plan_config.iron_height])
                # The iron does not touch the cloth (SimWorld.load says why): its sole rides
                # over the layers; the flat-on-board metric measures the layout, not a force.
                sole[2] = max(sole[2], w.board_top() + w.config.iron_clearance)
                w.set_iron(sole, self._yaw)
        else:
            self.settle_time += dt
        b._clock += dt
        self.steps += 1
        # Physics only while it can change something: an iron stroke over cloth at rest
        # steps none either, as its iron has no collision shape (stepped, the cloth's own
        # self-collision jitter moved a funnelled shirt 7-37 cm in a 12 s stroke, measured).
        if w.holding() or not b.monitor.settled:
            coarse = in_plan and self.coarse_phases and self.plan.phase_at(self.t) in self.coarse_phases
            w.step(1 if coarse else self.substeps)
            self.physics_steps += 1
            fault = b.monitor.after_step(w.vertices())
            if fault and not self._touched and self._lift_sunk_vertices(fault):
                fault = None  # going on from the lifted state
            if (fault and fault.blew_up and self._hands_off()
                    and self._release_recoveries < b.fault_limits.recoveries_after_release):
                self.recovered.append(f"{fault} at t={self.t:.2f} s ({self.plan.phase_at(self.t)})")
                self._release_recoveries += 1
                b.restore_last_good()
            elif fault and not fault.blew_up:
                # Cloth sliding off the table: the last good state is already at the edge
                # and every later action failed at its first step (fold_pants, 3 refusals,
                # measured), so the refused action is undone whole. A blow-up is not
                # (session 41 tried it: a state with an edge caught near the stretch limit
                # then crept past it in every later action's lift; from the last good
                # state, stuck_growth lets the next one start; docs/results.md).
                self._fail(f"{self.name}: {fault} at t={self.t:.2f} s ({self.plan.phase_at(self.t)}); "
                           "the cloth put back where the action found it", to=self.start_positions)
                return True
            elif fault:
                self._fail(f"{self.name}: {fault} at t={self.t:.2f} s ({self.plan.phase_at(self.t)}); "
                           "restored the last good state")
                return True
        if not in_plan or self.t >= self.plan.duration:
            if self.plan.tool == "iron":
                w.set_iron(None)
            if b.monitor.settled or self.settle_time >= b.settle.max_time:
                self._finish()
                return True
        return False

    def _lift_sunk_vertices(self, fault) -> bool:
        """A fault before the plan has touched the cloth is the rebuilt world's own: the
        solver had left a vertex a few cm inside the table, and a world loaded with it there
        threw other vertices 0.2-0.5 m in its first step (fold table task 26: every later
        action from that state failed the same way). Go on from the state the motion
        started in with those vertices on the table top (``SimWorld.out_of_solids``); True
        when there were any (so once: the state gone on from has none). Only here, not at
        every load: lifting them at every load changed every task and folded 13 of 21
        against 18 (session 22)."""
        lifted = self.b.world.out_of_solids(self.start_positions)
        n = int(np.any(lifted != self.start_positions, axis=1).sum())
        if n == 0:
            return False
        self.recovered.append(f"{fault} at t={self.t:.2f} s ({self.plan.phase_at(self.t)}) before any grasp: "
                              f"went on with {n} vertices inside the table lifted onto it")
        self.start_positions = lifted
        self.b.restore_state(lifted)
        return True

    def _hands_off(self) -> bool:
        """Nothing the plan does touches the cloth now, so a blow-up is the cloth's own: the
        plan grasped cloth and has let go of it all, or it is an iron stroke (the sim's iron
        has no collision shape: a stroke blew up the funnelled shirt in its lift, measured,
        bench/iron_table.py task 6). A plan without grasps (Home) never counts."""
        if self.plan.tool == "iron":
            return True
        return (bool(self.plan.events) and self._next_event >= len(self.plan.events)
                and not self.b.world.holding())

    def _handle(self, ev) -> None:
        w = self.b.world
        if ev.close:
            n = w.grasp(ev.arm, np.asarray(ev.point), radius=self.b.grasp_radius, fallback=self.b.grasp_fallback)
            self._touched = True
            if n == 0:
                self.missed.append(f"{ev.arm} gripper found no cloth within {self.b.grasp_fallback * 100:.0f} cm "
                                   f"of {np.round(ev.point, 3).tolist()}")
            else:
                self.b.monitor.settled = False
        else:
            ids = w.grasped.get(ev.arm)
            if ids is not None:
                self._placed[ev.arm] = (ids, self.plan.positions(ev.t)[ev.arm][:2].copy())
            w.release(ev.arm)

    def _finish(self) -> None:
        # Where the cloth let go of came to rest, against where the gripper let go: a fold
        # that slides back or drags its cloth along shows here (a diagnostic; no effect).
        v = self.b.world.vertices()
        self.place_error = {arm: float(np.linalg.norm(v[ids, :2].mean(axis=0) - at))
                            for arm, (ids, at) in self._placed.items()}
        if self.missed:
            self.status = MotionStatus.FAILURE
            self.reason = f"{self.name}: grasp missed: " + "; ".join(self.missed)
        else:
            self.status = MotionStatus.SUCCESS
        self.b._motion_ended(self)

    def _fail(self, reason: str, to: np.ndarray | None = None, settle: bool = True) -> None:
        """End the motion; the cloth goes back to ``to``, or else to the last good state,
        and (``settle``) falls to rest there before the motion ends, for at most
        ``settle.max_time`` (a fault on the way restores the last good state again and
        ends it): the last good state of a lift is mid-air, and the next observation
        showed it there (the expert then chose grasps up to 24 cm over the table, fold
        table set 2, task 13). A simulator error in the settle is added to the reason."""
        b = self.b
        b.world.release_all()
        self.status = MotionStatus.FAILURE
        self.reason = reason
        if to is not None:
            b.restore_state(to, settled=self.start_settled)
        else:
            b.restore_last_good()
        if settle:
            try:
                b._clock += b.let_cloth_settle(b.settle.max_time)
            except Exception as exc:  # pybullet errors must end the motion, never hang it
                self.reason += f" (the restored cloth did not settle: simulator error: {exc})"
        b._motion_ended(self)

    def info(self) -> dict[str, Any]:
        return dict(ticks=self.ticks, steps=self.steps, physics_steps=self.physics_steps,
                    plan_time=self.plan.duration, settle_time=self.settle_time, recovered=list(self.recovered),
                    place_error=dict(self.place_error))


def _stroke_yaw(plan: Plan) -> float:
    if plan.tool != "iron" or plan.tool_arm is None:
        return 0.0
    pts = plan.paths[plan.tool_arm].points
    if len(pts) < 3:
        return 0.0
    d = pts[3] - pts[2] if len(pts) > 3 else pts[-1] - pts[0]
    return math.atan2(d[1], d[0])
