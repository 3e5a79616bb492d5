"""The pybullet backend: :class:`SimBackend` implements :class:`funnels.robots.base.Backend`.

``SimBackend()`` just works: a shirt, a hard task generated from seed 0, 480 px images.
The clock is simulated time; each ``Motion.poll()`` advances it by ``tick_time`` (the
poll that ends a refused motion by up to ``settle.max_time`` more: the restored cloth falls
to rest).

Privileged ``Observation.truth`` keys: ``mask`` (H, W) bool, ``goal_mask``, ``vertices``
(N, 3), ``goal_vertices`` (N, 3, same order), ``keypoints`` {name: (3,)},
``keypoint_ids`` {name: vertex id}, ``category``, ``mirror_index`` (N,), ``turn_index`` (N,),
``canonical_size`` (w, h) m of the settled canonical, ``triangles``, ``face_layer``,
``vertex_layer``, ``goal_pose`` (x, y, theta), ``instance_seed``, ``split``,
``arm_joints`` {arm: (6,)}, ``settled`` (bool), ``table_rgb``, ``background_rgb`` (the
board's colour, in the ironing scene).
"""

from __future__ import annotations

import dataclasses
import functools
import inspect
import typing
from typing import Any

import numpy as np
import pydantic

from ..base import (
    Action,
    CameraModel,
    DoneMotion,
    DualPickPlace,
    Fling,
    Home,
    IronStroke,
    Motion,
    MotionStatus,
    Observation,
    PickPlace,
    SettingError,
)
from ..kinematics import ARMS, DualArm, KinematicsConfig
from ..plans import PICK_PLACE_PHASES, PlanConfig, away_from_home, plan_action
from .camera import BACK_RGB, BOARD_RGB, FRONT_RGB, TABLE_RGB, CameraConfig, make_camera, render
from .garments import BACK, Garment
from .primitives import ClothMonitor, FaultLimits, SettleConfig, SimMotion
from .tasks import BlowUp, GenerationConfig, Task, make_task
from .world import SimWorld, WorldConfig, rest_edge_lengths

__all__ = ["SimBackend"]

SPARE_INSTANCES = 5  # garment instances a seed's reset tries before it gives up


class SimBackend:
    """Two kinematic UR5 arms, a table and one garment in pybullet (DIRECT).

    Args:
        seed: seeds the tasks ``reset()`` generates when given none.
        category: garment category of generated tasks.
        kind: ``"hard"``, ``"easy"`` or ``"canonical"`` for generated tasks.
        split: instance split of generated tasks.
        image_size: default observation size (square), pixels.
        tick_time: simulated seconds each ``Motion.poll()`` advances.
        vertex_budget: garment mesh size (see garments.py for why 480).
        scene: ``"table"`` or ``"ironing"`` (board and iron).
        plan_sample: seconds between IK samples when checking a plan.
        grasp_radius / grasp_fallback: anchor vertices within this of a grasp point /
            else the nearest one within the fallback (m).
        pick_place_substeps: physics steps per world time step while a one-arm pick&place
            runs (the funnel's corrections): 1, as flings; at 2 the expert's funnel on 10
            hard shirts ended no better (IoU 0.730 against 0.749) in 1.27x the wall time.
        dual_pick_place_substeps: the same for a two-arm pick&place (the folds, the
            expert's drags): four-layer folds blew up at 1/240 s where 1/480 s held.
        dual_pick_place_coarse_phases: phases of a two-arm pick&place (names as in
            robots/plans.py: lift, carry, ...) stepped at the world time step all the
            same, one physics step each.
        rest_before_pick_place: before a pick&place (folds included) starts, rebuild the
            world with the cloth where it lies, at rest (zero velocities, a fresh physics
            client): what a real shirt does between two actions, where the sim's
            self-collision jitter keeps it creeping and its state depends on the history.
        world / kinematics / plans / camera / faults / settle / generation: the
            sub-configs (dataclasses or dicts of their fields).
    """

    name = "sim"

    def __init__(
        self,
        *,
        seed: int = 0,
        category: str = "shirt",
        kind: str = "hard",
        split: str = "train",
        image_size: int = 480,
        tick_time: float = 0.1,
        vertex_budget: int = 480,
        scene: str = "table",
        plan_sample: float = 0.05,
        grasp_radius: float = 0.01,
        grasp_fallback: float = 0.04,
        pick_place_substeps: int = 1,
        dual_pick_place_substeps: int = 2,
        dual_pick_place_coarse_phases: tuple[str, ...] | list[str] = (),
        rest_before_pick_place: bool = True,
        world: WorldConfig | dict | None = None,
        kinematics: KinematicsConfig | dict | None = None,
        plans: PlanConfig | dict | None = None,
        camera: CameraConfig | dict | None = None,
        faults: FaultLimits | dict | None = None,
        settle: SettleConfig | dict | None = None,
        generation: GenerationConfig | dict | None = None,
        **unknown: Any,
    ) -> None:
        if unknown:
            raise SettingError((sorted(unknown)[0],), f"SimBackend got unknown config keys: {', '.join(sorted(unknown))}",
                               known=_setting_names())
        _check_values(pick_place_substeps, dual_pick_place_substeps, dual_pick_place_coarse_phases)
        # The arguments as given (only they are in locals() here), to build an equal backend
        # in another process (reference prefetch).
        self._config = {k: v for k, v in locals().items() if k not in ("self", "unknown", "__class__")}
        self.seed = seed
        self.category = category
        self.kind = kind
        self.split = split
        self.image_size = image_size
        self.tick_time = tick_time
        self.vertex_budget = vertex_budget
        self.scene = scene
        self.plan_sample = plan_sample
        self.grasp_radius = grasp_radius
        self.grasp_fallback = grasp_fallback
        self.pick_place_substeps = pick_place_substeps
        self.dual_pick_place_substeps = dual_pick_place_substeps
        self.dual_pick_place_coarse_phases = frozenset(dual_pick_place_coarse_phases)
        self.rest_before_pick_place = rest_before_pick_place
        self.world = SimWorld(_cfg(WorldConfig, world, ("world",)))
        self.kin = DualArm(_cfg(KinematicsConfig, kinematics, ("kinematics",)))
        self.plan_config = _cfg(PlanConfig, plans, ("plans",))
        self.camera_config = _cfg(CameraConfig, camera, ("camera",))
        self.fault_limits = _cfg(FaultLimits, faults, ("faults",))
        self.settle = _cfg(SettleConfig, settle, ("settle",))
        self.generation = _cfg(GenerationConfig, generation, ("generation",))
        self.monitor = ClothMonitor(self)
        self.log: Any = None
        self._clock = 0.0
        self._episode = 0
        self._q = self.kin.home_q()
        self._ee = self.kin.home_positions()
        self._motion: SimMotion | None = None
        self.task: Task | None = None
        self.garment: Garment | None = None
        self._goal_cache: dict[int, np.ndarray] = {}
        self.last_motion_info: dict[str, Any] = {}
        self.pending_references: dict[tuple, Any] = {}  # reference.Prefetch by cache key
        self._reset_hooks: list[Any] = []
        self._solved: tuple | None = None  # the last (state stamp, _solve result)

    @classmethod
    def check_settings(cls, settings: dict[str, Any]) -> None:
        """Refuse what the constructor would, without building anything (no physics client,
        no arms): every name, nested ones included, and the values it checks. Raises
        :class:`~funnels.robots.base.SettingError` naming the setting; the CLI turns that
        into the config file's line."""
        known = _setting_names()
        for key in settings:
            if key not in known:
                raise SettingError((key,), f"backend 'sim' has no setting '{key}'", known=known)
        defaults = {n: p.default for n, p in inspect.signature(cls.__init__).parameters.items()}
        given = {k: settings.get(k, defaults[k])
                 for k in ("pick_place_substeps", "dual_pick_place_substeps", "dual_pick_place_coarse_phases")}
        _check_values(**given)
        hints = typing.get_type_hints(cls.__init__)
        for key, value in settings.items():
            sub = _dataclass_in(hints.get(key))
            if sub is not None and value is not None:
                _cfg(sub, value, (key,))

    # ------------------------------------------------------------------- protocol
    def time(self) -> float:
        return self._clock

    def advance(self, dt: float) -> None:
        """Idle time: the clock moves; an unsettled cloth keeps falling meanwhile."""
        if self._motion is not None and self._motion.status is MotionStatus.RUNNING:
            return
        self.let_cloth_settle(min(dt, 2.0))
        self._clock += dt

    def let_cloth_settle(self, max_time: float) -> float:
        """Step an unsettled cloth, nothing held, until it rests or ``max_time`` (s) has
        passed; a fault on the way restores the last good state and ends it. Returns the
        time stepped (the caller moves the clock)."""
        if self.garment is None or self.monitor.settled:
            return 0.0
        ts = self.world.config.time_step
        steps = 0
        while steps < int(round(max_time / ts)):
            self.world.step()
            steps += 1
            fault = self.monitor.after_step(self.world.vertices())
            if fault:
                self.restore_last_good()
                break
            if self.monitor.settled:
                break
        return steps * ts

    def _generate_task(self) -> Task:
        """The seed's next task. As ``generate_tasks`` does, a garment instance whose every
        drop blows up is skipped for the next one of the split (the ironing scene's seed 7,
        measured: three blow-ups, and the tree crashed at its reset)."""
        import warnings

        from .garments import seeds_for_split

        skipped = []
        for inst in seeds_for_split(self.category, self.split, SPARE_INSTANCES, start=self.seed * 1000 + self._episode):
            try:
                return make_task(self.category, self.kind, inst, self.seed * 7919 + self._episode,
                                 world=self.world, vertex_budget=self.vertex_budget, gen=self.generation,
                                 scene=self.scene)
            except BlowUp as exc:
                skipped.append(f"instance {inst}: {exc}")
                warnings.warn(f"{self.category} instance {inst} skipped: {exc}", stacklevel=3)
        raise BlowUp(f"no {self.category} task for seed {self.seed}: " + "; ".join(skipped))

    def reset(self, task: Task | None = None) -> None:
        """Load ``task`` (exact stored positions), or generate one from the seed."""
        self._cancel_running()
        self._cancel_prefetches()  # the last task's references are not needed any more
        if task is None:
            task = self._generate_task()
        self._episode += 1
        self.task = task
        self.garment = task.garment()
        if self.garment.n_vertices != len(task.vertices):
            raise ValueError(
                f"task has {len(task.vertices)} vertices but instance {task.instance_seed} of "
                f"{task.category} meshes to {self.garment.n_vertices} (vertex budget {task.vertex_budget})"
            )
        self.world.load(self.garment, task.vertices, task.scene)
        self.edges, self.rest_lengths = rest_edge_lengths(self.garment)
        self.monitor.reset(self.world.vertices(), settled=True)
        self._goal_cache.clear()
        self._q = self.kin.home_q()
        self._ee = self.kin.home_positions()
        self._clock = 0.0
        self._log_state()
        for ref in list(self._reset_hooks):
            hook = ref()
            if hook is None:  # its tree is gone
                self._reset_hooks.remove(ref)
            else:
                hook()

    def ironing_board(self) -> tuple[tuple[float, float], tuple[float, float], float] | None:
        """(centre xy, size xy, height) of the scene's ironing board, or None without one."""
        if not self.world.has_board:
            return None
        b = self.world.config.board
        return tuple(b.center), tuple(b.size), float(b.height)

    def observe(self, image_size: int | None = None, camera: CameraModel | None = None) -> Observation:
        """Top-down RGB-D (``image_size`` px, default the backend's; or through another
        top-down ``camera``, as the UR5 backend's simulated cell does) plus privileged truth."""
        self._require_reset()
        n = int(image_size or self.image_size)
        cam = camera or make_camera(self.camera_config, n)
        v = self.world.vertices()
        g = self.garment
        board = self.ironing_board()
        rgb, depth, mask = render(cam, v, g.triangles, g.face_layer, board)
        goal = self.task.goal_vertices()
        if camera is not None:
            goal_mask = render(cam, goal, g.triangles, g.face_layer)[2]
        else:
            if n not in self._goal_cache:
                self._goal_cache[n] = render(cam, goal, g.triangles, g.face_layer)[2]
            goal_mask = self._goal_cache[n]
        gc = self.task.goal_canonical
        size = tuple(float(s) for s in (gc[:, :2].max(0) - gc[:, :2].min(0)))
        truth = dict(
            mask=mask,
            goal_mask=goal_mask,
            vertices=v,
            goal_vertices=goal,
            keypoints={k: v[i].copy() for k, i in g.keypoints.items()},
            keypoint_ids=dict(g.keypoints),
            category=g.category,
            mirror_index=g.mirror_index.copy(),
            turn_index=g.turn_index.copy(),
            canonical_size=size,
            triangles=g.triangles,
            face_layer=g.face_layer,
            vertex_layer=g.vertex_layer,
            goal_pose=self.task.goal_pose,
            instance_seed=g.seed,
            split=g.split,
            arm_joints={a: q.copy() for a, q in self._q.items()},
            settled=self.monitor.settled,
            table_rgb=TABLE_RGB,
            background_rgb=(BOARD_RGB,) if board is not None else (),  # not cloth either
        )
        return Observation(rgb=rgb, depth=depth, camera=cam, time=self._clock, truth=truth)

    def start(self, action: Action) -> Motion:
        """Plan ``action``, check it with the arms' kinematics, and start it.

        An infeasible action returns a failed motion with the reason; nothing moves.
        """
        self._require_reset()
        if self._motion is not None and self._motion.status is MotionStatus.RUNNING:
            return DoneMotion(MotionStatus.FAILURE, f"{type(action).__name__}: another motion is still running")
        solved = self._solve(action)
        if isinstance(solved, str):
            return DoneMotion(MotionStatus.FAILURE, solved)
        action, plan, times, q = solved
        if self.rest_before_pick_place and isinstance(action, (PickPlace, DualPickPlace)):
            self.bring_to_rest()
        self._motion = SimMotion(self, plan, times, q, type(action).__name__, substeps=self.substeps_for(action),
                                 coarse_phases=self.coarse_phases_for(action))
        return self._motion

    def check(self, action: Action) -> str | None:
        """Why ``action`` would be refused from the arms' current state (None: it would
        start). A dry run of :meth:`start`'s planning and IK: nothing moves, and the
        solution is kept for a ``start`` of the same action (an IK solve of a fling takes
        0.3-0.6 s here)."""
        self._require_reset()
        solved = self._solve(action)
        return solved if isinstance(solved, str) else None

    def _solve(self, action: Action) -> tuple[Action, Any, np.ndarray, Any] | str:
        """(completed action, plan, sample times, joint path), or why it is infeasible."""
        stamp = (action, self._episode, self._clock, hash(self.world.vertices().round(5).tobytes()))
        if self._solved is not None and self._solved[0] == stamp:
            return self._solved[1]
        name = type(action).__name__
        try:
            solved = self._plan_and_solve(action)
        except (TypeError, ValueError) as exc:
            solved = f"{name}: {exc}"
        self._solved = (stamp, solved)
        return solved

    def _plan_and_solve(self, action: Action) -> tuple[Action, Any, np.ndarray, Any] | str:
        name = type(action).__name__
        action = self._complete(action)
        candidates = self._arm_candidates(action)
        if isinstance(action, IronStroke) and self.world.iron is None:
            return "IronStroke: this scene has no iron (use scene='ironing')"
        reasons = []
        home = self.kin.home_positions()
        # Away from home (a motion that failed part-way stops where it was), a path that
        # cannot start from there may go home first: a pick&place's idle arm stays where a
        # stopped fling left it, and the same correction was refused until the funnel gave
        # up (folding table, second set, task 27, session 33; bench/stopped_arms.py).
        for via_home in (False, True) if away_from_home(self._ee, home) else (False,):
            for arm in candidates:
                plan = plan_action(action, self._ee, home, self.plan_config, arm=arm, via_home=via_home)
                times, paths = plan.sample(self.plan_sample)
                q, reason = self.kin.solve(times, paths, self._q)
                if not reason:
                    return action, plan, times, q
                if not via_home:
                    reasons.append(reason)
        return f"{name} is infeasible: " + "; ".join(reasons)

    def substeps_for(self, action: Action) -> int:
        """Physics steps per world time step for ``action`` (see ``pick_place_substeps``)."""
        if isinstance(action, DualPickPlace):
            return self.dual_pick_place_substeps
        return self.pick_place_substeps if isinstance(action, PickPlace) else 1

    def coarse_phases_for(self, action: Action) -> frozenset[str]:
        """The phases of ``action`` stepped once per world time step whatever its substeps."""
        return self.dual_pick_place_coarse_phases if isinstance(action, DualPickPlace) else frozenset()

    def load_task(self, path: str, index: int = 0) -> Task:
        """Task ``index`` of a task file (``funnels tasks generate``)."""
        from .tasks import load_tasks

        tasks = load_tasks(path)
        if not 0 <= index < len(tasks):
            raise IndexError(f"{path} holds {len(tasks)} tasks; there is no task {index}")
        return tasks[index]

    def reference_configuration(self, target: Any, step: Any, key: Any = None) -> np.ndarray:
        """Ground truth for downstream metrics: see :mod:`.reference` (privileged, sim only)."""
        from .reference import reference_configuration

        return reference_configuration(self, target, step, key=key)

    def close(self) -> None:
        self._cancel_running()
        self._cancel_prefetches()
        self.world.close()

    def _cancel_prefetches(self) -> None:
        for pending in self.pending_references.values():
            pending.cancel()
        self.pending_references.clear()

    def config_kwargs(self) -> dict[str, Any]:
        """The keyword arguments this backend was built with (a copy builds an equal one)."""
        return dict(self._config)

    def prefetch_reference(self, target: Any, keys: Any, job: Any) -> None:
        """Compute reference configurations in a second process now (see reference.prefetch)."""
        from .reference import prefetch

        prefetch(self, target, keys, job)

    def on_reset(self, hook: Any) -> None:
        """Call ``hook()`` after every reset (a skill that can start work once the task is
        known). A bound method is held weakly: a tree that is gone stops being called."""
        import weakref

        ref = weakref.WeakMethod(hook) if hasattr(hook, "__self__") else (lambda: hook)
        self._reset_hooks.append(ref)

    def attach_log(self, log: Any) -> None:
        """Log ``world/cloth`` and the arm joints each tick through ``log`` (or None)."""
        self.log = log

    # ------------------------------------------------------------------- helpers
    def _require_reset(self) -> None:
        if self.garment is None:
            self.reset()

    def _cancel_running(self) -> None:
        if self._motion is not None and self._motion.status is MotionStatus.RUNNING:
            self._motion.cancel()
        self._motion = None

    def _complete(self, action: Action) -> Action:
        """Fill in what the sim decides: a fling's taut width (the canonical distance
        between the grasped vertices, as "stretch until taut" would find)."""
        # Points on the cloth can sit a little below the table top (nodes sink 1-2.5 cm,
        # SIM_NOTES): the gripper goes no lower than the surface.
        lift = lambda pt: (float(pt[0]), float(pt[1]), max(float(pt[2]), 0.0))  # noqa: E731
        if isinstance(action, PickPlace):
            action = dataclasses.replace(action, pick=lift(action.pick), place=lift(action.place))
        elif isinstance(action, DualPickPlace):
            action = dataclasses.replace(action, left=(lift(action.left[0]), lift(action.left[1])),
                                         right=(lift(action.right[0]), lift(action.right[1])))
        elif isinstance(action, Fling):
            action = dataclasses.replace(action, left=lift(action.left), right=lift(action.right))
        if isinstance(action, Fling) and action.width is None:
            v = self.world.vertices()
            il = int(np.linalg.norm(v - np.asarray(action.left), axis=1).argmin())
            ir = int(np.linalg.norm(v - np.asarray(action.right), axis=1).argmin())
            gc = self.task.goal_canonical
            d = float(np.linalg.norm(gc[il, :2] - gc[ir, :2]))
            width = float(np.clip(0.95 * d, 0.1, self.plan_config.fling_max_width))
            return dataclasses.replace(action, width=width)
        return action

    def _arm_candidates(self, action: Action) -> list[str | None]:
        if isinstance(action, PickPlace):
            if action.arm in ARMS:
                return [action.arm]
            if action.arm != "auto":
                raise ValueError(f"arm must be 'left', 'right' or 'auto', not {action.arm!r}")
            # Nearest base first; the other arm if the nearer cannot do it.
            pick = np.asarray(action.pick)
            d = {a: np.linalg.norm(pick[:2] - self.kin.arms[a].base[:2, 3]) for a in ARMS}
            return sorted(ARMS, key=d.get)
        if isinstance(action, IronStroke):
            return ["right"]
        if isinstance(action, (Fling, DualPickPlace, Home)):
            return [None]
        raise TypeError(f"unknown action {action!r}")

    def _motion_ended(self, motion: SimMotion) -> None:
        self._q = motion.joint_positions()
        self._ee = {a: self.kin.arms[a].fk(q)[0] for a, q in self._q.items()}
        self.last_motion_info = motion.info()

    def bring_to_rest(self) -> None:
        """The cloth where it lies, in a rebuilt world: zero velocities, no contact history."""
        self._reload(self.world.vertices(), settled=True)

    def restore_last_good(self) -> None:
        """After a cloth fault: the last state the fault monitor passed, in a rebuilt world
        (still moving as far as the monitor knows, so the next steps let it settle)."""
        self._reload(self.monitor.last_good, settled=False)

    def restore_state(self, positions: np.ndarray, settled: bool = False) -> None:
        """The cloth at ``positions`` (a state it was in before), in a rebuilt world;
        ``settled`` when it was at rest there."""
        self._reload(positions, settled=settled)

    def _reload(self, positions: np.ndarray, settled: bool) -> None:
        self.world.load(self.garment, positions, self.task.scene if self.task else "table")
        self.monitor.reset(self.world.vertices(), settled=settled)

    def _vertex_colors(self) -> np.ndarray:
        g = self.garment
        c = np.empty((g.n_vertices, 3), np.uint8)
        c[:] = FRONT_RGB
        c[g.vertex_layer == BACK] = BACK_RGB
        return c

    def _log_state(self, q: dict[str, np.ndarray] | None = None) -> None:
        if self.log is None or self.garment is None:
            return
        self.log.mesh3d("world/cloth", self.world.vertices(), self.garment.triangles,
                        vertex_colors=self._vertex_colors())
        self.log.arms(q or self._q, {a: self.kin.arms[a].base.copy() for a in ARMS})

    def _log_tick(self, motion: SimMotion) -> None:
        if self.log is not None:
            self._log_state(motion.joint_positions())


def _cfg(cls, value, path: tuple[str, ...] = ()):
    """A sub-config from None (defaults), a dict of fields, or an instance; nested
    sub-configs (world.material, world.board) arrive as dicts from YAML too. The one walk of
    the settings: :meth:`SimBackend.check_settings` builds them the same way to check them."""
    if value is None:
        return cls()
    if isinstance(value, cls):
        return value
    if not isinstance(value, dict):
        raise SettingError(path, f"'{'.'.join(path)}': expected a mapping of {cls.__name__} settings, "
                                 f"got {type(value).__name__}")
    hints = typing.get_type_hints(cls)
    fields = {f.name for f in dataclasses.fields(cls)}
    for key in value:
        if key not in fields:
            raise SettingError((*path, key), f"'{'.'.join(path)}' has no setting '{key}'", known=fields)
    try:
        return cls(**{k: _cfg(hints[k], v, (*path, k)) if dataclasses.is_dataclass(hints[k])
                      else _typed(hints[k], v, (*path, k)) for k, v in value.items()})
    except SettingError as exc:
        if exc.path[:len(path)] == path and len(exc.path) > len(path):
            raise  # from a nested one, already named in full
        where = (*path, *exc.path)
        raise SettingError(where, f"'{'.'.join(where)}': {exc}") from None


def _typed(annotation: Any, value: Any, path: tuple[str, ...]) -> Any:
    """``value`` as the field's type says (pydantic's lax rules: 1 for 1.0, a list for a
    tuple), or a SettingError naming the field, the type and what was found."""
    try:
        return _adapter(annotation).validate_python(value)
    except pydantic.ValidationError as exc:
        name = ".".join(path)
        raise SettingError(path, f"'{name}': expected {_type_name(annotation)}, got {value!r} "
                                 f"({exc.errors()[0]['msg'].lower()})") from None


@functools.cache
def _adapter(annotation: Any) -> pydantic.TypeAdapter:
    return pydantic.TypeAdapter(annotation)


def _type_name(annotation: Any) -> str:
    args = typing.get_args(annotation)
    if typing.get_origin(annotation) is tuple and args and args[-1] is not Ellipsis:
        return f"{len(args)} numbers" if all(a in (int, float) for a in args) else f"a tuple of {len(args)}"
    return {float: "a number", int: "a whole number", bool: "true or false", str: "a string"}.get(
        annotation, str(annotation).replace("typing.", ""))


def _dataclass_in(annotation: Any) -> Any:
    """The dataclass an annotation such as ``WorldConfig | dict | None`` names, if any."""
    for t in (annotation, *typing.get_args(annotation)):
        if isinstance(t, type) and dataclasses.is_dataclass(t):
            return t
    return None


def _setting_names() -> set[str]:
    return {n for n in inspect.signature(SimBackend.__init__).parameters if n not in ("self", "unknown")}


def _check_values(pick_place_substeps: Any, dual_pick_place_substeps: Any, dual_pick_place_coarse_phases: Any) -> None:
    for name, value in (("pick_place_substeps", pick_place_substeps),
                        ("dual_pick_place_substeps", dual_pick_place_substeps)):
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise SettingError((name,), f"'{name}': expected a whole number >= 1, got {value!r}")
    phases = dual_pick_place_coarse_phases
    if isinstance(phases, str) or not isinstance(phases, (list, tuple, set, frozenset)) \
            or set(phases) - set(PICK_PLACE_PHASES):
        raise SettingError(("dual_pick_place_coarse_phases",),
                           f"'dual_pick_place_coarse_phases': expected a list of pick&place phases "
                           f"({', '.join(PICK_PLACE_PHASES)}), got {phases!r}")
