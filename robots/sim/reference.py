"""Ground-truth configurations for downstream metrics (sim only).

The paper measures a fold by R_unf against "the ground-truth folded configuration": the
same heuristic applied to the canonical garment at the target pose, in the simulator.
:func:`reference_configuration` does that in the running world: it sets the settled
canonical garment at the target, runs the actions a step function plans (from the true
keypoints) to completion, reads the vertices, and puts the world back as it was.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Callable, Hashable

import numpy as np

from ..base import Action, MotionStatus, Observation, Pose2D

if TYPE_CHECKING:
    from .backend import SimBackend

StepFn = Callable[[Observation, int], "Action | None"]
Job = Callable[["SimBackend"], np.ndarray]
MAX_POLLS = 5000  # a motion is a few hundred polls; this only guards against a hang
# Reference folds already computed in this process, by (garment instance, target, fold,
# world): an evaluation measures several starts of one task against the same reference,
# and pybullet's chaos would otherwise give each a slightly different one.
_REFERENCES: dict[tuple, np.ndarray] = {}
_MAX_REFERENCES = 64


def reference_configuration(backend: "SimBackend", target: Pose2D, step: StepFn, *, max_steps: int = 4,
                            settle: float = 1.0, key: Hashable | None = None) -> np.ndarray:
    """The vertices the actions of ``step`` leave the canonical garment in, at ``target``.

    Args:
        backend: a reset sim backend (its current garment instance is used).
        target: where the canonical garment is laid before the actions.
        step: ``step(observation, i)`` returns the i-th action, or None when done.
        max_steps: at most this many actions.
        settle: idle seconds after the last action, so the cloth comes to rest.
        key: names what ``step`` does (e.g. the fold and its lift); given, the result is
            kept and reused for the same garment instance, target and world config.

    Raises:
        RuntimeError: when a planned action is refused or fails (the reason is given).
    """
    from .tasks import place

    task, world = backend.task, backend.world
    if task is None or backend.garment is None:
        raise RuntimeError("reference_configuration needs a reset backend")
    cache_key = None if key is None else _cache_key(backend, target, key)
    if cache_key in _PENDING:
        _collect(backend, cache_key)
    if cache_key in _REFERENCES:
        return _REFERENCES[cache_key].copy()
    saved_vertices = world.vertices().copy()
    saved_clock, saved_q, saved_ee = backend._clock, dict(backend._q), dict(backend._ee)
    log, backend.log = backend.log, None  # the reference run is not part of the recording
    try:
        world.load(backend.garment, place(task.goal_canonical, (target.x, target.y, target.theta)), task.scene)
        backend.monitor.reset(world.vertices(), settled=True)
        for i in range(max_steps):
            action = step(backend.observe(), i)
            if action is None:
                break
            motion = backend.start(action)
            for _ in range(MAX_POLLS):
                status = motion.poll()
                if status is not MotionStatus.RUNNING:
                    break
            else:
                motion.cancel()
                raise RuntimeError(f"reference {type(action).__name__} did not finish")
            if status is MotionStatus.FAILURE:
                raise RuntimeError(f"reference {type(action).__name__} failed: {motion.reason}")
        backend.advance(settle)
        result = world.vertices().copy()
        if cache_key is not None:
            _keep(cache_key, result)
        return result
    finally:
        world.load(backend.garment, saved_vertices, task.scene)
        backend.monitor.reset(world.vertices(), settled=True)
        backend._clock, backend._q, backend._ee = saved_clock, saved_q, saved_ee
        backend.log = log


def remember(backend: "SimBackend", target: Pose2D, key: Hashable, vertices: np.ndarray) -> None:
    """Hand this process a reference computed elsewhere (e.g. by another worker, from disk)."""
    _keep(_cache_key(backend, target, key), np.asarray(vertices, dtype=np.float64))


def _cache_key(backend: "SimBackend", target: Pose2D, key: Hashable) -> tuple:
    task = backend.task
    return (task.category, task.instance_seed, task.vertex_budget, task.scene, round(target.x, 6),
            round(target.y, 6), round(target.theta, 6), key, repr(backend.world.config))


def _keep(cache_key: tuple, vertices: np.ndarray) -> None:
    if len(_REFERENCES) >= _MAX_REFERENCES:
        _REFERENCES.pop(next(iter(_REFERENCES)))
    _REFERENCES[cache_key] = vertices.copy()


# ------------------------------------------------------------------------ prefetching
# References being computed in a second process while the tree runs (prefetch): the
# reference needs only the task, and the run's own motions keep one core busy.
_PENDING: dict[tuple, object] = {}


def prefetch(backend: "SimBackend", target: Pose2D, key: Hashable, job: Job) -> None:
    """Start ``job(fresh_backend)`` (which must leave the reference for ``target`` and ``key``
    in that backend's cache, as :func:`reference_configuration` does) in a worker process,
    on a fresh backend with this one's config and task. The next reference_configuration
    call for the same target and key waits for it instead of simulating here; if the
    worker fails, it simulates here as before."""
    cache_key = _cache_key(backend, target, key)
    if cache_key in _REFERENCES or cache_key in _PENDING:
        return
    pool = backend.reference_pool()
    _PENDING[cache_key] = pool.apply_async(_run_job, (backend.config_kwargs(), backend.task, target, key, job))


def _run_job(config: dict, task: object, target: Pose2D, key: Hashable, job: Job) -> np.ndarray:
    from .backend import SimBackend

    sim = SimBackend(**config)
    try:
        sim.reset(task)
        job(sim)
        return _REFERENCES[_cache_key(sim, target, key)]
    finally:
        sim.close()


def _collect(backend: "SimBackend", cache_key: tuple) -> None:
    pending = _PENDING.pop(cache_key)
    try:
        _keep(cache_key, np.asarray(pending.get(), dtype=np.float64))  # type: ignore[attr-defined]
    except Exception:  # noqa: BLE001 - the caller simulates it here and reports its own reason
        pass


def forget_pending() -> None:
    """Drop the references still being computed (their worker pool is being closed)."""
    _PENDING.clear()
