"""A backend's generated tasks: made in a fresh process, kept on disk.

What a pybullet process simulated before changes what it simulates next (docs/sim.md), so
a backend that generated its task itself (a drop and a settle) would fold it a little
differently from one that loaded the same task from a file, as the benches do. So
:func:`generated_task` has a child process generate it and the backend only loads it:
every run of a seed starts from the same process state, the first as every later one.
The task is kept in ``tasks/`` of :func:`~.cache.cache_root`, named by everything it
depends on (the seed, the episode, the garment and generation settings, the world
config, the sim's code and the numpy and pybullet versions), so a later run skips the
generation (the default shirt task: 7.9 s of its 71 s, measured).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .cache import cache_root, write_whole
from .garments import seeds_for_split
from .tasks import BlowUp, GenerationConfig, Task, load_tasks, make_task, save_tasks
from .world import SimWorld, WorldConfig

SPARE_INSTANCES = 5  # garment instances a seed's reset tries before it gives up


@dataclass(frozen=True)
class TaskRequest:
    """Everything a generated task depends on besides the code."""

    category: str
    kind: str
    split: str
    seed: int
    episode: int
    vertex_budget: int
    scene: str
    world: WorldConfig
    generation: GenerationConfig


def generate_here(request: TaskRequest, world: SimWorld) -> tuple[Task, list[str]]:
    """The seed's task for this episode, generated in ``world``, and the garment instances
    skipped on the way. As ``generate_tasks`` does, an instance whose every drop blows up
    is skipped for the split's next one (the ironing scene's seed 7, measured: three
    blow-ups, and the tree crashed at its reset). Raises BlowUp when every spare did."""
    r = request
    skipped = []
    for inst in seeds_for_split(r.category, r.split, SPARE_INSTANCES, start=r.seed * 1000 + r.episode):
        try:
            task = make_task(r.category, r.kind, inst, r.seed * 7919 + r.episode, world=world,
                             vertex_budget=r.vertex_budget, gen=r.generation, scene=r.scene)
            return task, skipped
        except BlowUp as exc:
            skipped.append(f"{r.category} instance {inst} skipped: {exc}")
    raise BlowUp(f"no {r.category} task for seed {r.seed}: " + "; ".join(skipped))


def generated_task(request: TaskRequest, world: SimWorld | None = None) -> Task:
    """The task of ``request``: from the store, else generated in a child process (and
    stored). If the child cannot run at all, generated here (in ``world``, or a world of
    the request's config) with a warning."""
    path = stored_path(request)
    if path is not None and path.exists():
        try:
            return load_tasks(path)[0]
        except Exception:  # noqa: BLE001 - an unreadable file is made again and replaced
            pass
    try:
        task, skipped = _generate_in_child(request)
    except _ChildFailed as exc:
        warnings.warn(f"task generation in a fresh process failed ({exc}); generating in this one, "
                      "whose results can differ from a fresh process's", stacklevel=3)
        own = world is None
        world = world or SimWorld(request.world)
        try:
            task, skipped = generate_here(request, world)
        finally:
            if own:
                world.close()
    for text in skipped:
        warnings.warn(text, stacklevel=3)
    if path is not None:
        write_whole(path, lambda tmp: save_tasks([task], tmp))
    return task


def stored_path(request: TaskRequest) -> Path | None:
    root = cache_root()
    if root is None:
        return None
    return root / "tasks" / f"{hashlib.sha1((repr(request) + code_version()).encode()).hexdigest()}.npz"


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """A digest of what generation depends on besides the request: the sim's code and the
    numpy and pybullet versions."""
    import pybullet

    digest = hashlib.sha1(f"numpy {np.__version__} pybullet {pybullet.getAPIVersion()}".encode())
    for path in sorted(Path(__file__).resolve().parent.glob("*.py")):
        digest.update(path.name.encode())
        digest.update(path.read_bytes())
    return digest.hexdigest()


# ------------------------------------------------------------------------ the child
class _ChildFailed(RuntimeError):
    """The child ended without a task or a BlowUp to report."""


def _generate_in_child(request: TaskRequest) -> tuple[Task, list[str]]:
    # A plain subprocess, as reference.Prefetch: it never re-runs the caller's main module.
    folder = tempfile.mkdtemp(prefix="funnels_task_")
    try:
        with open(os.path.join(folder, "request.pkl"), "wb") as f:
            pickle.dump(request, f)
        env = dict(os.environ, PYTHONPATH=os.pathsep.join(p for p in sys.path if p))
        process = subprocess.Popen([_python(), "-m", __name__, folder], env=env, stdin=subprocess.DEVNULL,
                                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
        try:
            _, err = process.communicate()
        except BaseException:  # Ctrl-C while it generates: the child must not outlive the run
            process.kill()
            process.wait()
            raise
        result = os.path.join(folder, "result.json")
        if not os.path.exists(result):
            tail = err.decode(errors="replace").strip().splitlines()[-1:] or [f"exit status {process.returncode}"]
            raise _ChildFailed(tail[0])
        with open(result) as f:
            outcome = json.load(f)
        if outcome["error"]:
            raise BlowUp(outcome["error"])
        return load_tasks(os.path.join(folder, "task.npz"))[0], outcome["skipped"]
    except OSError as exc:  # no interpreter, no temporary folder
        raise _ChildFailed(str(exc)) from None
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def _python() -> str:
    return sys.executable


def _child(folder: str) -> int:
    with open(os.path.join(folder, "request.pkl"), "rb") as f:
        request = pickle.load(f)
    world = SimWorld(request.world)
    try:
        task, skipped = generate_here(request, world)
        save_tasks([task], os.path.join(folder, "task.npz"))
        outcome = {"error": None, "skipped": skipped}
    except BlowUp as exc:
        outcome = {"error": str(exc), "skipped": []}
    finally:
        world.close()
    with open(os.path.join(folder, "result.json"), "w") as f:  # last: the parent reads it as "done"
        json.dump(outcome, f)
    return 0


if __name__ == "__main__":
    from funnels.robots.sim.task_store import _child as child  # the package's module, not __main__

    sys.exit(child(sys.argv[1]))
