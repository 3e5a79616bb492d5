"""The UR5 backend on simulated hardware: the whole backend, the pybullet cloth.

:class:`SimulatedCellBackend` is :class:`~.backend.UR5Backend` itself (planning, safety
checks, compiling to controller paths, the drivers' state machine, the calibrated camera),
with the hardware replaced: its arms are :class:`~.sim_driver.SimArmDriver` controllers
(``driver: {type: sim}`` in the config) whose TCPs carry the sim's grippers, and its
camera renders the sim's cloth through the calibrated intrinsics and pose. So a tree runs
through exactly the code a real cell runs, against physics, in tests and on a laptop.

Time is the cell's own: every ``poll()`` of a motion advances it by ``tick_time`` (the
one that ends a refused motion by up to ``settle.max_time`` more, the restored cloth falling),
stepping physics at the sim's 1/240 s and letting the simulated controllers integrate to
the same clock. Observations carry the sim's privileged ``truth`` (as the sim backend's
do), so the expert funnel and the fold measurement work here too.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from ..base import Action, CameraModel, DoneMotion, DualPickPlace, MotionStatus, Observation, PickPlace
from .backend import UR5Backend, _as_config
from .calibration import require_calibration
from .camera import Frame, Intrinsics
from .config import UR5Config
from .sim_driver import SimArmDriver

if TYPE_CHECKING:  # the sim is imported when the cell is built, not with this module
    from funnels.robots.sim.primitives import ClothFault

ARMS = ("left", "right")


def write_sim_calibration(cfg: UR5Config, image_size: int = 240) -> Path:
    """Write ``cfg``'s calibration file for the simulated cell: the sim's top-down camera
    at ``image_size`` px and the arms at their nominal base poses, exact (zero residuals).
    What ``funnels calibrate`` measures on a real cell, the simulation knows."""
    from funnels.robots.sim.camera import CameraConfig, make_camera

    from .calibration import ArmCalibration, CameraCalibration, Touch, update_calibration

    cam = make_camera(CameraConfig(), image_size)
    intr = Intrinsics(cam.intrinsics, np.zeros(5), image_size, image_size)
    arms = {}
    for a in ARMS:
        base = getattr(cfg.arms, a).base_pose.matrix()
        # Four table points and where an exact controller reports them (its base frame).
        pts = np.array([[-0.2, -0.15, 0.0], [0.2, -0.15, 0.0], [0.2, 0.15, 0.0], [-0.2, 0.15, 0.0]])
        local = (pts - base[:3, 3]) @ base[:3, :3]
        arms[a] = ArmCalibration(base, 0.0, 0.0, [Touch(p, q, None) for p, q in zip(pts, local)])
    update_calibration(cfg.calibration_path, cfg.board, camera=CameraCalibration(intr, cam.pose, 0.0, 0.0, 0.0, 100, 3),
                       arms=arms)
    return Path(cfg.calibration_path)


class SimCellCamera:
    """A :class:`~.camera.FrameSource` that renders the sim through a calibrated camera."""

    def __init__(self, cell: "SimulatedCellBackend", intrinsics: Intrinsics, pose: np.ndarray) -> None:
        self.cell = cell
        self._intr = intrinsics
        self.model = CameraModel(np.asarray(intrinsics.K, float), np.asarray(pose, float),
                                 intrinsics.width, intrinsics.height)
        self.last: Observation | None = None

    def intrinsics(self) -> Intrinsics:
        return self._intr

    def read(self) -> Frame:
        self.last = self.cell.sim.observe(camera=self.model)
        return Frame(self.last.rgb, self.last.depth.astype(np.float32), self.cell.time())

    def close(self) -> None:
        pass


class _CellMotion:
    """A UR5 motion whose every poll first advances the simulated cell by one tick (or,
    refused, until the restored cloth rests)."""

    def __init__(self, cell: "SimulatedCellBackend", inner: Any, start_positions: np.ndarray,
                 substeps: int = 1) -> None:
        self.cell, self.inner, self.substeps = cell, inner, substeps
        self.status = MotionStatus.RUNNING
        self.reason = ""
        self.recovered: list[str] = []
        self._settle = 0.0
        self._grasps_before = cell.grasps
        self.start_positions = start_positions  # where cloth off the table is put back
        self.start_settled = cell.sim.monitor.settled

    def poll(self) -> MotionStatus:
        if self.status is not MotionStatus.RUNNING:
            return self.status
        cell = self.cell
        fault = cell.step_cell(cell.tick_time, self.substeps, start=self.start_positions,
                               start_settled=self.start_settled)
        if (fault and fault.blew_up and self._released()
                and len(self.recovered) < cell.sim.fault_limits.recoveries_after_release):
            # As the sim backend's motions: a blow-up once the cloth is let go is the stacked
            # layers, not the action; the cell already restored the last good state.
            self.recovered.append(f"{fault} at t={cell.time():.2f} s (after the release)")
        elif fault:
            self.inner.cancel()
            cell.stop_all()
            # The restored cloth comes to rest before the refusal is reported, as the sim
            # backend's does: a lift's last good state is mid-air.
            for _ in range(int(round(cell.sim.settle.max_time / cell.tick_time))):
                if cell.sim.monitor.settled:
                    break
                cell.step_cell(cell.tick_time, start=self.start_positions, start_settled=self.start_settled)
            undone = "restored the last good state" if fault.blew_up else "the cloth put back where the action found it"
            return self._end(MotionStatus.FAILURE, f"{fault}; {undone}")
        status = self.inner.poll()
        if status is MotionStatus.RUNNING:
            return status
        if status is MotionStatus.FAILURE:
            return self._end(status, self.inner.reason)
        # Done moving: let the cloth come to rest, as the sim backend's motions do.
        self._settle += cell.tick_time
        if cell.sim.monitor.settled or self._settle >= cell.sim.settle.max_time:
            return self._end(MotionStatus.SUCCESS, "")
        return MotionStatus.RUNNING

    def _released(self) -> bool:
        """This motion grasped cloth, every grasp is let go and no gripper closes again."""
        cell = self.cell
        return (cell.grasps > self._grasps_before and not any(cell._grips.values())
                and not getattr(self.inner, "closes_ahead", lambda: True)())

    def _end(self, status: MotionStatus, reason: str) -> MotionStatus:
        self.status, self.reason = status, reason
        cell = self.cell
        cell.sim.world.release_all()
        # The cloth is let go of, but a stopped arm's gripper stays closed: a close seen
        # from here on is a new grasp (the next motion opens it first), not this one again.
        cell._grips = {a: bool(cell.drivers[a].state().gripper_closed) for a in ARMS}
        return status

    def cancel(self) -> None:
        if self.status is MotionStatus.RUNNING:
            self.inner.cancel()
            self._end(MotionStatus.FAILURE, self.inner.reason or "cancelled")


class SimulatedCellBackend(UR5Backend):
    """:class:`~.backend.UR5Backend` driving simulated arms and the pybullet cloth.

    Args:
        config: the robot config (both arms ``driver: {type: sim}``) or its path.
        config_path: where ``config`` was read from.
        sim: the :class:`funnels.robots.sim.backend.SimBackend` holding the cloth, or a dict
            of its settings (default: a new one with its defaults; the cell closes what it
            made).
        tick_time: simulated seconds per motion poll.
        kwargs: passed to :class:`~.backend.UR5Backend` (``log``, ``plan_config``).

    Raises:
        ValueError: an arm whose driver is not the simulated one, or a sim setting the cell
            does not honour (``dual_pick_place_coarse_phases``).
    """

    name = "ur5"
    # `funnels run --backend ur5-sim` gives the cloth the tree's `backend: {sim: ...}`
    # settings and --seed, as `--backend sim` would: the pants tree's pants, the board.
    world_settings = "sim"

    def __init__(self, config: UR5Config | str | Path, config_path: str | Path | None = None, *,
                 sim: Any = None, tick_time: float = 0.1, **kwargs: Any) -> None:
        from funnels.robots.sim.backend import SimBackend

        if not tick_time > 0:
            raise ValueError(f"tick_time: expected simulated seconds per motion poll > 0, got {tick_time!r}")
        self._own_sim = not isinstance(sim, SimBackend)
        self.sim = sim if isinstance(sim, SimBackend) else SimBackend(**(sim or {}))
        if self.sim.dual_pick_place_coarse_phases:  # the cell steps every phase alike: say so, not ignore it
            if self._own_sim:
                self.sim.close()
            raise ValueError("sim setting 'dual_pick_place_coarse_phases' is not supported on a simulated UR5 cell "
                             f"(got {sorted(self.sim.dual_pick_place_coarse_phases)}): it steps every phase of a "
                             "motion alike")
        self.tick_time = tick_time
        self._t = 0.0
        self._grips = {a: False for a in ARMS}
        self.grasps = 0  # gripper closes seen, so a motion knows whether it grasped
        try:
            cfg = _as_config(config, config_path)  # as UR5Backend reads it (paths next to the file)
            wrong = [a for a in ARMS if getattr(cfg.arms, a).driver.type != "sim"]
            if wrong:  # before anything connects: a real controller is never contacted from here
                raise ValueError(f"a simulated cell needs arms.{wrong[0]}.driver.type: sim, "
                                 f"not {getattr(cfg.arms, wrong[0]).driver.type!r}")
            cal = require_calibration(cfg)
            assert cal.camera is not None
            self.cell_camera = SimCellCamera(self, cal.camera.intrinsics, cal.camera.pose)
            super().__init__(cfg, config_path, clock=self.time, camera=self.cell_camera, **kwargs)
        except BaseException:
            if self._own_sim:
                self.sim.close()
            raise
        if not all(isinstance(self.drivers.get(a), SimArmDriver) for a in ARMS):
            self.close()
            raise ValueError("a simulated cell needs SimArmDriver arms")

    # -------------------------------------------------------------------- clock
    def time(self) -> float:
        return self._t

    def advance(self, dt: float) -> None:
        """Idle time: the cloth keeps falling; the arms hold still."""
        if self._active is None:
            self.step_cell(dt)

    def step_cell(self, dt: float, substeps: int = 1, start: np.ndarray | None = None,
                  start_settled: bool = False) -> ClothFault | None:
        """Advance the cell by ``dt``: controllers integrate, the grippers follow their TCPs,
        physics steps (``substeps`` per time step, as the sim backend's motion would).
        Returns the cloth fault that ended it (state restored: the last good one after a
        blow-up, ``start``, the motion's first, after cloth off the table, as the sim
        backend's motions do; ``start_settled``: the cloth was at rest there), or None."""
        sim, world = self.sim, self.sim.world
        ts = world.config.time_step
        for _ in range(max(1, int(round(dt / ts)))):
            self._t += ts
            for arm in ARMS:
                st = self.drivers[arm].state()
                base = self.controller_bases[arm]
                tcp = base[:3, :3] @ np.asarray(st.tcp_pose[:3], float) + base[:3, 3]
                world.move_gripper(arm, tcp)
                closed = bool(st.gripper_closed)
                if closed and not self._grips[arm]:
                    world.grasp(arm, tcp, radius=sim.grasp_radius, fallback=sim.grasp_fallback)
                    sim.monitor.settled = False
                    self.grasps += 1
                elif not closed and self._grips[arm]:
                    world.release(arm)
                self._grips[arm] = closed
            if world.holding() or not sim.monitor.settled:
                world.step(substeps)
                fault = sim.monitor.after_step(world.vertices())
                if fault:
                    world.release_all()
                    if fault.blew_up or start is None:
                        sim.restore_last_good()
                    else:
                        sim.restore_state(start, settled=start_settled)
                    return fault
        if self.log is not None and sim.garment is not None and hasattr(self.log, "mesh3d"):
            self.log.mesh3d("world/cloth", world.vertices(), sim.garment.triangles,
                            vertex_colors=sim._vertex_colors())
        return None

    # ----------------------------------------------------------------- backend
    def start(self, action: Action) -> Any:
        motion = super().start(action)
        if isinstance(motion, DoneMotion):
            return motion  # refused before anything moved
        if self.sim.rest_before_pick_place and isinstance(action, (PickPlace, DualPickPlace)):
            self.sim.bring_to_rest()  # as the sim backend does (its docstring says why)
        start = self.sim.world.vertices()
        self.sim.monitor.begin_motion(start)
        wrapped = _CellMotion(self, motion, start, self.sim.substeps_for(action))
        self._active = wrapped
        return wrapped

    def _motion_done(self, motion: Any) -> None:
        if self._active is motion or getattr(self._active, "inner", None) is motion:
            self._active = None

    def observe(self) -> Observation:
        obs = super().observe()
        truth = self.cell_camera.last.truth if self.cell_camera.last is not None else None
        return Observation(rgb=obs.rgb, depth=obs.depth, camera=obs.camera, time=obs.time, truth=truth)

    def reset(self, task: Any = None) -> None:
        """A simulated cell needs no operator: the sim lays out the task's garment."""
        self.sim.reset(task)

    def load_task(self, path: str, index: int = 0) -> Any:
        return self.sim.load_task(path, index)

    def reference_configuration(self, target: Any, step: Any, key: Any = None) -> np.ndarray:
        return self.sim.reference_configuration(target, step, key=key)

    def prefetch_reference(self, target: Any, keys: Any, job: Any) -> None:
        """As the sim backend: the reference fold is the sim's, made in a second process."""
        self.sim.prefetch_reference(target, keys, job)

    def on_reset(self, hook: Any) -> None:
        self.sim.on_reset(hook)  # the cell's reset is the sim's

    def close(self) -> None:
        super().close()
        if self._own_sim:
            self.sim.close()
