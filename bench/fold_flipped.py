"""Does a shirt lying flipped over (back side up, as a mirrored funnel leaves it) fold worse?

For the first N tasks of a shirt task file, the settled canonical garment is laid flat at
the target, either as it is or flipped over (mirrored in x, its two layers' heights
swapped), and folded with the truth keypoints (fold_sleeves, fold_half); measure_fold
scores it against the reference fold. Three rows per task, each in a fresh process:

    front up     the canonical garment, against its reference
    flipped      the flipped garment, against the same reference (what fold_shirt measures)
    flipped/own  the flipped garment, against the fold of the flipped canonical garment

    python bench/fold_flipped.py [--n 4] [--workers 2] [--tasks runs/bench_tasks/shirt_hard_test_50_s0.npz]

Prints a table and one summary line (docs/sim.md, session 8, has the numbers).
"""

from __future__ import annotations

import argparse
import dataclasses
import multiprocessing as mp
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

MODES = ("front up", "flipped", "flipped/own")
TREE = """name: fold_flat
root:
  sequence:
    - detect_keypoints: {detector: truth}
    - fold_sleeves: {keypoints: "{keypoints}"}
    - fold_half: {keypoints: "{keypoints}"}
    - measure_fold: {target: {x: 0, y: 0, theta: 0}, garment: shirt, result: "{fold}",
                     flipped_reference: FLIPPED_REFERENCE}
"""


def fold_one(job: tuple[str, int, str]) -> tuple[int, str, bool, float, str, float]:
    tasks, index, mode = job
    import py_trees

    from funnels.behaviours import runner
    from funnels.behaviours.loader import load_tree
    from funnels.behaviours.tick_log import NullLog
    from funnels.robots.base import make_backend
    from funnels.robots.sim.reference import flipped_over
    from funnels.robots.sim.tasks import load_tasks

    task = load_tasks(tasks)[index]
    canonical = np.asarray(task.goal_canonical, float)
    if mode == "front up":
        task = dataclasses.replace(task, vertices=canonical.copy())
    elif mode == "flipped":
        task = dataclasses.replace(task, vertices=flipped_over(canonical))
    else:  # the reference is made from the task's goal: flip that too
        turned = flipped_over(canonical)
        task = dataclasses.replace(task, vertices=turned, goal_canonical=turned.copy())
    t0 = time.monotonic()
    sim = make_backend("sim", {})
    try:
        sim.reset(task)
        sim.advance(1.0)  # a second at rest, as a funnelled garment has before its fold
        with tempfile.TemporaryDirectory() as tmp:
            # "flipped" is the front-up reference's score (measure_fold's own choice of the
            # flipped reference would make it the third row again, in another history).
            own = "false" if mode == "flipped" else "true"
            (Path(tmp) / "fold_flat.yaml").write_text(TREE.replace("FLIPPED_REFERENCE", own))
            tree = load_tree(Path(tmp) / "fold_flat.yaml")
        outcome = runner.run(tree, sim, NullLog(), max_ticks=200_000)
        fold = py_trees.blackboard.Blackboard.storage.get("/fold", {})
        return (index, mode, bool(fold.get("success")), float(fold.get("r_unf", np.nan)),
                (outcome.reason or "")[:80], time.monotonic() - t0)
    finally:
        sim.close()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--tasks", default="runs/bench_tasks/shirt_hard_test_50_s0.npz",
                        help="shirt task file (only each task's canonical garment is used)")
    args = parser.parse_args()
    if not Path(args.tasks).exists():
        print(f"{args.tasks}: no such task file (make one with `funnels tasks generate --category shirt "
              "--kind hard --split test --n 50 --out FILE`, or run bench/fold_table.py)", file=sys.stderr)
        return 2
    jobs = [(args.tasks, i, m) for i in range(args.n) for m in MODES]
    rows: dict[tuple[int, str], tuple] = {}
    t0 = time.monotonic()
    with mp.get_context("spawn").Pool(args.workers, maxtasksperchild=1) as pool:
        for r in pool.imap_unordered(fold_one, jobs):
            rows[(r[0], r[1])] = r
            print(f"task {r[0]} {r[1]:<12} R_unf {r[3]:.3f} {'ok' if r[2] else 'FAILED'} {r[4]} ({r[5]:.0f} s)",
                  flush=True)
    print(f"\n{'task':<6}" + "".join(f"{m:>14}" for m in MODES))
    for i in range(args.n):
        print(f"{i:<6}" + "".join(f"{rows[(i, m)][3]:>14.3f}" for m in MODES))
    means = {m: float(np.mean([rows[(i, m)][3] for i in range(args.n)])) for m in MODES}
    print(f"{'mean':<6}" + "".join(f"{means[m]:>14.3f}" for m in MODES))
    print(f"summary: {args.n} shirts folded flat, mean R_unf front up {means['front up']:.3f}, flipped "
          f"{means['flipped']:.3f} (vs its own reference {means['flipped/own']:.3f}); "
          f"{time.monotonic() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
