"""``funnels eval``: run a skill over a task set and report the paper's columns.

Each episode is a small tree (reset to the task, then the skill) run by the same runner
as ``funnels run``, so what is measured is what a tree does. Episodes run in parallel on
Ray: a local Ray by default, an existing cluster with ``ray_address``, or in this process
with ``workers=0`` (no Ray at all; what the tests use).
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import os
import math
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterator, Literal, Sequence

import numpy as np

from funnels.skills import resolve_checkpoint_path

COLUMNS = ("r_unf", "r_a", "r_c", "iou", "coverage")

FUNNEL_TREE = """
name: eval_funnel
blackboard: {{target: {target}}}
root:
  sequence:
    - reset_garment: {{tasks: "{tasks}", index: {index}}}
    - canonicalize_align:
        target: "{{target}}"
        until: {until}
        max_steps: {steps}
        policy: {policy}
        primitives: {primitives}
        metrics: "{{funnel}}"{skill}
"""


@dataclass
class EpisodeResult:
    index: int
    history: list[dict[str, Any]]  # metrics after 0, 1, ... actions
    wall: float
    error: str = ""  # the episode broke (no history)
    ended: str = ""  # why the funnel stopped before its last step ("" when it ran them all)

    def final(self) -> dict[str, Any]:
        return self.history[-1] if self.history else {}

    def best(self) -> dict[str, Any]:
        return max(self.history, key=lambda m: m["iou"]) if self.history else {}


def run_funnel_episode(tasks: str, index: int, *, policy: Any = "expert", primitives: str = "both",
                       steps: int = 10, backend: dict[str, Any] | None = None, stop_iou: float | None = None,
                       target: dict[str, float] | None = None, images: str | None = None,
                       refling_after: int | None | Literal["skill"] = "skill") -> EpisodeResult:
    """One funnel episode on task ``index`` of ``tasks``, in this process. ``images``: a
    folder for the final view (RGB, depth) and the simulator's keypoints on it, so a
    keypoint detector can be measured on funnelled garments afterwards (bench/keypoint_funnelled.py).
    ``refling_after``: canonicalize_align's (None: never force a fling); "skill": its default."""
    import py_trees

    from funnels.behaviours import runner
    from funnels.behaviours.tick_log import NullLog
    from funnels.robots.base import make_backend

    target = target or {"x": 0.0, "y": 0.0, "theta": 0.0}
    until = json.dumps({"iou": stop_iou}) if stop_iou is not None else "{iou: null}"
    skill = "" if refling_after == "skill" else f"\n        refling_after: {json.dumps(refling_after)}"
    text = FUNNEL_TREE.format(target=json.dumps(target), tasks=tasks, index=index, until=until, steps=steps,
                              policy=json.dumps(policy), primitives=primitives, skill=skill)
    start = time.monotonic()
    built = tree_from_text(text, "episode")
    sim = make_backend("sim", backend or {})
    try:
        run = runner.run(built, sim, NullLog(), max_ticks=200_000)
        history = list((py_trees.blackboard.Blackboard.storage.get("/funnel") or {}).get("history", []))
        if images:
            save_final_view(Path(images), index, sim.observe(), history[-1] if history else {})
    except Exception as exc:  # one broken episode must not end the evaluation
        return EpisodeResult(index, [], time.monotonic() - start, error=f"{type(exc).__name__}: {exc}")
    finally:
        sim.close()
    # Every episode without an early stop fails ("not converged after N steps"); one that
    # failed short of its steps says why.
    early = run.status == "FAILURE" and len(history) - 1 < steps
    return EpisodeResult(index, history, time.monotonic() - start, ended=run.reason if early else "")


def save_final_view(folder: Path, index: int, obs: Any, metrics: dict[str, Any]) -> None:
    """``NNN_final.png``, ``NNN_final_depth.npy`` and ``NNN_final_keypoints.json`` (the
    simulator's keypoints, unchecked: a garment left crumpled has implausible ones, and the
    final metrics)."""
    _save_image(folder / f"{index:03d}_final.png", obs.rgb)
    np.save(folder / f"{index:03d}_final_depth.npy", obs.depth.astype(np.float32))
    _save_truth_keypoints(folder / f"{index:03d}_final_keypoints.json", obs, metrics)


def _save_truth_keypoints(path: Path, obs: Any, metrics: dict[str, Any] | None = None) -> None:
    """The simulator's keypoints of the view, as ``detect_keypoints`` writes its own (points,
    pixels), with ``detector: truth``: bench/keypoint_funnelled.py scores detectors on it."""
    truth = obs.truth or {}
    points = {name: np.asarray(p, dtype=float).tolist() for name, p in truth.get("keypoints", {}).items()}
    pixels = dict(zip(points, obs.camera.table_to_pixel(np.asarray(list(points.values()))).tolist())) if points else {}
    path.write_text(json.dumps({"category": truth.get("category"), "detector": "truth", "points": points,
                                "pixels": pixels, "metrics": metrics or {}}, default=float))


def evaluate_funnel(tasks: str, *, n: int | None = None, workers: int = 2, ray_address: str | None = None,
                    progress: bool = True, out: Path | None = None, resume: bool = False,
                    indices: Sequence[int] | None = None, **episode: Any) -> list[EpisodeResult]:
    """Every task of the file (or the first ``n``, or those in ``indices``), in parallel workers.

    ``out``: episodes.csv and episodes.json there are rewritten after every episode, so
    Ctrl-C keeps what ran. ``resume``: the episodes already in ``out`` are kept and only
    the others run, when ``out`` holds the same run (task file content, episode settings,
    code); a folder holding another run is refused, so no table mixes two (a long table
    can then be finished in several sittings).
    """
    from funnels.robots.sim.tasks import load_tasks

    indices = task_indices(tasks, len(load_tasks(tasks)), n, indices)
    run = run_key(tasks, episode) if out is not None else {}  # reads every source file: only to save
    stored = read_results(out, run, finished=set(indices)) if resume and out is not None else []
    results = [r for r in stored if r.index in indices]
    others = [r for r in stored if r.index not in indices]  # the row's other tasks: written back as they were
    done = {r.index for r in results}
    if resume and out is not None and done >= set(indices):
        return sorted(results, key=lambda r: r.index)  # finished already (perhaps at an older code version)
    bar = _bar(progress, len(indices) - len(done))
    path = str(Path(tasks).resolve())
    jobs = [(path, i) for i in indices if i not in done]
    for result in map_jobs(run_funnel_episode, jobs, workers, ray_address, for_workers(episode)):
        results.append(result)
        _tick(bar, result)
        if out is not None:
            write_results(sorted(others + results, key=lambda r: r.index), out, run)
    if bar is not None:
        bar.close()
    return sorted(results, key=lambda r: r.index)


def task_indices(tasks: str, count: int, n: int | None, indices: Sequence[int] | None) -> list[int]:
    """The tasks an evaluation runs: ``indices`` (checked against the file), else the first ``n``."""
    if indices is None:
        return list(range(count if n is None else min(n, count)))
    if any(not 0 <= i < count for i in indices):
        raise ValueError(f"task indices {sorted(set(indices))} are not all in {tasks} (it holds {count} tasks)")
    return sorted(set(indices))


def run_key(tasks: str, episode: dict[str, Any]) -> dict[str, Any]:
    """What makes two evaluations the same run: the task file's content, the episode
    settings and the code (the digest the stored reference folds are named by)."""
    from funnels.robots.sim.reference import code_version

    settings = {k: v for k, v in episode.items() if k not in ("images", "references")}  # where outputs go
    key = {"tasks": task_digest(tasks),
           "episode": json.loads(json.dumps(settings, sort_keys=True, default=repr)), "code": code_version()}
    checkpoint = policy_checkpoint(episode.get("policy"))
    if checkpoint is not None:  # a checkpoint trained again at the same path is another run
        found = resolve_checkpoint_path(checkpoint)
        if not found.is_file():
            raise ValueError(f"policy checkpoint {checkpoint}: no such file")
        key["checkpoint"] = hashlib.sha1(found.read_bytes()).hexdigest()
    return key


def for_workers(episode: dict[str, Any]) -> dict[str, Any]:
    """The episode settings as the workers get them: a policy checkpoint's path made
    absolute (a Ray worker's working directory need not be this one); the run's key keeps
    the path as given, so the same row resumes from another checkout."""
    checkpoint = policy_checkpoint(episode.get("policy"))
    if checkpoint is None:
        return episode
    (name, options), = episode["policy"].items()
    return {**episode, "policy": {name: {**options, "checkpoint": str(resolve_checkpoint_path(checkpoint).resolve())}}}


def policy_checkpoint(policy: Any) -> str | None:
    """The checkpoint file of a policy spec (``{name: {checkpoint: FILE}}``), if any."""
    if isinstance(policy, dict) and len(policy) == 1:
        options = next(iter(policy.values()))
        if isinstance(options, dict) and isinstance(options.get("checkpoint"), str):
            return options["checkpoint"]
    return None


def task_digest(tasks: str | Path) -> str:
    """A digest of a task file's arrays (not its bytes: the zip inside an .npz stamps the
    time it was written, so the same tasks generated again would look like others)."""
    digest = hashlib.sha1()
    with np.load(Path(tasks), allow_pickle=False) as z:
        for name in sorted(z.files):
            a = np.ascontiguousarray(z[name])
            digest.update(f"{name} {a.dtype.str} {a.shape}".encode())
            digest.update(a.tobytes())
    return digest.hexdigest()


def read_results(out: Path, run: dict[str, Any], finished: set[int] | None = None) -> list[EpisodeResult]:
    """The episodes ``write_results`` left in ``out`` for ``run`` (none when there are none).

    A run holding every task of ``finished`` is returned even when its code version is
    older: a finished row of a long table stays valid, labelled with its version, after
    the code moves on; an unfinished one is resumed only at the version it began with.

    Raises:
        StaleRun: ``out`` holds an unfinished run of another code version.
        ValueError: ``out`` holds another run's episodes, or an unreadable file.
    """
    path = Path(out) / "episodes.json"
    if not path.exists():
        return []
    try:
        stored = json.loads(path.read_text())
        episodes = [EpisodeResult(**e) for e in stored["episodes"]]
        stored_run = stored["run"]
    except (ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not an episodes file of this version ({type(exc).__name__}: {exc}); "
                         "use another output folder") from None
    check_same_run(path, stored_run, run, len(episodes),
                   finished=finished is not None and finished <= {e.index for e in episodes})
    return episodes


class StaleRun(ValueError):
    """An output folder holds an unfinished run of another code version: it can only be
    started afresh."""


def check_same_run(path: Path, stored: dict[str, Any], run: dict[str, Any], count: int, finished: bool) -> None:
    """Refuse to go on with ``count`` stored episodes of ``stored`` unless it is ``run``; a
    ``finished`` run may be of another code version (it is kept as it is)."""
    differ = [k for k in run if stored.get(k) != run[k]]
    if differ == ["code"] and finished:
        return
    if differ == ["code"]:
        raise StaleRun(f"{path}: holds {count} episodes of an unfinished run at another code version "
                       f"({stored.get('code')}, this is {run['code']}); a run goes on only at the version "
                       "it began with: use another output folder to start afresh")
    if differ:
        raise ValueError(f"{path}: holds another run (its {', '.join(differ)} differ from this one's); "
                         "use another output folder to start afresh")


def summarise(results: Sequence[EpisodeResult]) -> dict[str, dict[str, tuple[float, float]]]:
    """Mean and standard error of each column, after the final step and at the best-IoU step."""
    ok = [r for r in results if r.history]
    out: dict[str, dict[str, tuple[float, float]]] = {}
    for which in ("final", "best"):
        rows = [r.final() if which == "final" else r.best() for r in ok]
        out[which] = {}
        for col in (*COLUMNS, "steps"):
            values = np.array([row[col] for row in rows if col in row], dtype=float)
            if len(values):
                se = float(values.std(ddof=1) / math.sqrt(len(values))) if len(values) > 1 else 0.0
                out[which][col] = (float(values.mean()), se)
    return out


def format_table(summary: dict[str, dict[str, tuple[float, float]]], label: str) -> str:
    """The paper's columns as "mean ± standard error", one row for final and one for best."""
    cols = (*COLUMNS, "steps")
    lines = [f"{'':<24}" + "".join(f"{c:>16}" for c in cols)]
    for which in ("final", "best"):
        cells = []
        for c in cols:
            if c in summary[which]:
                mean, se = summary[which][c]
                cells.append(f"{mean:>9.3f} ± {se:<4.3f}")
            else:
                cells.append(f"{'-':>16}")
        lines.append(f"{label + ' (' + which + ')':<24}" + "".join(cells))
    return "\n".join(lines)


def write_results(results: Sequence[EpisodeResult], out: Path,
                  run: dict[str, Any] | None = None) -> tuple[Path, Path]:
    """Per-episode CSV (final and best rows) and the whole history as JSON, with the
    :func:`run_key` it belongs to; each file is replaced whole (never half-written)."""
    out.mkdir(parents=True, exist_ok=True)
    csv_path, json_path = out / "episodes.csv", out / "episodes.json"
    with _replacing(csv_path) as fh:
        writer = csv.writer(fh)
        writer.writerow(["task", "which", *COLUMNS, "steps", "wall_s", "error", "ended"])
        for r in results:
            for which, row in (("final", r.final()), ("best", r.best())):
                writer.writerow([r.index, which, *(row.get(c, "") for c in (*COLUMNS, "steps")), f"{r.wall:.1f}",
                                 r.error, r.ended])
    with _replacing(json_path) as fh:
        fh.write(json.dumps({"run": run or {}, "episodes": [r.__dict__ for r in results]}, indent=1, default=float))
    return csv_path, json_path


def _bar(enabled: bool, total: int, desc: str = "funnels eval", unit: str = "episode") -> Any:
    if not enabled:
        return None
    from funnels.behaviours.progress import progress_bar

    return progress_bar(total, desc, unit)


def _tick(bar: Any, result: EpisodeResult) -> None:
    if bar is not None:
        bar.update(1)
        if result.history:
            bar.set_postfix_str(f"task {result.index}: IoU {result.final()['iou']:.2f} after "
                                f"{len(result.history) - 1} steps")
    if result.error:
        print(f"funnels eval: task {result.index}: {result.error}", file=sys.stderr)
    elif result.ended:
        print(f"funnels eval: task {result.index}: stopped after {len(result.history) - 1} steps: {result.ended}",
              file=sys.stderr)


# ----------------------------------------------------------------------------- folding
FOLD_STARTS = ("crumpled", "coverage", "fling", "funnel")
"""The folding table's rows: the heuristic on the task's crumpled start, after flings for
coverage only (FlingBot's aim: the ``coverage_fling`` policy, blind to the target), after
the policy's flings only (the expert's are aligned to the target), and after the full
funnel (canonicalize-align)."""

COVERAGE_UNTIL = 0.85
"""The coverage row stops flinging at this coverage (position-blind, as FlingBot's goal;
one fling in this sim leaves 0.85-0.9), the other rows at the funnel's IoU."""

RESET_TREE = """
name: eval_reset
root:
  reset_garment: {{tasks: "{tasks}", index: {index}}}
"""

FUNNEL_KEYPOINTS_TREE = """
name: eval_funnel_keypoints
blackboard: {{target: {target}}}
root:
  sequence:
    - reset_garment: {{tasks: "{tasks}", index: {index}}}
    - retry:
        attempts: {attempts}
        child:
          sequence:
            - canonicalize_align:
                target: "{{target}}"
                until: {until}
                max_steps: {steps}
                policy: {policy}
                metrics: "{{funnel}}"
{detect}
"""
"""The funnel row: trees/subtrees/funnel_keypoints.yaml (what fold_shirt.yaml runs) with
the evaluation's policy, steps and detector."""

FOLD_TREE = """
name: eval_fold
root:
  sequence:
{detect}
{folds}
"""
def detector_chain(spec: str) -> list[str]:
    """The detectors of ``spec``, tried in this order (``"learned,template"``: the learned
    one, and the template where the learned one refuses)."""
    import typing

    from funnels.skills.keypoints import Detector

    known = typing.get_args(Detector)
    names = [name.strip() for name in spec.split(",")]
    if any(name not in known for name in names) or len(set(names)) != len(names):
        raise ValueError(f"detector {spec!r}: expected one of {', '.join(known)}, or several "
                         f"comma-separated, each once, tried in order")
    return names


def detect_step(spec: str, indent: int) -> str:
    """The keypoint step of an evaluation tree, as a sequence item at ``indent``: one
    ``detect_keypoints``, or a selector trying a chain of detectors in order."""
    def detect(name: str) -> str:
        return f'- detect_keypoints: {{detector: {name}, keypoints: "{{keypoints}}"}}'

    names, pad = detector_chain(spec), " " * indent
    if len(names) == 1:
        return pad + detect(names[0])
    children = "\n".join(f"{pad}      {detect(name)}" for name in names)
    return f"{pad}- selector:\n{pad}    name: keypoints\n{pad}    children:\n{children}"


def funnel_keypoints_text(tasks: str, index: int, *, target: dict[str, float], until: str, steps: int,
                          policy: Any, detector: str, attempts: int) -> str:
    """The funnel row's tree (what trees/subtrees/funnel_keypoints.yaml runs): up to
    ``attempts`` funnels of task ``index``, each after the first from a fresh fling, until
    ``detector`` (one, or a chain) finds the keypoints. ``until``: its YAML mapping."""
    return FUNNEL_KEYPOINTS_TREE.format(target=json.dumps(target), tasks=tasks, index=index, until=until, steps=steps,
                                        policy=json.dumps(policy), detect=detect_step(detector, 12),
                                        attempts=attempts)


def fold_tree_text(category: str, detect: str, speed: float | None = None) -> str:
    """``detect`` (a :func:`detect_step`, or "" when the keypoints are given), then the
    category's folds, at ``speed`` when given (else the fold skills' own)."""
    from funnels.skills.fold import FOLD_SEQUENCES

    speed_field = "" if speed is None else f", speed: {speed}"
    folds = "\n".join(f'    - {name}: {{keypoints: "{{keypoints}}"{speed_field}}}' for name, _ in FOLD_SEQUENCES[category])
    return FOLD_TREE.format(detect=detect, folds=folds)


MEASURE_TREE = """
name: eval_measure
blackboard: {{target: {target}}}
root:
  measure_fold: {{target: "{{target}}", garment: {category}, result: "{{fold}}"}}
"""


FAULT_SEPARATOR = " | "  # between a row's faults (reasons themselves hold "; ")


@dataclass
class FoldResult:
    index: int
    start: str  # one of FOLD_STARTS
    success: bool = False  # by R_unf, as measure_fold decides
    r_unf: float = math.nan
    r_ca: float = math.nan
    halves_gap: float = math.nan  # mean distance of each vertex from its mirror partner / scale (pants: low folded)
    flipped: bool = False  # the fold lay flipped over, measured against the reference turned over
    iou: float = math.nan  # of the garment when the fold began
    steps: int = 0  # unfolding actions taken
    attempts: int = 0  # funnels run (the funnel row: each after the first from a fresh fling)
    fold_error: str = ""  # why the fold skills refused or failed ("" when they ran)
    detector: str = ""  # whose keypoints the folds were planned from (a chain's first that found them)
    place_error: float = math.nan  # the last fold: farthest its let-go cloth came to rest from the release (m)
    faults: str = ""  # every refused motion's reason and every cloth fault gone on from, " | "-joined (what a
    # FaultLimits change could alter: a row without a stretch fault is the same under a higher limit)
    wall: float = 0.0
    error: str = ""  # the episode itself broke (then it counts as a failure)


def run_fold_episode(tasks: str, index: int, start: str, *, policy: Any = "expert", steps: int = 10,
                     stop_iou: float | None = 0.75, fling_steps: int = 3, detector: str = "template",
                     funnel_attempts: int = 3,
                     backend: dict[str, Any] | None = None, target: dict[str, float] | None = None,
                     images: str | None = None, references: str | None = None) -> FoldResult:
    """Task ``index`` unfolded as ``start`` says, folded and measured, in this process.
    ``images``: a folder for the camera images before and after the fold. ``references``:
    a folder where the task's reference fold is kept, so the rows of one task (in other
    worker processes) compute it once. The funnel row runs what fold_shirt.yaml does:
    up to ``funnel_attempts`` funnels (each after the first starting with a fling) until
    the keypoints are found; the other rows detect keypoints wherever their start left
    the garment.

    The reference fold is computed first, on the fresh backend: pybullet's results depend
    on what ran before in the process, so a reference made after the row's own actions
    would differ from row to row (in a fresh process it is the same every time).
    """
    from funnels.behaviours import runner
    from funnels.behaviours.tick_log import NullLog
    from funnels.robots.base import make_backend
    from funnels.skills.canonicalize import Target
    from funnels.skills.measure import measure
    import py_trees

    from funnels.robots.sim.tasks import load_tasks
    from funnels.skills.fold import FOLD_SEQUENCES

    backend = backend or {}
    task = load_tasks(tasks)[index]
    category = task.category  # the fold follows the garment in the file
    if category not in FOLD_SEQUENCES:
        raise ValueError(f"no fold heuristic for category {category!r} (known: {', '.join(FOLD_SEQUENCES)})")
    if start not in FOLD_STARTS:
        raise ValueError(f"unknown fold start {start!r} (known: {', '.join(FOLD_STARTS)})")
    target = target or {"x": 0.0, "y": 0.0, "theta": 0.0}
    until = json.dumps({"iou": stop_iou}) if stop_iou is not None else "{iou: null}"
    if start == "coverage":  # FlingBot's row: its own target-blind policy and stopping rule
        policy, until = "coverage_fling", json.dumps({"iou": None, "coverage": COVERAGE_UNTIL})
    funnel_row = start == "funnel"
    texts = {
        "reset": RESET_TREE.format(tasks=tasks, index=index),
        "unfold": funnel_keypoints_text(tasks, index, target=target, until=until, steps=steps, policy=policy,
                                        detector=detector, attempts=funnel_attempts) if funnel_row else
        FUNNEL_TREE.format(target=json.dumps(target), tasks=tasks, index=index, steps=fling_steps,
                           until=until, policy=json.dumps(policy), primitives="fling", skill=""),
        "measure": MEASURE_TREE.format(target=json.dumps(target), category=category),
    }
    fold_text = fold_tree_text(category, "" if funnel_row else detect_step(detector, 4))
    pose = Target.model_validate(target).pose()
    t0 = time.monotonic()
    result = FoldResult(index, start)
    sim = make_backend("sim", backend)
    motions: list[Any] = []  # every motion the episode started
    try:
        trees = {name: tree_from_text(text, name) for name, text in texts.items()}
        sim.reset(task)
        reference = task_references(sim, tasks, index, target, references)
        if images:  # the reference fold, as the camera would see it (the row resets the garment)
            sim.world.set_vertices(reference)
            _save_image(Path(images) / f"{index:03d}_reference.png", sim.observe().rgb)
        started = sim.start
        sim.start = lambda action: motions.append(started(action)) or motions[-1]
        try:
            unfolded = unless_interrupted(runner.run(trees["reset" if start == "crumpled" else "unfold"], sim,
                                                     NullLog(), max_ticks=200_000))
        finally:
            result.steps = len(motions)  # the unfolding actions (so far, if it broke)
            result.attempts = int((py_trees.blackboard.Blackboard.storage.get("/funnel") or {}).get("attempt", 0))
        before = sim.observe()
        result.iou = measure(before, pose)["iou"]
        used = None  # the keypoints the folds were planned from
        if funnel_row and unfolded.status != "SUCCESS":
            result.fold_error = unfolded.reason  # no keypoints after every attempt: the tree stops here
        else:
            keypoints = py_trees.blackboard.Blackboard.storage.get("/keypoints") if funnel_row else None
            fold_tree = tree_from_text(fold_text, "fold", overrides={"keypoints": keypoints} if funnel_row else None)
            folded = unless_interrupted(runner.run(fold_tree, sim, NullLog(), max_ticks=200_000))
            used = py_trees.blackboard.Blackboard.storage.get("/keypoints")  # before the next tree clears it
            result.detector = (used or {}).get("detector", "")
            if folded.status != "SUCCESS":
                result.fold_error = folded.reason
            else:  # the last motion was the last fold's
                result.place_error = worst_place_error(getattr(sim, "last_motion_info", None))
        measured = unless_interrupted(runner.run(trees["measure"], sim, NullLog(), max_ticks=1000))
        if measured.status != "SUCCESS":
            raise RuntimeError(measured.reason)
        fold = py_trees.blackboard.Blackboard.storage["/fold"]
        result.success = bool(fold["success"]) and not result.fold_error  # as the tree: it stops there
        result.r_unf, result.r_ca, result.flipped = fold["r_unf"], fold["r_ca"], bool(fold.get("flipped"))
        result.halves_gap = float(fold.get("halves_gap", math.nan))
        if images:
            after = sim.observe()  # one render for the picture and the mesh
            # The simulator's keypoints only of a view the folds started from: a funnel that
            # never converged is not a funnelled view to score a detector on.
            save_fold_images(Path(images), result, before.rgb, after.rgb, used, before.depth,
                             truth=before if used is not None else None)
            np.save(Path(images) / f"{index:03d}_{start}_after_vertices.npy",  # to measure it again another way
                    np.asarray(after.truth["vertices"], dtype=np.float32))
    except Exception as exc:  # one broken episode must not end the evaluation
        result.error = f"{type(exc).__name__}: {exc}"
    finally:
        result.faults = FAULT_SEPARATOR.join(motion_faults(motions))
        sim.close()
    result.wall = time.monotonic() - t0
    return result


def motion_faults(motions: Sequence[Any]) -> list[str]:
    """What went wrong in these motions, in order: each refused one's reason, and the cloth
    faults the sim undid and went on from (``SimMotion.recovered``)."""
    from funnels.robots.base import MotionStatus

    out = []
    for m in motions:
        out += list(getattr(m, "recovered", ()))
        if m.status is MotionStatus.FAILURE:
            out.append(m.reason)
    return out


def tree_from_text(text: str, name: str, overrides: dict[str, Any] | None = None) -> Any:
    """A tree from YAML text (the loader reads files: its errors name a file and line)."""
    from funnels.behaviours.loader import load_tree

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"{name}.yaml"
        path.write_text(text)
        return load_tree(path, overrides=overrides)


def unless_interrupted(result: Any) -> Any:
    """The runner catches Ctrl-C and reports it; here it must end the evaluation."""
    if result.status == "INTERRUPTED":
        raise KeyboardInterrupt
    return result


def save_fold_images(folder: Path, r: FoldResult, before: np.ndarray, after: np.ndarray,
                 keypoints: dict[str, Any] | None = None, depth: np.ndarray | None = None,
                 truth: Any = None) -> None:
    """Before and after the fold, and the keypoints the fold used drawn on the before image
    (where they were detected: is a failed fold the keypoints' fault or the fold's?), also
    as JSON, with the before depth image: a detector can be tried again on the same view.
    ``truth``: the before observation, whose simulator keypoints go to
    ``NNN_START_truth_keypoints.json`` (what bench/keypoint_funnelled.py scores against)."""
    for name, rgb in (("before", before), ("after", after)):
        _save_image(folder / f"{r.index:03d}_{r.start}_{name}.png", rgb)
    if truth is not None:
        _save_truth_keypoints(folder / f"{r.index:03d}_{r.start}_truth_keypoints.json", truth, {"iou": r.iou})
    if depth is not None:
        np.save(folder / f"{r.index:03d}_{r.start}_before_depth.npy", depth.astype(np.float32))
    if keypoints:
        (folder / f"{r.index:03d}_{r.start}_keypoints.json").write_text(json.dumps(keypoints, default=float))
    if keypoints and keypoints.get("pixels"):
        from funnels.skills.keypoints import mark_keypoints

        _save_image(folder / f"{r.index:03d}_{r.start}_keypoints.png", mark_keypoints(before.copy(), keypoints["pixels"]))


def _save_image(path: Path, rgb: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def evaluate_fold(tasks: str, *, n: int | None = None, starts: Sequence[str] = FOLD_STARTS, workers: int = 2,
                  ray_address: str | None = None, progress: bool = True, out: Path | None = None,
                  resume: bool = False, indices: Sequence[int] | None = None, **episode: Any) -> list[FoldResult]:
    """Every task of the file (or the first ``n``, or those in ``indices``) from each start,
    in parallel workers. ``out``: folds.csv there is rewritten after every episode, so
    Ctrl-C keeps what ran. ``resume``: as :func:`evaluate_funnel`'s (the run's key is in
    ``out``/run.json)."""
    from funnels.robots.sim.tasks import load_tasks

    count = len(load_tasks(tasks))
    path = str(Path(tasks).resolve())
    indices = task_indices(tasks, count, n, indices)
    jobs = [(path, i, s) for s in starts for i in indices]
    wanted = {job[1:] for job in jobs}
    run = run_key(tasks, episode) if out is not None else {}
    # Resuming keeps every row of the run stored there (other starts too), runs the missing.
    results = _resumed_folds(Path(out), run, wanted) if resume and out is not None else []
    done = {(r.index, r.start) for r in results}
    jobs = [job for job in jobs if job[1:] not in done]
    if jobs and out is not None:
        Path(out).mkdir(parents=True, exist_ok=True)
        with _replacing(Path(out) / "run.json") as fh:
            fh.write(json.dumps(run, indent=1))
    # One reference job per task, in its own process, before the task's rows: every row of
    # a task measures against it, and an episode's pybullet history is the same whichever
    # starts run beside it (one made first in the episode's own process is another history).
    # A task's rows start as soon as its reference is stored, not after every task's.
    first: dict[int, tuple] = {}
    if episode.get("references"):
        first = {i: (path, i) for i in sorted({i for _, i, _ in jobs})}
    keep = {k: episode[k] for k in ("backend", "target", "references") if k in episode}
    bar = _bar(progress, len(jobs)) if jobs else None
    made = 0
    for kind, value in map_jobs_after(store_reference_fold, first, keep, run_fold_episode, jobs, for_workers(episode),
                                      needs=lambda job: job[1], workers=workers, ray_address=ray_address):
        if kind == "first":
            made += 1
            if bar is not None:
                bar.set_postfix_str(f"reference fold of task {value} stored ({made}/{len(first)})")
            continue
        results.append(value)
        _tick_fold(bar, value)
        if out is not None:
            write_fold_results(sorted(results, key=_fold_order), out)
    if bar is not None:
        bar.close()
    return sorted((r for r in results if (r.index, r.start) in wanted), key=_fold_order)


def worst_place_error(motion_info: dict[str, Any] | None) -> float:
    """A fold motion's farthest let-go cloth from its release point, at rest (m; NaN: none)."""
    placed = (motion_info or {}).get("place_error") or {}
    return max(placed.values(), default=math.nan)


def _fold_order(r: FoldResult) -> tuple[int, int]:
    """Tables list folds by task, then by start in the paper's row order."""
    return r.index, FOLD_STARTS.index(r.start)


def store_reference_fold(tasks: str, index: int, *, backend: dict[str, Any] | None = None,
                         target: dict[str, float] | None = None, references: str, speed: float | None = None) -> int:
    """Compute task ``index``'s reference folds in this (fresh) process and keep them in
    ``references`` for the rows; a reference that blows up is left for the rows to report.
    ``speed``: the folds' speed while holding the cloth (default: the fold skills')."""
    from funnels.robots.base import make_backend
    from funnels.robots.sim.tasks import load_tasks

    sim = make_backend("sim", backend or {})
    try:
        sim.reset(load_tasks(tasks)[index])
        task_references(sim, tasks, index, target or {"x": 0.0, "y": 0.0, "theta": 0.0}, references, speed)
    except Exception:  # noqa: BLE001 - the row that needs it reports the reason
        pass
    finally:
        sim.close()
    return index


def task_references(sim: Any, tasks: str, index: int, target: dict[str, float],
                     references: str | None, speed: float | None = None) -> np.ndarray:
    """Task ``index``'s reference fold in ``sim``'s cache, from ``references`` where stored
    there, else computed now (and stored)."""
    from funnels.robots.sim.reference import remember
    from funnels.skills.canonicalize import Target
    from funnels.skills.episode import REFERENCE_LIFT, REFERENCE_SPEED, reference_fold, reference_key

    speed = REFERENCE_SPEED if speed is None else speed
    category, pose = sim.task.category, Target.model_validate(target).pose()
    stored = None
    if references:
        stored = reference_path(references, tasks, index, category, target, reference_settings(sim), speed)
        if stored.exists():
            remember(sim, pose, reference_key(category, REFERENCE_LIFT, speed), np.load(stored))
    fold = reference_fold(sim, pose, category, speed=speed)
    if stored is not None and not stored.exists():
        _save_reference(stored, fold)
    return fold


def reference_settings(sim: Any) -> dict[str, Any]:
    """The backend settings a reference fold depends on: every one, defaults included (a
    new default, such as the cloth at rest before a pick&place, makes new references),
    the task seed aside."""
    return {k: v for k, v in sim.config_kwargs().items() if k != "seed"}


def reference_path(references: str, tasks: str, index: int, category: str, target: dict[str, float],
                    settings: dict[str, Any], speed: float) -> Path:
    """Where task ``index``'s reference fold is kept: named by the task file's content (not
    its path, so a copy of the file elsewhere finds the same references), target, the
    backend's :func:`reference_settings` and the code that computes it (a code change
    makes new references, as in the user's store)."""
    from funnels.robots.sim.reference import code_version

    tag = hashlib.sha1(json.dumps([task_digest(tasks), target, settings, speed, code_version()], sort_keys=True,
                                  default=repr).encode()).hexdigest()[:10]
    return Path(references) / f"{index:03d}_{category}_{tag}.npy"


def _save_reference(stored: Path, reference: np.ndarray) -> None:
    stored.parent.mkdir(parents=True, exist_ok=True)
    tmp = stored.with_suffix(f".{os.getpid()}.npy")
    np.save(tmp, reference)
    os.replace(tmp, stored)  # whole, or not at all


class RayJoinError(ValueError):
    """``--ray-address`` named a cluster this process could not join."""


def init_ray(workers: int, ray_address: str | None) -> Any:
    """Ray, joined to ``ray_address`` or started locally with ``workers`` CPUs (once)."""
    import ray

    if not ray.is_initialized():
        if ray_address:
            try:
                ray.init(address=ray_address, log_to_driver=False)
            except ConnectionError as exc:
                # Ray >= 2.59 starts a cluster with token authentication on, and a driver in
                # another mode is refused with only a retry log (measured with `ray start`).
                raise RayJoinError(
                    f"--ray-address {ray_address}: could not join that Ray cluster ({exc}); run funnels with "
                    "the cluster's RAY_AUTH_MODE and, in token mode, its token (RAY_AUTH_TOKEN or "
                    "~/.ray/auth_token)") from None
        else:
            ray.init(num_cpus=max(workers, 1), include_dashboard=False, log_to_driver=False)
    return ray


def map_jobs(fn: Any, jobs: list[tuple], workers: int, ray_address: str | None, kwargs: dict[str, Any]) -> Any:
    """``fn(*job, **kwargs)`` for each job, as they finish: here, or on Ray with a fresh
    worker process per job (pybullet's results depend on what ran before in a process;
    a fresh one makes each episode reproducible on its own)."""
    if workers == 0 and ray_address is None:
        for job in jobs:
            yield fn(*job, **kwargs)
        return
    ray = init_ray(workers, ray_address)
    remote = ray.remote(num_cpus=1, max_calls=1)(fn)
    pending = [remote.remote(*job, **kwargs) for job in jobs]
    try:
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            yield ray.get(done[0])
    except KeyboardInterrupt:
        for ref in pending:
            ray.cancel(ref, force=True)
        raise


def map_jobs_after(first_fn: Any, first: dict[Any, tuple], first_kwargs: dict[str, Any], fn: Any, jobs: list[tuple],
                   kwargs: dict[str, Any], *, needs: Any, workers: int, ray_address: str | None) -> Any:
    """:func:`map_jobs` for jobs that each wait for one job of ``first`` (keyed by
    ``needs(job)``; e.g. a task's reference fold before its rows). Yields ``("first",
    value)`` and ``("job", value)`` as they finish. On Ray, one job per CPU of the
    cluster runs at once, each free CPU taking the earliest job that can start in the
    order prerequisite, its first job, next prerequisite, ..., so results come from the
    start of a long run (left to itself, Ray ran every prerequisite first: measured).
    Here (no workers) every ``first`` job runs, then the jobs, in order (one process:
    its history as it was)."""
    if workers == 0 and ray_address is None:
        for args in first.values():
            yield "first", first_fn(*args, **first_kwargs)
        for job in jobs:
            yield "job", fn(*job, **kwargs)
        return
    ray = init_ray(workers, ray_address)
    remotes = {"first": (ray.remote(num_cpus=1, max_calls=1)(first_fn), first_kwargs),
               "job": (ray.remote(num_cpus=1, max_calls=1)(fn), kwargs)}
    queue: list[tuple[str, Any, tuple]] = []
    queued: set[Any] = set()  # keys whose prerequisite is in the queue
    for job in jobs:
        key = needs(job)
        if key in first and key not in queued:
            queued.add(key)
            queue.append(("first", key, first[key]))
        queue.append(("job", key, job))
    stored: set[Any] = set()  # keys whose prerequisite finished

    def can_start(item: tuple[str, Any, tuple]) -> bool:
        return item[0] == "first" or item[1] not in first or item[1] in stored

    running: dict[Any, tuple[str, Any]] = {}
    # As many at once as the cluster has CPUs (a local Ray has ``workers``; one joined with
    # ray_address may have many more, which map_jobs fills by submitting everything).
    slots = max(1, int(ray.cluster_resources().get("CPU", workers)))
    try:
        while queue or running:
            while len(running) < slots:
                i = next((i for i, item in enumerate(queue) if can_start(item)), None)
                if i is None:
                    break
                kind, key, args = queue.pop(i)
                remote, extra = remotes[kind]
                running[remote.remote(*args, **extra)] = (kind, key)
            done, _ = ray.wait(list(running), num_returns=1)
            kind, key = running.pop(done[0])
            value = ray.get(done[0])
            if kind == "first":
                stored.add(key)
            yield kind, value
    except KeyboardInterrupt:
        for ref in running:
            ray.cancel(ref, force=True)
        raise


def _tick_fold(bar: Any, r: FoldResult) -> None:
    if bar is not None:
        bar.update(1)
        outcome = f"R_unf {r.r_unf:.3f}" if not math.isnan(r.r_unf) else (r.fold_error or r.error)[:60]
        if not math.isnan(r.place_error):
            outcome += f", placed {100 * r.place_error:.1f} cm off"
        bar.set_postfix_str(f"task {r.index} {r.start}: {'ok' if r.success else 'failed'} ({outcome})")
    if r.error:
        print(f"funnels eval: task {r.index} ({r.start}): {r.error}", file=sys.stderr)


def fold_judge(threshold: float | None = None, halves_threshold: float | None = None) -> Callable[[FoldResult], bool]:
    """``judged(row) -> success``: measure_fold's stored verdict, or, given either
    threshold, re-judged by R_unf under ``threshold`` (default the shirts') and the
    halves' gap under ``halves_threshold`` where given."""
    from funnels.skills.episode import FOLD_SUCCESS_THRESHOLD, fold_succeeded

    if threshold is None and halves_threshold is None:
        return lambda r: r.success
    r_unf_max = FOLD_SUCCESS_THRESHOLD if threshold is None else threshold
    return lambda r: fold_succeeded(r.r_unf, r.halves_gap, r_unf_max, halves_threshold)


def summarise_fold(results: Sequence[FoldResult], threshold: float | None = None,
                   halves_threshold: float | None = None) -> dict[str, dict[str, float]]:
    """Per start: success rate with its standard error (by default measure_fold's own
    verdict, by the garment's thresholds; given either threshold, R_unf under
    ``threshold`` (default the shirts') and the halves' gap under ``halves_threshold``
    where given), the rate by R_CA (under ``threshold``), mean R_unf / R_CA, the IoU the
    fold began from, and the count. A broken episode, or one whose unfolding or fold
    failed, counts as a failure."""
    from funnels.skills.episode import FOLD_SUCCESS_THRESHOLD

    judged = fold_judge(threshold, halves_threshold)
    threshold = FOLD_SUCCESS_THRESHOLD if threshold is None else threshold
    out: dict[str, dict[str, float]] = {}
    for start in FOLD_STARTS:
        rows = [r for r in results if r.start == start]
        if not rows:
            continue
        # A fold a skill refused or failed (a blow-up, restored) is a failure even if what it
        # left measures close: fold_shirt.yaml stops there. NaN compares False.
        ok = np.array([judged(r) and not r.fold_error for r in rows], dtype=float)
        ok_ca = np.array([r.r_ca <= threshold and not r.fold_error for r in rows], dtype=float)
        measured = [r for r in rows if not r.error]
        out[start] = {
            "n": len(rows),
            "success": float(ok.mean()),
            "success_se": float(math.sqrt(ok.mean() * (1 - ok.mean()) / len(rows))),
            "success_ca": float(ok_ca.mean()),
            "r_unf": float(np.mean([r.r_unf for r in measured])) if measured else math.nan,
            "r_ca": float(np.mean([r.r_ca for r in measured])) if measured else math.nan,
            "iou": float(np.mean([r.iou for r in measured])) if measured else math.nan,
            "refused": float(np.mean([bool(r.fold_error) for r in rows])),
            "errors": float(sum(bool(r.error) for r in rows)),
            "place_error": _mean_of_known([r.place_error for r in rows]),
            "halves_gap": _mean_of_known([r.halves_gap for r in measured]),
            "steps": float(np.mean([r.steps for r in rows])),
            "wall": float(np.median([r.wall for r in rows])),  # a few long episodes skew the mean
        }
    return out


def _mean_of_known(values: Sequence[float]) -> float:
    known = [v for v in values if v == v]  # NaN: not measured
    return float(np.mean(known)) if known else math.nan


def format_fold_table(summary: dict[str, dict[str, float]]) -> str:
    """The folding table: one row per start (gap: the mean halves gap; place cm: the last
    fold's place error; steps: unfolding actions on average; wall s: an episode's median
    wall time)."""
    head = (f"{'start':<10}{'n':>5}{'success %':>16}{'by R_CA %':>11}{'R_unf':>8}{'R_CA':>8}{'gap':>7}{'IoU':>7}"
            f"{'refused %':>11}{'place cm':>10}{'steps':>7}{'wall s':>8}")
    lines = [head]
    for start, s in summary.items():
        lines.append(f"{start:<10}{int(s['n']):>5}{100 * s['success']:>9.1f} ± {100 * s['success_se']:<4.1f}"
                     f"{100 * s['success_ca']:>11.1f}{s['r_unf']:>8.3f}{s['r_ca']:>8.3f}"
                     f"{s.get('halves_gap', math.nan):>7.3f}{s['iou']:>7.3f}"
                     f"{100 * s['refused']:>11.1f}{100 * s.get('place_error', math.nan):>10.1f}"
                     f"{s.get('steps', math.nan):>7.1f}{s.get('wall', math.nan):>8.0f}")
    return "\n".join(lines)


def _resumed_folds(out: Path, run: dict[str, Any], wanted: set[tuple[int, str]]) -> list[FoldResult]:
    """The rows already in ``out`` for ``run`` (see :func:`check_same_run`; ``wanted``: the
    rows asked for, which a run of another code version must hold all of)."""
    table, key = out / "folds.csv", out / "run.json"
    if not table.exists():
        return []
    try:
        stored = json.loads(key.read_text())
        rows = read_fold_results(table)
    except (OSError, ValueError, TypeError) as exc:
        raise ValueError(f"{out}: not a fold evaluation of this version ({type(exc).__name__}: {exc}); "
                         "use another output folder") from None
    check_same_run(table, stored, run, len(rows), finished={(r.index, r.start) for r in rows} >= wanted)
    return rows


def read_fold_results(path: Path) -> list[FoldResult]:
    """The rows :func:`write_fold_results` wrote (to re-summarise under another threshold)."""
    kinds = {"index": int, "steps": int, "attempts": int, "success": lambda v: v == "True", "r_unf": float,
             "r_ca": float, "iou": float, "wall": float, "flipped": lambda v: v == "True", "place_error": float,
             "halves_gap": float}
    with Path(path).open(newline="") as fh:
        return [FoldResult(**{k: kinds.get(k, str)(v) for k, v in row.items()}) for row in csv.DictReader(fh)]


def write_fold_results(results: Sequence[FoldResult], out: Path) -> Path:
    """One CSV row per (task, start)."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / "folds.csv"
    names = list(FoldResult.__dataclass_fields__)
    with _replacing(path) as fh:
        writer = csv.writer(fh)
        writer.writerow(names)
        for r in results:
            writer.writerow([getattr(r, k) for k in names])
    return path


@contextlib.contextmanager
def _replacing(path: Path) -> Iterator[Any]:
    """A text file written beside ``path`` and moved over it when complete: a table is
    whole or as it was, never half-written (Ctrl-C, a full disk)."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with tmp.open("w", newline="") as fh:
            yield fh
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
