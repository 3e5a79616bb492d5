"""The paper's folding table on our simulator: fold success of the heuristic from the
crumpled start, after flings for coverage only (FlingBot-like), after the policy's flings
only, and after the full funnel (expert policy by default), on unseen hard shirt tasks of
the test split.

Slow: an episode row is 30-150 s of wall time on one core here, so 50 tasks x 4 rows
take about 2 hours with 2 workers. Before/after-fold images (and the keypoints the folds
used) land in --out/images. A run goes on where the last one in the same --out stopped
(same tasks, settings and code; a finished run is kept at any code version), so the table
can be made in several sittings and Ctrl-C loses only the folds running.

    python bench/fold_table.py [--n 50] [--workers 2] [--policy expert] [--out runs/fold_table]
    python bench/fold_table.py --only 5,7,9 --starts funnel --out runs/fold_table_some  # some tasks again
    python bench/fold_table.py --only 5,7,9 --starts funnel --detector truth --out runs/fold_truth  # keypoints' share
    python bench/fold_table.py --starts funnel --config lift.yaml --out runs/fold_table_lift  # other sim settings
    python bench/fold_table.py --summarise runs/fold_table/folds.csv --threshold 0.2  # re-table
    python bench/fold_table.py --summarise runs/fold_table/folds.csv --pictures docs/img/fold_threshold.png
    python bench/fold_table.py --summarise runs/pants/folds.csv --threshold 0.2 --halves-threshold 0.18  # pants
    python bench/fold_table.py --summarise runs/pants/folds.csv --measure halves_gap --threshold 0.18 --pictures P.png
    python bench/fold_table.py --summarise runs/fold_table/folds.csv --before-after 2 --pictures docs/img/fold_before_after.png
"""

from __future__ import annotations

import argparse
import time
from collections import Counter
from pathlib import Path

from funnels.behaviours.cli import BadInput, detector_list, fold_starts, policy_arg, seed_arg, stdout_closed, task_list
from funnels.robots.sim.primitives import STRETCH_FAULT_PATTERN
from funnels.skills import evaluate
from funnels.skills.episode import FOLD_SUCCESS_THRESHOLD


def task_file(folder: Path, category: str, n: int, seed: int) -> str:
    from funnels.robots.sim.tasks import generate_tasks, save_tasks

    path = folder / f"{category}_hard_test_{n}_s{seed}.npz"
    if not path.exists():
        print(f"generating {n} hard {category} test tasks -> {path}", flush=True)
        save_tasks(generate_tasks(category, "hard", "test", n, seed=seed, progress=True), path)
    return str(path)


def stretch_faults(results) -> list[str]:
    """One line per row whose motions met the stretch limit (from its ``faults``): the
    rows a higher ``faults: {max_stretch}`` could change; a row without one runs the same.
    Each fault as stretch/limit, and the stretch 0.05 s before where the row recorded it."""
    lines = []
    for r in results:
        hits = STRETCH_FAULT_PATTERN.findall(r.faults)
        if hits:
            met = ", ".join(f"{float(x):g}x/{float(lim):g}" + (f" (from {float(before):g}x)" if before else "")
                            for x, lim, before, _ in hits)
            lines.append(f"  task {r.index:>3} {r.start:<9} {'ok    ' if r.success else 'failed'} {met}")
    return lines


def detectors_used(results, judged=None) -> str:
    """Whose keypoints the folds were planned from, counted with their successes (a chain
    of detectors: how often each one's were used): "learned 44 (40 ok), template 2 (1 ok)".
    ``judged(row) -> success`` (evaluate.fold_judge) re-judges them; default the stored verdict."""
    judged = judged or (lambda r: r.success)
    used = Counter(r.detector for r in results if r.detector)
    ok = Counter(r.detector for r in results if r.detector and judged(r))
    return ", ".join(f"{name} {n} ({ok[name]} ok)" for name, n in used.most_common())


def _tile(path: Path, label: str):
    import cv2
    import numpy as np

    img = cv2.imread(str(path))
    img = np.full((480, 480, 3), 80, np.uint8) if img is None else img
    img = cv2.resize(img[60:420, 60:420], (240, 240))
    cv2.putText(img, label, (6, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def write_before_after(images: Path, index: int, out: Path) -> None:
    """One task: crumpled start | after the funnel | folded | the reference fold."""
    import cv2
    import numpy as np

    names = [("crumpled_before", "crumpled start"), ("funnel_before", "after the funnel"),
             ("funnel_after", "folded"), ("reference", "reference fold")]
    tiles = [_tile(images / (f"{index:03d}_{n}.png"), label) for n, label in names]
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), np.hstack(tiles))


MEASURES = {"r_unf": "R_unf", "halves_gap": "gap"}  # FoldResult field: its label on a picture


def either_side(results: list, threshold: float, measure: str = "r_unf", per_side: int = 3) -> tuple[list, list]:
    """The ``per_side`` measured rows just under (or at) ``threshold`` by ``measure``, and
    those just over it, each list in increasing order (rows not measured are left out)."""
    def value(r) -> float:
        return getattr(r, measure)

    measured = sorted((r for r in results if not r.error and value(r) == value(r)), key=value)
    return ([r for r in measured if value(r) <= threshold][-per_side:],
            [r for r in measured if value(r) > threshold][:per_side])


def write_threshold_pictures(results: list, images: Path, threshold: float, out: Path, per_side: int = 3,
                             measure: str = "r_unf") -> None:
    """A sheet of (reference fold | fold) pairs: the ``per_side`` measured folds just under
    ``threshold`` in the left column, the ones just over it in the right, each labelled
    with its ``measure`` (a :data:`MEASURES` field of the rows)."""
    import cv2
    import numpy as np

    inside, outside = either_side(results, threshold, measure, per_side)

    def pair(r: object | None, side: str) -> np.ndarray:
        if r is None:
            return np.full((240, 480, 3), 255, np.uint8)
        return np.hstack([
            _tile(images / f"{r.index:03d}_reference.png", f"task {r.index}: reference fold"),
            _tile(images / f"{r.index:03d}_{r.start}_after.png",
                  f"{r.start}: {MEASURES[measure]} {getattr(r, measure):.3f} ({side})"),
        ])

    if not inside and not outside:
        raise SystemExit("no measured folds to show")
    # Left column: just inside the threshold; right column: just outside.
    rows = [np.hstack([pair(inside[-1 - k] if k < len(inside) else None, "success"), np.full((240, 8, 3), 255, np.uint8),
                       pair(outside[k] if k < len(outside) else None, "failure")]) for k in range(per_side)]
    out.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(out), np.vstack(rows))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=50, help="tasks (the first N of a 50-task file; more: a bigger file)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--policy", default="expert", type=policy_arg)
    parser.add_argument("--detector", default="template", type=detector_list,
                        help="keypoint detector (truth: the sim's, to tell keypoint error from the fold's own), "
                             "or a comma-separated chain tried in order (learned,template)")
    parser.add_argument("--starts", default=",".join(evaluate.FOLD_STARTS))
    parser.add_argument("--only", type=task_list, help="comma-separated task indices to run instead of the first N (e.g. 5,7,9)")
    parser.add_argument("--seed", type=seed_arg, default=0)
    parser.add_argument("--tasks-dir", type=Path, default=Path("runs/bench_tasks"))
    parser.add_argument("--out", type=Path, default=Path("runs/fold_table"))
    parser.add_argument("--config", type=Path, help="sim settings for every episode (YAML, as `funnels run --config`)")
    parser.add_argument("--summarise", type=Path, help="only re-table this folds.csv (no simulation)")
    parser.add_argument("--threshold", type=float,
                        help="success: R_unf under this (default: measure_fold's verdict, by the garment's thresholds; "
                             f"with --pictures, {FOLD_SUCCESS_THRESHOLD})")
    parser.add_argument("--halves-threshold", type=float,
                        help="with --summarise: success also needs the halves' gap under this (pants: 0.18)")
    parser.add_argument("--pictures", type=Path, help="with --summarise: write the folds just inside and just "
                                                      "outside the threshold, next to their references, to this PNG")
    parser.add_argument("--measure", choices=sorted(MEASURES), default="r_unf",
                        help="with --pictures: the measure the threshold is on (halves_gap: one half on the other)")
    parser.add_argument("--before-after", type=int, metavar="TASK",
                        help="with --pictures: instead, task TASK's crumpled start, funnel, fold and reference")
    args = parser.parse_args()
    if args.summarise and args.pictures and args.before_after is not None:
        write_before_after(args.summarise.parent / "images", args.before_after, args.pictures)
        print(f"task {args.before_after} before and after in {args.pictures}")
        return
    if args.summarise and args.pictures:
        if args.threshold is None:
            args.threshold = FOLD_SUCCESS_THRESHOLD
        write_threshold_pictures(evaluate.read_fold_results(args.summarise), args.summarise.parent / "images",
                                 args.threshold, args.pictures, measure=args.measure)
        print(f"pictures of the folds either side of {MEASURES[args.measure]} {args.threshold} in {args.pictures}")
        return
    if args.summarise:
        results = evaluate.read_fold_results(args.summarise)
        summary = evaluate.summarise_fold(results, args.threshold, args.halves_threshold)
        print(evaluate.format_fold_table(summary))
        cells = ", ".join(f"{k} {100 * v['success']:.1f}%" for k, v in summary.items())
        # Rows per start, not distinct indices: CSVs of two task sets joined repeat indices.
        tasks = max(Counter(r.start for r in results).values(), default=0)
        faults = stretch_faults(results)
        if faults:
            print(f"rows that met the stretch limit ({len(faults)}; each fault as stretch/limit):", *faults, sep="\n")
        used = detectors_used(results, evaluate.fold_judge(args.threshold, args.halves_threshold))
        if used:
            print(f"folds planned from the keypoints of: {used}")
        judged = " and ".join(([f"R_unf <= {args.threshold}"] if args.threshold is not None else []) +
                              ([f"gap <= {args.halves_threshold}"] if args.halves_threshold is not None else [])) \
            or "as measured"
        print(f"fold success ({judged}) on {tasks} tasks: {cells}")
        return
    from funnels.behaviours.cli import load_backend_config, policy_spec
    from funnels.behaviours.errors import TreeError

    try:  # before the tasks are made, which can take minutes
        starts = fold_starts(args.starts)
        config = load_backend_config(args.config, "sim")  # names and values, at their lines
    except (BadInput, TreeError) as exc:
        raise SystemExit(f"fold_table: {exc}") from None
    args.tasks_dir.mkdir(parents=True, exist_ok=True)
    start = time.monotonic()
    tasks = task_file(args.tasks_dir, "shirt", max(args.n, 50), args.seed)
    given = {"backend": config} if config else {}  # only when given: older runs still resume
    try:
        results = evaluate.evaluate_fold(tasks, n=args.n, indices=args.only, workers=args.workers,
                                         starts=starts, policy=policy_spec(args.policy),
                                         detector=args.detector, out=args.out, resume=True, **given,
                                         images=str((args.out / "images").resolve()),
                                         references=str((args.out / "references").resolve()))
    except ValueError as exc:  # the folder holds another run, or an unfinished one at another code version
        raise SystemExit(f"fold_table: {exc}") from None
    path = args.out / "folds.csv"
    summary = evaluate.summarise_fold(results)
    print(evaluate.format_fold_table(summary))
    print(f"per-task rows in {path}; images in {args.out / 'images'}")
    cells = ", ".join(f"{k} {100 * v['success']:.1f}%" for k, v in summary.items())
    print(f"fold success (R_unf <= {FOLD_SUCCESS_THRESHOLD}) on {len(args.only) if args.only else args.n} hard shirts: {cells} "
          f"[{time.monotonic() - start:.0f} s]")


if __name__ == "__main__":
    try:
        main()
    except BrokenPipeError:  # `--summarise F | head`
        raise SystemExit(stdout_closed()) from None
