"""Fold speed: the same funnelled shirts folded at each fold carry speed, side by side.

The two folds are most of `funnels run trees/fold_shirt.yaml`'s wall time: their lift, carry
and lower run at 1/480 s (the fold skills' ``speed``, the peak while holding the cloth). This
bench asks what a faster fold costs in fold quality, on folds that differ in nothing else:

1. funnel N unseen hard shirts as fold_shirt.yaml does (expert, up to 3 x 10 steps until
   IoU 0.75, template keypoints), each in a fresh process, and keep the cloth where the
   funnel left it (``OUT/states/NNN.npz``);
2. make each task's reference fold at every speed (each in a fresh process);
3. fold every kept state at every speed, each in a fresh process (the world rebuilt
   with the cloth at rest, as before any fold), and measure it against the reference made
   at its own speed (what ``measure_fold`` does) and against the base (first) speed's.

    python bench/fold_speed.py [--n 16] [--speeds 0.2,0.3,0.4] [--workers 2] [--out runs/fold_speed]

The first speed is the base. The funnels run at the default settings, whatever the speeds.

Every job's result is a file under --out, so a run stopped with Ctrl-C goes on where it
stopped (same code: each file is named by the code digest). Prints one row per speed and
a summary line.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

from funnels.skills import evaluate

TARGET = {"x": 0.0, "y": 0.0, "theta": 0.0}


def funnel_state(tasks: str, index: int, *, out: str) -> int:
    """Funnel task ``index`` as fold_shirt.yaml does, in this (fresh) process, and keep the
    cloth (or why there is none: no fold follows a funnel that failed)."""
    from funnels.behaviours import runner
    from funnels.behaviours.tick_log import NullLog
    from funnels.robots.base import make_backend
    from funnels.robots.sim.tasks import load_tasks
    from funnels.skills.canonicalize import Target
    from funnels.skills.measure import measure

    sim = make_backend("sim", {})
    t0 = time.monotonic()
    try:
        sim.reset(load_tasks(tasks)[index])
        text = evaluate.FUNNEL_KEYPOINTS_TREE.format(target=json.dumps(TARGET), tasks=tasks, index=index,
                                                     until=json.dumps({"iou": 0.75}), steps=10,
                                                     policy=json.dumps("expert"), detector="template", attempts=3)
        ran = evaluate._ran(runner.run(evaluate._load_text(text, "funnel"), sim, NullLog(), max_ticks=200_000))
        iou = measure(sim.observe(), Target.model_validate(TARGET).pose())["iou"]
        tmp = Path(out) / f"{index:03d}.{os.getpid()}.npz"
        np.savez(tmp, vertices=sim.world.vertices(), iou=iou, status=ran.status, reason=ran.reason or "",
                 wall=time.monotonic() - t0)
        os.replace(tmp, Path(out) / f"{index:03d}.npz")  # whole, or not at all (Ctrl-C)
    finally:
        sim.close()
    return index


def fold_state(tasks: str, index: int, speed: float, *, states: str, references: str, base_speed: float,
               out: str) -> dict:
    """Fold the kept state of task ``index`` at ``speed`` in this (fresh) process and measure it."""
    import py_trees

    from funnels.behaviours import runner
    from funnels.behaviours.tick_log import NullLog
    from funnels.robots.base import make_backend
    from funnels.robots.sim.reference import remember
    from funnels.robots.sim.tasks import load_tasks
    from funnels.skills.canonicalize import Target
    from funnels.skills.episode import REFERENCE_LIFT, reference_key
    from funnels.skills.fold import FOLD_SEQUENCES

    state = np.load(Path(states) / f"{index:03d}.npz")
    row = {"index": index, "speed": speed, "iou": float(state["iou"]), "success": False, "r_unf": math.nan,
           "success_base": False, "r_unf_base": math.nan, "fold_error": "", "fold_sim_s": 0.0,
           "physics_steps": 0, "recovered": 0, "fold_wall_s": 0.0}
    sim = make_backend("sim", {})
    try:
        task = load_tasks(tasks)[index]
        sim.reset(task)
        evaluate._task_references(sim, tasks, index, TARGET, references, speed)  # stored by stage 2
        sim.restore_state(state["vertices"])
        sim.bring_to_rest()
        motions = []
        started = sim.start
        sim.start = lambda action: (motions.append(started(action)), motions[-1])[1]
        folds = "\n".join(f'    - {n}: {{keypoints: "{{keypoints}}", speed: {speed}}}'
                          for n, _ in FOLD_SEQUENCES[task.category])
        tree = evaluate._load_text(evaluate.FOLD_TREE.format(
            detect=evaluate.DETECT.format(detector="template"), folds=folds), "fold")
        t0 = time.monotonic()
        folded = evaluate._ran(runner.run(tree, sim, NullLog(), max_ticks=200_000))
        row["fold_wall_s"] = time.monotonic() - t0
        sim.start = started
        infos = [m.info() for m in motions if hasattr(m, "info")]
        row["fold_sim_s"] = sum(i["plan_time"] + i["settle_time"] for i in infos)
        row["physics_steps"] = sum(i["physics_steps"] for i in infos)
        row["recovered"] = sum(len(i["recovered"]) for i in infos)
        if folded.status != "SUCCESS":
            row["fold_error"] = folded.reason or folded.status
        measure = evaluate.MEASURE_TREE.format(target=json.dumps(TARGET), category=task.category)
        measure = measure.replace('result: "{fold}"', f'result: "{{fold}}", speed: {speed}')
        for suffix in ("", "_base"):
            if suffix:  # the base speed's reference under this speed's key, then measure again
                path = evaluate._reference_path(references, tasks, index, task.category, TARGET,
                                                evaluate.reference_settings(sim), base_speed)
                remember(sim, Target.model_validate(TARGET).pose(),
                         reference_key(task.category, REFERENCE_LIFT, speed), np.load(path))
            measured = evaluate._ran(runner.run(evaluate._load_text(measure, "measure"), sim, NullLog(),
                                                max_ticks=1000))
            if measured.status != "SUCCESS":
                raise RuntimeError(measured.reason)
            fold = py_trees.blackboard.Blackboard.storage["/fold"]
            row["r_unf" + suffix] = float(fold["r_unf"])
            row["success" + suffix] = bool(fold["success"]) and not row["fold_error"]
    except Exception as exc:  # noqa: BLE001 - one broken fold must not end the bench
        row["fold_error"] = row["fold_error"] or f"{type(exc).__name__}: {exc}"
    finally:
        sim.close()
    tmp = Path(f"{out}.{os.getpid()}")
    tmp.write_text(json.dumps(row))
    os.replace(tmp, out)  # whole, or not at all (Ctrl-C)
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=16)
    parser.add_argument("--speeds", default="0.2,0.3,0.4", help="fold carry speeds (m/s), the first the base")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--tasks", default="runs/bench_tasks/shirt_hard_test_50_s0.npz")
    parser.add_argument("--out", default="runs/fold_speed")
    args = parser.parse_args()
    if not Path(args.tasks).exists():
        print(f"{args.tasks}: no such task file (make one with `funnels tasks generate --category shirt "
              "--kind hard --split test --n 50 --out FILE`)", file=sys.stderr)
        return 2
    from funnels.robots.sim.reference import code_version

    try:
        speeds = [float(s) for s in args.speeds.split(",")]
    except ValueError:
        print(f"--speeds expects comma-separated speeds in m/s, found {args.speeds!r}", file=sys.stderr)
        return 2
    tasks = str(Path(args.tasks).resolve())
    out = Path(args.out) / code_version()[:10]  # another code version is another run
    states, references, folds = out / "states", out / "references", out / "folds"
    for d in (states, references, folds):
        d.mkdir(parents=True, exist_ok=True)
    indices = range(args.n)
    t0 = time.monotonic()

    todo = [(tasks, i) for i in indices if not (states / f"{i:03d}.npz").exists()]
    for done, i in enumerate(evaluate._map(funnel_state, todo, args.workers, None, {"out": str(states)}), 1):
        print(f"funnel {done}/{len(todo)}: task {i} ({time.monotonic() - t0:.0f} s)", flush=True)
    funnelled = [i for i in indices if str(np.load(states / f"{i:03d}.npz")["status"]) == "SUCCESS"]

    jobs = [(tasks, i) for i in funnelled]
    for speed in speeds:
        for _ in evaluate._map(evaluate.store_reference_fold, jobs, args.workers, None,
                               {"target": TARGET, "references": str(references), "speed": speed}):
            pass
        print(f"references at {speed} m/s ({time.monotonic() - t0:.0f} s)", flush=True)

    rows = [json.loads(p.read_text()) for p in folds.glob("*.json")]
    have = {(r["index"], r["speed"]) for r in rows}
    todo = [(tasks, i, s) for i in funnelled for s in speeds if (i, s) not in have]
    kwargs = {"states": str(states), "references": str(references), "base_speed": speeds[0]}
    # Each job writes its own row file, so a stopped run keeps every fold that ended.
    for done, row in enumerate(evaluate._map(_fold_job, todo, args.workers, None,
                                             {**kwargs, "folds": str(folds)}), 1):
        rows.append(row)
        print(f"fold {done}/{len(todo)}: task {row['index']} at {row['speed']} m/s: "
              f"{'ok' if row['success'] else 'failed'} R_unf {row['r_unf']:.3f} {row['fold_error'][:70]} "
              f"({time.monotonic() - t0:.0f} s)", flush=True)

    print(table(rows, speeds, n=len(indices), funnelled=len(funnelled)))
    return 0


def _fold_job(tasks: str, index: int, speed: float, *, folds: str, **kwargs) -> dict:
    return fold_state(tasks, index, speed, out=str(Path(folds) / f"{index:03d}_{speed:g}.json"), **kwargs)


def table(rows: list[dict], speeds: list[float], *, n: int, funnelled: int) -> str:
    lines = [f"{n} test shirts, {funnelled} funnelled (the rest fail at any speed); folds of the kept states:",
             f"{'carry m/s':>9} {'folds':>5} {'success':>8} {'vs base ref':>11} {'R_unf':>6} {'R_unf base':>10} "
             f"{'refused/failed':>14} {'recovered':>9} {'fold sim s':>10} {'fold wall s':>11}"]
    stats = {}
    for s in speeds:
        rs = [r for r in rows if r["speed"] == s]
        if not rs:
            continue
        k = len(rs)
        mean = lambda key: float(np.nanmean([r[key] for r in rs])) if rs else math.nan  # noqa: E731
        stats[s] = (sum(r["success"] for r in rs), sum(r["success_base"] for r in rs), k, mean("fold_wall_s"))
        lines.append(f"{s:9.2f} {k:5d} {stats[s][0]:>4d}/{k:<3d} {stats[s][1]:>7d}/{k:<3d} {mean('r_unf'):6.3f} "
                     f"{mean('r_unf_base'):10.3f} {sum(bool(r['fold_error']) for r in rs):14d} "
                     f"{sum(r['recovered'] for r in rs):9d} {mean('fold_sim_s'):10.2f} {mean('fold_wall_s'):11.1f}")
    if len(stats) > 1:
        base = speeds[0]
        parts = [f"{s:g} m/s {v[0]}/{v[2]} ({v[1]}/{v[2]} vs the {base:g} reference), wall x{v[3] / stats[base][3]:.2f}"
                 for s, v in stats.items() if s != base]
        lines.append(f"summary: base {base:g} m/s {stats[base][0]}/{stats[base][2]} folds succeed; " + "; ".join(parts))
    elif stats:
        s, v = next(iter(stats.items()))
        lines.append(f"summary: {s:g} m/s {v[0]}/{v[2]} folds succeed")
    else:
        lines.append("summary: no folds")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
