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
