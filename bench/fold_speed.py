"""Fold speed: the same funnelled shirts folded by each fold variant, side by side.

The two folds are most of `funnels run trees/fold_shirt.yaml`'s wall time: their lift, carry
and lower run at 1/480 s (the fold skills' ``speed``, the peak while holding the cloth). This
bench asks what a faster fold costs in fold quality, on folds that differ in nothing else.
A variant is a carry speed (m/s), optionally with sim settings (a YAML file, as `funnels run
--config`), written ``SPEED`` or ``SPEED@FILE``:

1. funnel N unseen hard shirts as fold_shirt.yaml does (expert, up to 3 x 10 steps until
   IoU 0.75, template keypoints), each in a fresh process, and keep the cloth where the
   funnel left it (``OUT/states/NNN.npz``);
2. make each task's reference fold with every variant (each in a fresh process);
3. fold every kept state with every variant, each in a fresh process (the world rebuilt
   with the cloth at rest, as before any fold), and measure it against the reference made
   by its own variant (what ``measure_fold`` does) and against the base (first) variant's.

    python bench/fold_speed.py [--n 16] [--variants 0.2,0.3,0.4] [--workers 2] [--out runs/fold_speed]
    python bench/fold_speed.py --variants 0.3,0.3@coarse_carry.yaml

The first variant is the base. The funnels run at the default settings, whatever the variants.

Every job's result is a file under --out, so a run stopped with Ctrl-C goes on where it
stopped (same code: each file is named by the code digest). Prints one row per variant and
a summary line.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

from funnels.skills import evaluate

TARGET = {"x": 0.0, "y": 0.0, "theta": 0.0}


def funnel_tree_text(tasks: str, index: int) -> str:
    """The funnel of fold_shirt.yaml (expert, up to 3 x 10 steps until IoU 0.75, template
    keypoints) on task ``index``, as the fold table's funnel row runs it."""
    return evaluate.funnel_keypoints_text(tasks, index, target=TARGET, until=json.dumps({"iou": 0.75}), steps=10,
                                          policy="expert", detector="template", attempts=3)


def fold_tree_text(category: str, speed: float) -> str:
    """Template keypoints, then the category's folds at ``speed``."""
    return evaluate.fold_tree_text(category, evaluate.detect_step("template", 4), speed)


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
        tree = evaluate.tree_from_text(funnel_tree_text(tasks, index), "funnel")
        ran = evaluate.unless_interrupted(runner.run(tree, sim, NullLog(), max_ticks=200_000))
        iou = measure(sim.observe(), Target.model_validate(TARGET).pose())["iou"]
        tmp = Path(out) / f"{index:03d}.{os.getpid()}.npz"
        np.savez(tmp, vertices=sim.world.vertices(), iou=iou, status=ran.status, reason=ran.reason or "",
                 wall=time.monotonic() - t0)
        os.replace(tmp, Path(out) / f"{index:03d}.npz")  # whole, or not at all (Ctrl-C)
    finally:
        sim.close()
    return index


def fold_state(tasks: str, index: int, variant: str, *, variants: dict[str, tuple[float, dict]], states: str,
               references: str, out: str) -> dict:
    """Fold the kept state of task ``index`` with ``variant`` (a key of ``variants``, which
    maps each to its speed and sim settings, the base first) in this (fresh) process and
    measure it."""
    import py_trees

    from funnels.behaviours import runner
    from funnels.behaviours.tick_log import NullLog
    from funnels.robots.base import make_backend
    from funnels.robots.sim.reference import remember
    from funnels.robots.sim.tasks import load_tasks
    from funnels.skills.canonicalize import Target
    from funnels.skills.episode import REFERENCE_LIFT, reference_key

    state = np.load(Path(states) / f"{index:03d}.npz")
    speed, settings = variants[variant]
    row = {"index": index, "variant": variant, "speed": speed, "iou": float(state["iou"]), "success": False,
           "r_unf": math.nan,
           "success_base": False, "r_unf_base": math.nan, "fold_error": "", "fold_sim_s": 0.0,
           "physics_steps": 0, "recovered": 0, "fold_wall_s": 0.0, "place_error": math.nan}
    sim = make_backend("sim", settings)
    try:
        task = load_tasks(tasks)[index]
        sim.reset(task)
        evaluate.task_references(sim, tasks, index, TARGET, references, speed)  # stored by stage 2
        sim.restore_state(state["vertices"])
        sim.bring_to_rest()
        motions = []
        started = sim.start
        sim.start = lambda action: (motions.append(started(action)), motions[-1])[1]
        tree = evaluate.tree_from_text(fold_tree_text(task.category, speed), "fold")
        t0 = time.monotonic()
        folded = evaluate.unless_interrupted(runner.run(tree, sim, NullLog(), max_ticks=200_000))
        row["fold_wall_s"] = time.monotonic() - t0
        sim.start = started
        infos = [m.info() for m in motions if hasattr(m, "info")]
        row["fold_sim_s"] = sum(i["plan_time"] + i["settle_time"] for i in infos)
        row["physics_steps"] = sum(i["physics_steps"] for i in infos)
        row["recovered"] = sum(len(i["recovered"]) for i in infos)
        # The last fold: farthest its let-go cloth came to rest from the release (m), as the fold table's.
        row["place_error"] = evaluate.worst_place_error(infos[-1] if infos else None)
        if folded.status != "SUCCESS":
            row["fold_error"] = folded.reason or folded.status
        measure = evaluate.MEASURE_TREE.format(target=json.dumps(TARGET), category=task.category)
        measure = measure.replace('result: "{fold}"', f'result: "{{fold}}", speed: {speed}')
        for suffix in ("", "_base"):
            if suffix:  # the base variant's reference under this one's key, then measure again
                base_speed, base_settings = next(iter(variants.values()))
                base_sim = make_backend("sim", base_settings)  # only for its settings: cheap, no cloth
                try:
                    base_reference = evaluate.reference_settings(base_sim)
                finally:
                    base_sim.close()
                path = evaluate.reference_path(references, tasks, index, task.category, TARGET,
                                               base_reference, base_speed)
                remember(sim, Target.model_validate(TARGET).pose(),
                         reference_key(task.category, REFERENCE_LIFT, speed), np.load(path))
            tree = evaluate.tree_from_text(measure, "measure")
            measured = evaluate.unless_interrupted(runner.run(tree, sim, NullLog(), max_ticks=1000))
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


def parse_variant(variant: str) -> tuple[float, dict]:
    """``SPEED`` or ``SPEED@FILE`` -> (speed, sim settings); ValueError naming what is wrong."""
    from funnels.behaviours.cli import load_backend_config

    speed, _, config = variant.partition("@")
    try:
        value = float(speed)
    except ValueError:
        raise ValueError(f"variant {variant!r}: expected SPEED or SPEED@FILE, the speed in m/s, "
                         f"found {speed!r}") from None
    if config and not Path(config).is_file():
        raise ValueError(f"variant {variant!r}: {config}: no such file")
    return value, load_backend_config(Path(config), "sim") if config else {}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=16)
    parser.add_argument("--variants", default="0.2,0.3,0.4",
                        help="comma-separated SPEED or SPEED@CONFIG (fold carry speed in m/s, sim settings "
                             "file); the first is the base")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--tasks", default="runs/bench_tasks/shirt_hard_test_50_s0.npz")
    parser.add_argument("--out", default="runs/fold_speed")
    args = parser.parse_args()
    if not Path(args.tasks).exists():
        print(f"{args.tasks}: no such task file (make one with `funnels tasks generate --category shirt "
              "--kind hard --split test --n 50 --out FILE`)", file=sys.stderr)
        return 2
    from funnels.behaviours.errors import TreeError
    from funnels.robots.sim.reference import code_version

    variants = args.variants.split(",")
    try:
        parsed = {v: parse_variant(v) for v in variants}
    except (ValueError, TreeError) as exc:
        print(f"--variants: {exc}", file=sys.stderr)
        return 2
    tasks = str(Path(args.tasks).resolve())
    out = Path(args.out) / code_version()[:10]  # another code version is another run
    states, references, folds = out / "states", out / "references", out / "folds"
    for d in (states, references, folds):
        d.mkdir(parents=True, exist_ok=True)
    indices = range(args.n)
    t0 = time.monotonic()

    todo = [(tasks, i) for i in indices if not (states / f"{i:03d}.npz").exists()]
    for done, i in enumerate(evaluate.map_jobs(funnel_state, todo, args.workers, None, {"out": str(states)}), 1):
        print(f"funnel {done}/{len(todo)}: task {i} ({time.monotonic() - t0:.0f} s)", flush=True)
    funnelled = [i for i in indices if str(np.load(states / f"{i:03d}.npz")["status"]) == "SUCCESS"]

    jobs = [(tasks, i) for i in funnelled]
    for variant, (speed, settings) in parsed.items():
        for _ in evaluate.map_jobs(evaluate.store_reference_fold, jobs, args.workers, None,
                                   {"target": TARGET, "references": str(references), "speed": speed,
                                    "backend": settings}):
            pass
        print(f"references for {variant} ({time.monotonic() - t0:.0f} s)", flush=True)

    rows = [json.loads(p.read_text()) for p in folds.glob("*.json")]
    have = {(r["index"], r["variant"]) for r in rows}
    todo = [(tasks, i, v) for i in funnelled for v in variants if (i, v) not in have]
    kwargs = {"states": str(states), "references": str(references), "variants": parsed}
    # Each job writes its own row file, so a stopped run keeps every fold that ended.
    for done, row in enumerate(evaluate.map_jobs(_fold_job, todo, args.workers, None,
                                                 {**kwargs, "folds": str(folds)}), 1):
        rows.append(row)
        print(f"fold {done}/{len(todo)}: task {row['index']} with {row['variant']}: "
              f"{'ok' if row['success'] else 'failed'} R_unf {row['r_unf']:.3f} {row['fold_error'][:70]} "
              f"({time.monotonic() - t0:.0f} s)", flush=True)

    print(table(rows, variants, n=len(indices), funnelled=len(funnelled)))
    return 0


def _fold_job(tasks: str, index: int, variant: str, *, folds: str, **kwargs) -> dict:
    name = re.sub(r"[^A-Za-z0-9.]+", "_", variant)
    return fold_state(tasks, index, variant, out=str(Path(folds) / f"{index:03d}_{name}.json"), **kwargs)


def place_cm(rows: list[dict]) -> float:
    """Median over the folds that ended of how far the last fold's let-go cloth came to rest
    from its release (cm)."""
    known = [r["place_error"] for r in rows if not math.isnan(r.get("place_error", math.nan))]
    return 100 * float(np.median(known)) if known else math.nan


def table(rows: list[dict], variants: list[str], *, n: int, funnelled: int) -> str:
    width = max(9, *(len(v) for v in variants))
    lines = [f"{n} test shirts, {funnelled} funnelled (the rest fail with any variant); folds of the kept states:",
             f"{'variant':>{width}} {'folds':>5} {'success':>8} {'vs base ref':>11} {'R_unf':>6} {'R_unf base':>10} "
             f"{'refused/failed':>14} {'recovered':>9} {'place cm':>8} {'fold sim s':>10} {'fold wall s':>11}"]
    stats = {}
    for v in variants:
        rs = [r for r in rows if r.get("variant", f"{r['speed']:g}") == v]
        if not rs:
            continue
        k = len(rs)
        mean = lambda key: float(np.nanmean([r[key] for r in rs])) if rs else math.nan  # noqa: E731
        stats[v] = (sum(r["success"] for r in rs), sum(r["success_base"] for r in rs), k, mean("fold_wall_s"))
        lines.append(f"{v:>{width}} {k:5d} {stats[v][0]:>4d}/{k:<3d} {stats[v][1]:>7d}/{k:<3d} {mean('r_unf'):6.3f} "
                     f"{mean('r_unf_base'):10.3f} {sum(bool(r['fold_error']) for r in rs):14d} "
                     f"{sum(r['recovered'] for r in rs):9d} {place_cm(rs):8.1f} {mean('fold_sim_s'):10.2f} "
                     f"{mean('fold_wall_s'):11.1f}")
    base = variants[0]
    if len(stats) > 1 and base in stats:
        parts = [f"{v} {s[0]}/{s[2]} ({s[1]}/{s[2]} vs the base reference), wall x{s[3] / stats[base][3]:.2f}"
                 for v, s in stats.items() if v != base]
        lines.append(f"summary: base {base} {stats[base][0]}/{stats[base][2]} folds succeed; " + "; ".join(parts))
    elif stats:
        v, s = next(iter(stats.items()))
        lines.append(f"summary: {v} {s[0]}/{s[2]} folds succeed")
    else:
        lines.append("summary: no folds")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
