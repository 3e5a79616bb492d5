"""Does a shirt lying flipped over (back side up, as a mirrored funnel leaves it) fold worse?

For the first N tasks of a shirt task file, the settled canonical garment is laid flat at
the target, either as it is or flipped over (mirrored in x, its two layers' heights
swapped), and folded as fold_shirt.yaml folds (template keypoints, fold_sleeves,
fold_half), each in a fresh process. measure_fold scores each fold twice against the
task's reference fold:

    turned   a fold lying flipped against the reference turned over (measure_fold's rule)
    mirror   against the reference's mirror only (``flipped_reference: false``)

The two agree for a fold lying front up.

    python bench/fold_flipped.py [--n 4] [--workers 2] [--tasks runs/bench_tasks/shirt_hard_test_50_s0.npz]

Prints a table and one summary line (docs/sim.md, session 9, has the numbers).
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import _shirt_tasks  # bench/, on the path when a bench runs

STARTS = ("front up", "flipped")
TREE = """name: fold_flat
root:
  sequence:
    - reset_garment: {tasks: TASKS, index: 0}
    - wait: {seconds: 1.0}  # a second at rest, as a funnelled garment has before its fold
    - detect_keypoints: {detector: template}
    - fold_sleeves: {keypoints: "{keypoints}"}
    - fold_half: {keypoints: "{keypoints}"}
    - measure_fold: {target: {x: 0, y: 0, theta: 0}, garment: shirt, result: "{fold}"}
    - measure_fold: {target: {x: 0, y: 0, theta: 0}, garment: shirt, result: "{fold_mirror}",
                     flipped_reference: false}
"""


def fold_one(job: tuple[str, int, str]) -> tuple[int, str, bool, float, float, str, float]:
    """(index, start, lay flipped, R_unf turned, R_unf mirror, reason, wall)."""
    tasks, index, start = job
    import py_trees

    from funnels.behaviours import runner
    from funnels.behaviours.loader import load_tree
    from funnels.behaviours.tick_log import NullLog
    from funnels.robots.base import make_backend
    from funnels.robots.sim.reference import flipped_over
    from funnels.robots.sim.tasks import load_tasks, save_tasks

    task = load_tasks(tasks)[index]
    canonical = np.asarray(task.goal_canonical, float)
    task = dataclasses.replace(task, vertices=canonical.copy() if start == "front up" else flipped_over(canonical))
    t0 = time.monotonic()
    sim = make_backend("sim", {})
    try:
        # Reset by the tree, as fold_shirt.yaml does: measure_fold's second process then
        # makes the reference in a fresh process (one made here after the fold would differ).
        with tempfile.TemporaryDirectory() as tmp:
            start_file = save_tasks([task], Path(tmp) / "start.npz")
            (Path(tmp) / "fold_flat.yaml").write_text(TREE.replace("TASKS", f'"{start_file}"'))
            tree = load_tree(Path(tmp) / "fold_flat.yaml")
            outcome = runner.run(tree, sim, NullLog(), max_ticks=200_000)
        board = py_trees.blackboard.Blackboard.storage
        fold, mirror = board.get("/fold", {}), board.get("/fold_mirror", {})
        return (index, start, bool(fold.get("flipped")), float(fold.get("r_unf", np.nan)),
                float(mirror.get("r_unf", np.nan)), (outcome.reason or "")[:80], time.monotonic() - t0)
    finally:
        sim.close()


def main() -> int:
    args = _shirt_tasks.parse(__doc__, "shirt task file (only each task's canonical garment is used)")
    if args is None:
        return 2
    # Front up first: the flipped starts then find their task's reference stored (the same key).
    jobs = [(args.tasks, i, start) for start in STARTS for i in range(args.n)]
    rows: dict[tuple[int, str], tuple] = {}
    t0 = time.monotonic()
    with mp.get_context("spawn").Pool(args.workers, maxtasksperchild=1) as pool:
        for r in pool.imap_unordered(fold_one, jobs):
            rows[(r[0], r[1])] = r
            print(f"task {r[0]} {r[1]:<9} lies {'flipped ' if r[2] else 'front up'} R_unf turned {r[3]:.3f} "
                  f"mirror {r[4]:.3f} {r[5]} ({r[6]:.0f} s)", flush=True)
    columns = [("front up", 3), ("flipped", 3), ("flipped", 4)]
    print(f"\n{'task':<6}{'front up':>14}{'flipped/turned':>16}{'flipped/mirror':>16}")
    for i in range(args.n):
        print(f"{i:<6}" + "".join(f"{rows[(i, s)][c]:>{w}.3f}" for (s, c), w in zip(columns, (14, 16, 16))))
    means = [float(np.mean([rows[(i, s)][c] for i in range(args.n)])) for s, c in columns]
    print(f"{'mean':<6}{means[0]:>14.3f}{means[1]:>16.3f}{means[2]:>16.3f}")
    lay = sum(rows[(i, "flipped")][2] for i in range(args.n))
    print(f"summary: {args.n} shirts folded flat, mean R_unf front up {means[0]:.3f}, flipped against the "
          f"reference turned over {means[1]:.3f}, against its mirror only {means[2]:.3f} ({lay}/{args.n} "
          f"flipped folds seen as flipped); {time.monotonic() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
