"""Where the warm start's ceiling is lost: the expert's own actions against their mapping.

The warm start copies the expert's actions mapped to the nearest policy pixel
(``warm_start.execute: mapped``), so a policy that imitates perfectly reaches what the
mapped expert reaches. This runs the training loop's expert episodes (``collect_episode``,
no network involved: the expert chooses) on the same hard test shirts under variants
that map some of the expert's actions and run others as they are, so the IoU each
mapping costs is measured side by side:

    expert          every action the expert's own (``execute: expert``)
    mapped          every action mapped (the shipped warm start's)
    mapped flings   flings mapped, pick&places the expert's own
    mapped p&p      pick&places mapped, flings the expert's own
    re-aimed flings flings re-aimed for the policy's convention (``policy_side_fling``)
                    but run as they are (not mapped), laid as the policy's (with
                    ``@fling_place=target`` at the target), pick&places the expert's own
    VARIANT@K=V     any of those with a policy setting changed (e.g. mapped@fling_place=target)

    python bench/mapped_expert.py [--n 8] [--steps 5] [--workers 2] [--tasks F]
        [--variants expert,mapped,...] [--config skills/checkpoints/funnel_shirt.yaml] [--out rows.jsonl]

Each episode runs in a fresh process (pybullet's results depend on what ran before).
Prints one row per episode as it ends, a table (IoU at the start, after each step, final,
the best after acting; refusals; early ends) and one summary line with each variant's
mean final IoU, its paired difference from the first variant, and its best-step IoU.
``--summarise ROWS.jsonl`` tables rows kept by ``--out`` (over the tasks every variant has).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path

import numpy as np


MODES = {  # variant -> primitives whose expert action is mapped to its policy pixel
    "expert": (),
    "mapped": ("Fling", "PickPlace"),
    "mapped flings": ("Fling",),
    "mapped p&p": ("PickPlace",),
    "re-aimed flings": (),
}


def parse_variant(spec: str) -> tuple[str, dict[str, float | str]]:
    """"mapped@fling_place=target,fling_place_offset=0.1" -> ("mapped", {...})."""
    mode, _, rest = spec.partition("@")
    if mode not in MODES:
        raise ValueError(f"unknown variant {mode!r} (known: {', '.join(MODES)})")
    overrides: dict[str, float | str] = {}
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        try:
            overrides[key] = float(value)
        except ValueError:
            overrides[key] = value
    return mode, overrides


def episode(job: tuple[str, str, int, str, int]) -> dict:
    """One expert episode of variant ``spec`` on task ``index`` (in a fresh process)."""
    config_path, tasks_path, index, spec, steps = job
    from funnels.robots.base import Pose2D
    from funnels.robots.sim.tasks import load_tasks
    from funnels.skills.policies import training
    from funnels.skills.policies.expert import ExpertPolicy
    from funnels.skills.policies.value_maps import ValueMapPolicy, aligned_fling_landing

    mode, overrides = parse_variant(spec)
    config = training.load_train_config(config_path)
    config = config.model_copy(update={"policy": {**config.policy, **overrides}})
    mapped = MODES[mode]

    def choice(expert, policy, obs, target, **kw):
        # The expert's own action first; mapped (the warm start's) when its primitive is.
        own = training.expert_choice(expert, policy, obs, target, **{**kw, "execute": "expert"})
        if type(own.action).__name__ in mapped:
            return training.expert_choice(expert, policy, obs, target, **{**kw, "execute": "mapped"})
        if mode == "re-aimed flings" and type(own.action).__name__ == "Fling":
            fling = training.policy_side_fling(expert, obs, target, own.action)
            cfg = policy.config
            if cfg.fling_place == "target":  # laid as the decoded flings are
                direction, place = aligned_fling_landing(target, cfg.fling_place_offset)
                fling = dataclasses.replace(fling, direction=direction, place=place)
            return dataclasses.replace(own, action=fling)
        return own

    backend = training.make_sim(config)
    try:
        task = load_tasks(tasks_path)[index]
        policy = ValueMapPolicy(config.value_map_config(), seed=config.seed)
        target = Pose2D(*task.goal_pose)
        t0 = time.monotonic()
        stats = training.collect_episode(
            backend, policy, (0.0, 0.0), steps=steps, task=task, episode=index, target=target,
            expert=ExpertPolicy(), expert_execute="mapped", max_refusals=config.max_refusals,
            delta_scale=config.delta_reward_scale, alpha=config.alpha_rewards, tau=config.tau,
            choose_expert=choice)
        return dict(variant=spec, index=index, start=stats.start_iou, ious=stats.step_ious, final=stats.final_iou,
                    refusals=stats.refusals, unmapped=stats.unmapped, error=stats.error,
                    map_error=float(np.mean(stats.map_errors)) if stats.map_errors else None,
                    wall=time.monotonic() - t0)
    finally:
        backend.close()


def report(rows: dict[str, list[dict]], steps: int, wall: float | None = None) -> None:
    """The table and the summary line, over the tasks every variant ran (paired)."""
    variants = list(rows)
    common = set.intersection(*({r["index"] for r in rs} for rs in rows.values())) if rows else set()
    rows = {v: sorted((r for r in rs if r["index"] in common), key=lambda r: r["index"]) for v, rs in rows.items()}
    n = len(common)
    w = max(30, *(len(v) + 2 for v in variants))
    print(f"\n{'variant (n = %d)' % n:<{w}}{'start':>7}" + "".join(f"{'step %d' % (s + 1):>8}" for s in range(steps))
          + f"{'final':>8}{'best':>8}{'refused':>9}{'ended':>7}")
    base = {r["index"]: r["final"] for r in rows[variants[0]]}
    summary = []
    for v in variants:
        rs = rows[v]
        # A step an episode did not reach (it ended early) counts at its final IoU.
        per_step = [np.mean([r["ious"][s] if len(r["ious"]) > s else r["final"] for r in rs]) for s in range(steps)]
        finals = np.array([r["final"] for r in rs])
        best = np.mean([max(r["ious"]) if r["ious"] else r["start"] for r in rs])  # the best after acting
        print(f"{v:<{w}}{np.mean([r['start'] for r in rs]):>7.3f}" + "".join(f"{x:>8.3f}" for x in per_step)
              + f"{finals.mean():>8.3f}{best:>8.3f}{sum(r['refusals'] for r in rs):>9}{sum(bool(r['error']) for r in rs):>7}")
        d = np.array([r["final"] - base[r["index"]] for r in rs])
        se = d.std(ddof=1) / np.sqrt(len(d)) if len(d) > 1 else float("nan")
        summary.append(f"{v} {finals.mean():.3f}" + ("" if v == variants[0] else f" ({d.mean():+.3f} +- {se:.3f})")
                       + f", best {best:.3f}")
    print(f"summary: final IoU after {steps} expert steps, {n} hard shirts: " + "; ".join(summary)
          + ("" if wall is None else f"; {wall:.0f} s"))


def summarise(path: str) -> int:
    rows: dict[str, list[dict]] = {}
    try:
        lines = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
    except (OSError, json.JSONDecodeError) as exc:
        print(f"--summarise {path}: {exc}", file=sys.stderr)
        return 2
    for r in lines:
        rows.setdefault(r["variant"], []).append(r)
    if not rows:
        print(f"--summarise {path}: no rows", file=sys.stderr)
        return 2
    report(rows, max(len(r["ious"]) for r in lines))
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=8)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--tasks", default="runs/bench_tasks/shirt_hard_test_20_s0.npz")
    parser.add_argument("--variants", default="expert,mapped,mapped flings,mapped p&p")
    parser.add_argument("--config", default="skills/checkpoints/funnel_shirt.yaml",
                        help="training config whose policy settings decode the mapped actions")
    parser.add_argument("--out", default=None, help="also write each row to this JSON-lines file")
    parser.add_argument("--summarise", default=None, metavar="ROWS", help="table rows kept by --out, and stop")
    args = parser.parse_args()
    if args.summarise:
        return summarise(args.summarise)
    if not Path(args.tasks).exists():
        print(f"{args.tasks}: no such task file (bench/funnel_table.py makes it)", file=sys.stderr)
        return 2
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    # "mapped@a=1,b=2" splits at the comma too: glue key=value pieces back onto their variant.
    merged: list[str] = []
    for v in variants:
        if "=" in v and "@" not in v and merged:
            merged[-1] += "," + v
        else:
            merged.append(v)
    try:
        for v in merged:
            parse_variant(v)
    except ValueError as exc:
        print(f"--variants: {exc}", file=sys.stderr)
        return 2
    t0 = time.monotonic()
    jobs = [(args.config, args.tasks, i, v, args.steps) for i in range(args.n) for v in merged]
    rows: dict[str, list[dict]] = {v: [] for v in merged}
    out = open(args.out, "a") if args.out else None
    try:
        with mp.get_context("spawn").Pool(args.workers, maxtasksperchild=1) as pool:
            for row in pool.imap_unordered(episode, jobs):
                rows[row["variant"]].append(row)
                if out:
                    out.write(json.dumps(row) + "\n")
                    out.flush()
                steps = " ".join(f"{x:.2f}" for x in row["ious"])
                print(f"{row['variant']:<28} task {row['index']:>2}: {row['start']:.3f} -> {row['final']:.3f} "
                      f"[{steps}] refused {row['refusals']} {row['error'][:60]} ({row['wall']:.0f} s)", flush=True)
    finally:
        if out:
            out.close()
    report(rows, args.steps, time.monotonic() - t0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
