"""How high can the funnel's IoU go in this simulator? The expert started at the goal.

For the first N hard test shirts, the start is the goal itself (the settled canonical
garment at the goal pose), so every loss of IoU is the primitives' and the physics', not
the policy's search. Rows, each episode in a fresh process:

    at the goal        the start's own IoU against the goal mask (no action)
    one fling          one expert fling from the goal (fling only, 1 step)
    both, 5 steps      the expert's corrections from the goal (both primitives, no early stop)

    python bench/funnel_ceiling.py [--n 4] [--workers 2] [--tasks runs/bench_tasks/shirt_hard_test_50_s0.npz]

Columns: IoU after the first action, after the last, and the best after at least one.
Prints a table and one summary line (the README's funnel section quotes it).
"""

from __future__ import annotations

import dataclasses
import multiprocessing as mp
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from funnels.skills import evaluate

import _shirt_tasks  # bench/, on the path when a bench runs

ROWS = (("one fling", "fling", 1), ("both, 5 steps", "both", 5))


def episode(job: tuple[str, str, int, str, int]) -> tuple[str, evaluate.EpisodeResult]:
    path, label, index, primitives, steps = job
    return label, evaluate.run_funnel_episode(path, index, primitives=primitives, steps=steps)


def main() -> int:
    args = _shirt_tasks.parse(__doc__, "shirt task file (each task's goal is used as its start)")
    if args is None:
        return 2
    from funnels.robots.sim.tasks import load_tasks, place, save_tasks

    t0 = time.monotonic()
    tasks = load_tasks(args.tasks)[: args.n]
    at_goal = [dataclasses.replace(t, vertices=place(t.goal_canonical, t.goal_pose)) for t in tasks]
    results: dict[str, list[evaluate.EpisodeResult]] = {label: [] for label, _, _ in ROWS}
    with tempfile.TemporaryDirectory() as tmp:
        path = str(save_tasks(at_goal, Path(tmp) / "at_goal.npz"))
        jobs = [(path, label, i, primitives, steps) for label, primitives, steps in ROWS for i in range(len(at_goal))]
        # A fresh process per episode (pybullet's results depend on what ran before), with
        # multiprocessing rather than Ray: a bench may run beside an evaluation's Ray.
        with mp.get_context("spawn").Pool(args.workers, maxtasksperchild=1) as pool:
            for label, r in pool.imap_unordered(episode, jobs):
                results[label].append(r)
                got = f"IoU {r.history[0]['iou']:.3f} -> {r.final()['iou']:.3f}" if r.history else r.error
                print(f"{label} task {r.index}: {got} ({r.wall:.0f} s)", flush=True)
    start = [r.history[0] for r in results["one fling"] if r.history]
    print(f"\n{'row (n = %d)' % args.n:<18}{'after 1 step':>14}{'final':>8}{'best':>8}{'Cov':>8}{'R_unf':>8}")
    print(f"{'at the goal':<18}{np.mean([m['iou'] for m in start]):>14.3f}{'':>16}"
          f"{np.mean([m['coverage'] for m in start]):>8.3f}{np.mean([m['r_unf'] for m in start]):>8.3f}")
    first, finals = {}, {}
    for label, _, _ in ROWS:
        ok = [r for r in results[label] if len(r.history) > 1]
        first[label] = float(np.mean([r.history[1]["iou"] for r in ok]))
        finals[label] = float(np.mean([r.final()["iou"] for r in ok]))
        best = np.mean([max(m["iou"] for m in r.history[1:]) for r in ok])  # after acting at least once
        print(f"{label:<18}{first[label]:>14.3f}{finals[label]:>8.3f}{best:>8.3f}"
              f"{np.mean([r.final()['coverage'] for r in ok]):>8.3f}{np.mean([r.final()['r_unf'] for r in ok]):>8.3f}")
    print(f"summary: {args.n} hard shirts started at the goal (IoU {np.mean([m['iou'] for m in start]):.3f}): "
          f"IoU {first['one fling']:.3f} after one expert fling, {first['both, 5 steps']:.3f} after the expert's "
          f"first step, {finals['both, 5 steps']:.3f} after 5; {time.monotonic() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
