"""trees/iron_shirt.yaml over unseen crumpled shirts: does each half get onto the board?

For N hard shirt tasks of the test split (generated in the ironing scene from seeds
0..N-1, one fresh process each: pybullet's process-wide state changes later results),
it runs the shipped tree unchanged on the sim and reports per task the tree's status,
the funnel's IoU, and ``ironed.left`` / ``ironed.right``: the most of each of the
cloth's own halves that lay flat on the board in any stroke (skills/iron.py). For scale,
the task's canonical shirt laid exactly at the two targets scores about 0.9 each.

    python bench/iron_table.py [--n 10] [--only 0,3,7] [--workers 1] [--out runs/iron_table]

Rows go to OUT/rows.jsonl as each task ends (Ctrl-C keeps them; a second run skips the
tasks already there). Each row holds the digest of the code and trees it ran with, and a
second run with other code or trees is refused rather than mixed into the same table.
Prints a table and one summary line.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
TREE = ROOT / "trees" / "iron_shirt.yaml"
BOTH_HALVES = 0.4  # a half "on the board" when at least this much of it lay flat there


def one_task(seed: int) -> dict:
    from funnels.behaviours import runner
    from funnels.behaviours.loader import load_tree
    from funnels.behaviours.tick_log import NullLog
    from funnels.robots.sim.backend import SimBackend

    backend = SimBackend(scene="ironing", split="test", seed=seed)
    start = time.monotonic()
    try:
        result = runner.run(load_tree(TREE), backend, NullLog())
    finally:
        backend.close()
    return dict(seed=seed, status=result.status, reason=result.reason, wall_s=round(time.monotonic() - start, 1),
                sim_s=round(result.sim_time, 1), **{k: result.report.get(k) for k in
                                                     ("ironed.left", "ironed.right", "funnel_left.iou")})


def safe_task(seed: int) -> dict:
    """one_task, with a crash as a row (a worker's exception would not name its task)."""
    try:
        return one_task(seed)
    except Exception as exc:  # noqa: BLE001 - one task's crash is a row, not the end of the run
        return dict(seed=seed, status="ERROR", reason=f"{type(exc).__name__}: {exc}", wall_s=0.0, sim_s=0.0)


def code_and_trees() -> str:
    """The sim/skill/perception code digest (the one reference folds are named by) and the trees'."""
    import hashlib

    from funnels.robots.sim.reference import code_version

    digest = hashlib.sha1(code_version().encode())
    for path in sorted((ROOT / "trees").rglob("*.yaml")):
        digest.update(path.read_bytes())
    return digest.hexdigest()[:12]


def fmt(v) -> str:
    return "-" if v is None else f"{v:.3f}" if isinstance(v, float) else str(v)


def number(v) -> float:
    """A report value as a number: a tree that stopped early leaves its keys 'unset'."""
    return float(v) if isinstance(v, (int, float)) else 0.0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10)
    ap.add_argument("--only", default=None, help="comma-separated task seeds instead of 0..N-1")
    ap.add_argument("--workers", type=int, default=1, help="tasks at once (each in a fresh process)")
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "iron_table")
    args = ap.parse_args()
    try:
        seeds = [int(s) for s in args.only.split(",")] if args.only else list(range(args.n))
    except ValueError:
        print(f"--only expects comma-separated task seeds, found {args.only!r}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    rows_path = args.out / "rows.jsonl"
    rows = [json.loads(line) for line in rows_path.read_text().splitlines()] if rows_path.exists() else []
    code = code_and_trees()
    other = sorted({r.get("code", "unrecorded") for r in rows} - {code})
    if other:
        print(f"{rows_path}: its rows ran with other code or trees ({', '.join(other)}; now {code}): "
              "give another --out", file=sys.stderr)
        return 2
    done = {r["seed"] for r in rows}
    ctx = mp.get_context("spawn")
    try:
        # One fresh process per task; a worker that dies (a pybullet crash) ends the run
        # with what ran kept, where a multiprocessing.Pool would wait for it for ever.
        with ProcessPoolExecutor(max(1, args.workers), mp_context=ctx, max_tasks_per_child=1) as pool:
            for future in as_completed([pool.submit(safe_task, s) for s in seeds if s not in done]):
                row = future.result()
                if row["status"] == "INTERRUPTED":  # Ctrl-C reached the task first: not a result
                    raise KeyboardInterrupt
                row["code"] = code
                rows.append(row)
                with rows_path.open("a") as f:
                    f.write(json.dumps(row) + "\n")
                print(f"task {row['seed']}: {row['status']} left {fmt(row.get('ironed.left'))} "
                      f"right {fmt(row.get('ironed.right'))} ({row['wall_s']:.0f} s)", file=sys.stderr, flush=True)
    except BrokenProcessPool as exc:
        print(f"a task's process died ({exc}); {len(rows)} rows kept in {rows_path}", file=sys.stderr)
    except KeyboardInterrupt:
        print(f"interrupted; {len(rows)} rows kept in {rows_path}", file=sys.stderr)
    rows = sorted((r for r in rows if r["seed"] in seeds), key=lambda r: r["seed"])
    cols = ("seed", "status", "funnel_left.iou", "ironed.left", "ironed.right", "wall_s")
    print(" | ".join(cols))
    for r in rows:
        print(" | ".join(fmt(r.get(c)) for c in cols))
    if not rows:
        print("no tasks ran")
        return 1
    ok = sum(r["status"] == "SUCCESS" for r in rows)
    left = np.array([number(r.get("ironed.left")) for r in rows])
    right = np.array([number(r.get("ironed.right")) for r in rows])
    both = int(((left >= BOTH_HALVES) & (right >= BOTH_HALVES)).sum())
    print(f"iron_shirt on {len(rows)} unseen hard shirts: {ok} trees succeeded, both halves >= {BOTH_HALVES:.0%} "
          f"flat on the board on {both}; mean flat left {left.mean():.3f}, right {right.mean():.3f}; "
          f"median wall {np.median([r['wall_s'] for r in rows]):.0f} s (unset counts as 0)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
