"""Ground-truth configurations for downstream metrics (sim only).

The paper measures a fold by R_unf against "the ground-truth folded configuration": the
same heuristic applied to the canonical garment at the target pose, in the simulator.
:func:`reference_configuration` does that in the running world: it sets the settled
canonical garment at the target, runs the actions a step function plans (from the true
keypoints) to completion, reads the vertices, and puts the world back as it was.

A reference computed in a fresh process (the prefetch child) is also kept on disk, in
:func:`store_dir`, named by its cache key and by the code that computes it (every source
file of the sim, skills and perception packages, and the pybullet and numpy versions), so
the next run of the same task reuses it and a code change never does.
"""

from __future__ import annotations

import functools
import hashlib
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import TYPE_CHECKING, Callable, Hashable

import numpy as np

from ..base import Action, MotionStatus, Observation, Pose2D

if TYPE_CHECKING:
    from .backend import SimBackend

StepFn = Callable[[Observation, int], "Action | None"]
Job = Callable[["SimBackend"], object]  # leaves the reference in that backend's cache
MAX_POLLS = 5000  # a motion is a few hundred polls; this only guards against a hang
# Reference folds already computed in this process, by (garment instance, target, fold,
# world): an evaluation measures several starts of one task against the same reference,
# and pybullet's chaos would otherwise give each a slightly different one.
_REFERENCES: dict[tuple, np.ndarray] = {}
_MAX_REFERENCES = 64
_CHILD_FOLDER: str | None = None  # set in a prefetch child: where its references go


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
    if cache_key in backend.pending_references:
        _collect(backend, cache_key)
    if cache_key is not None and cache_key not in _REFERENCES:
        _load_stored(cache_key)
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


def flipped_over(canonical: np.ndarray) -> np.ndarray:
    """The canonical garment (centred in its own frame) turned over about its body axis:
    x mirrored and the layers' heights swapped, back side up, as a funnel may leave it
    (the reward counts it as canonical). The same positions as ``canonical[turn_index]``
    for the garment's exact mesh (:mod:`funnels.robots.sim.garments`)."""
    v = np.array(canonical, dtype=np.float64)
    out = v.copy()
    out[:, 0] = -v[:, 0]
    out[:, 2] = v[:, 2].max() + v[:, 2].min() - v[:, 2]
    return out


def remember(backend: "SimBackend", target: Pose2D, key: Hashable, vertices: np.ndarray) -> None:
    """Hand this process a reference computed elsewhere (e.g. by another worker, from disk)."""
    _keep(_cache_key(backend, target, key), np.asarray(vertices, dtype=np.float64))


def _cache_key(backend: "SimBackend", target: Pose2D, key: Hashable) -> tuple:
    task = backend.task
    # The goal (it depends on how the task was generated) and every setting that moves the
    # cloth (substeps, faults, plans), so no other task's or config's fold is handed back.
    settings = {k: v for k, v in backend.config_kwargs().items() if k != "seed"}
    return (task.category, task.instance_seed, task.vertex_budget, task.scene, round(target.x, 6),
            round(target.y, 6), round(target.theta, 6), key, repr(backend.world.config),
            hashlib.sha1(np.ascontiguousarray(task.goal_canonical).tobytes()).hexdigest(),
            repr(sorted(settings.items())))


def _keep(cache_key: tuple, vertices: np.ndarray) -> None:
    if len(_REFERENCES) >= _MAX_REFERENCES:
        _REFERENCES.pop(next(iter(_REFERENCES)))
    _REFERENCES[cache_key] = vertices.copy()
    if _CHILD_FOLDER is not None:  # a prefetch child: hand each reference over as it is made
        _store(cache_key, vertices)  # computed in a fresh process: repeatable
        tmp = os.path.join(_CHILD_FOLDER, f"{_file_name(cache_key)}.tmp.npy")
        np.save(tmp, vertices)
        os.replace(tmp, os.path.join(_CHILD_FOLDER, f"{_file_name(cache_key)}.npy"))  # whole, or not at all


def _file_name(cache_key: tuple) -> str:
    return hashlib.sha1(repr(cache_key).encode()).hexdigest()


# ------------------------------------------------------------------------ on disk
def store_dir() -> Path | None:
    """Where references computed in a fresh process are kept: ``$FUNNELS_CACHE_DIR/references``
    (an empty FUNNELS_CACHE_DIR turns the store off), else ``$XDG_CACHE_HOME/funnels/references``,
    else ``~/.cache/funnels/references``."""
    root = os.environ.get("FUNNELS_CACHE_DIR")
    if root is None:
        root = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "funnels")
    return Path(root) / "references" if root else None


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """A digest of everything a reference's vertices depend on besides its cache key."""
    import pybullet

    digest = hashlib.sha1(f"numpy {np.__version__} pybullet {pybullet.getAPIVersion()}".encode())
    package = Path(__file__).resolve().parents[2]
    for folder in ("robots", "skills", "perception"):
        for path in sorted((package / folder).rglob("*.py")):
            digest.update(path.relative_to(package).as_posix().encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


def stored_path(cache_key: tuple) -> Path | None:
    folder = store_dir()
    if folder is None:
        return None
    return folder / f"{hashlib.sha1((repr(cache_key) + code_version()).encode()).hexdigest()}.npy"


def _load_stored(cache_key: tuple) -> bool:
    """Put the stored reference for ``cache_key`` in this process's cache; False when there
    is none (or it cannot be read: it is then recomputed, and rewritten)."""
    path = stored_path(cache_key)
    if path is None or not path.exists():
        return False
    try:
        vertices = np.load(path, allow_pickle=False)
    except (OSError, ValueError):
        return False
    if vertices.ndim != 2 or vertices.shape[1] != 3 or not np.isfinite(vertices).all():
        return False
    _keep(cache_key, np.asarray(vertices, dtype=np.float64))
    return True


def _store(cache_key: tuple, vertices: np.ndarray) -> None:
    """Keep a reference on disk, whole or not at all; a store that cannot be written (a
    read-only home, a full disk) only costs the next run the time to recompute it."""
    path = stored_path(cache_key)
    if path is None:
        return
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp.npy")
        np.save(tmp, vertices)
        os.replace(tmp, path)
    except OSError:
        pass


# ------------------------------------------------------------------------ prefetching
# A reference needs only the task, and the run's own motions keep one core busy: it can be
# computed in a second process while the tree runs. A plain subprocess (not
# multiprocessing): it never re-runs the caller's main module, and one that dies is a
# return code, not a hang.
class Prefetch:
    """References being computed by one child process, handed over one by one."""

    def __init__(self, args: tuple, cache_keys: list[tuple]) -> None:
        self.waiting = set(cache_keys)
        self.folder = tempfile.mkdtemp(prefix="funnels_reference_")
        try:
            with open(os.path.join(self.folder, "job.pkl"), "wb") as f:
                pickle.dump(args, f)
        except Exception:
            shutil.rmtree(self.folder, ignore_errors=True)
            raise
        # This process's import path, so the job unpickles there; its own session: Ctrl-C
        # is the run's to handle (closing the backend ends the child).
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
        self.process = subprocess.Popen([sys.executable, "-m", __name__, self.folder], env=env,
                                        stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                        stderr=subprocess.DEVNULL, start_new_session=True)

    def result(self, cache_key: tuple) -> np.ndarray | None:
        """Wait for the reference of ``cache_key``: it, or None when the child ended without it."""
        path = os.path.join(self.folder, f"{_file_name(cache_key)}.npy")
        try:
            while not os.path.exists(path) and self.process.poll() is None:
                time.sleep(0.05)
            return np.load(path) if os.path.exists(path) else None
        except BaseException:  # Ctrl-C while waiting: the child must not outlive the run
            self.cancel()
            raise
        finally:
            self.waiting.discard(cache_key)
            if not self.waiting:
                self.cancel()

    def cancel(self) -> None:
        if self.process.poll() is None:
            self.process.kill()
        self.process.wait()
        shutil.rmtree(self.folder, ignore_errors=True)


def prefetch(backend: "SimBackend", target: Pose2D, keys: Hashable | list[Hashable], job: Job) -> None:
    """Start ``job(fresh_backend)`` in a child process, on a fresh backend with this one's
    config and task; the job must leave the reference for ``target`` and each of ``keys``
    (one key, or a list) in that backend's cache, as :func:`reference_configuration` does.
    The next reference_configuration call for the same target and a key waits for that
    reference (each is handed over as soon as it is made) instead of simulating here; if
    the child fails, it simulates here as before. References this process already has
    are given to the child, which does not make them again."""
    cache_keys = [_cache_key(backend, target, k) for k in (keys if isinstance(keys, list) else [keys])]
    missing = [k for k in cache_keys if k not in _REFERENCES and k not in backend.pending_references
               and not _load_stored(k)]
    if not missing:
        return
    known = {k: _REFERENCES[k] for k in cache_keys if k in _REFERENCES}
    pending = Prefetch((backend.config_kwargs(), backend.task, known, job), missing)
    for k in missing:
        backend.pending_references[k] = pending


def _collect(backend: "SimBackend", cache_key: tuple) -> None:
    result = backend.pending_references.pop(cache_key).result(cache_key)
    if result is not None:
        _keep(cache_key, np.asarray(result, dtype=np.float64))


def _child(folder: str) -> int:
    global _CHILD_FOLDER
    from .backend import SimBackend

    with open(os.path.join(folder, "job.pkl"), "rb") as f:
        config, task, known, job = pickle.load(f)
    _REFERENCES.update(known)
    _CHILD_FOLDER = folder
    sim = SimBackend(**config)
    try:
        sim.reset(task)
        job(sim)
        return 0
    finally:
        sim.close()


if __name__ == "__main__":
    from funnels.robots.sim.reference import _child as child  # the package's module, not __main__

    sys.exit(child(sys.argv[1]))
