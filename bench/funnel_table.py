"""The paper's funnel tables on our simulator: primitive ablation and categories.

Primitive ablation (the paper's Table: fling only, pick&place only, both) on hard and easy
shirt tasks of the test split, then every category with both primitives. Tasks are
generated once per (category, kind) into --tasks-dir and reused. Slow: each action is
5-15 s of wall time here, so the defaults (20 tasks per row) take hours on 2 cores
(about 7 for the whole table). Each row's episodes land in --out/<row>/ as they finish,
and a run picks up where the last one in the same --out stopped (same tasks and settings;
a finished row is kept whatever code version made it, and the table names each row's
version; an unfinished row goes on only at its own): the table can be finished in
several sittings, a row or more at a time, and Ctrl-C loses at most the episodes running.
The default --out, bench/results/funnel_table, is in the repository: the rows finished so
far are committed with the README's table, and a new checkout prints them without running
them again (tasks are named by their content, and generating them is deterministic).
--images keeps each episode's final view with the simulator's keypoints
(bench/keypoint_funnelled.py measures the keypoint detectors on them). A policy other than
the expert (``--policy value_maps:CHECKPOINT``) gets rows of its own, named after it, so its
rows sit next to the expert's in one table.

    python bench/funnel_table.py [--n 20] [--steps 10] [--workers 2] [--policy expert]
        [--kinds hard,easy] [--primitives both,fling,pick_place]
        [--categories shirt,pants,...; "" for none] [--skip-ablation]
        [--out bench/results/funnel_table] [--images runs/funnel_table_images] [--set-aside-stale]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from funnels.behaviours.cli import BadInput, policy_arg, policy_spec, refling_option, seed_arg
from funnels.skills import evaluate

PRIMITIVES = ("both", "fling", "pick_place")


def task_file(folder: Path, category: str, kind: str, n: int, seed: int) -> str:
    from funnels.robots.sim.tasks import generate_tasks, save_tasks

    path = folder / f"{category}_{kind}_test_{n}_s{seed}.npz"
    if not path.exists():
        print(f"generating {n} {kind} {category} tasks -> {path}", flush=True)
        save_tasks(generate_tasks(category, kind, "test", n, seed=seed, progress=True), path)
    return str(path)


def row_code_version(folder: Path) -> str:
    """The code digest a row's episodes were run at (rows finished in other sittings may differ)."""
    return json.loads((folder / "episodes.json").read_text())["run"].get("code", "?")


def set_aside(folder: Path) -> Path:
    """Rename a row folder to ``<folder>.stale-<code>`` (numbered if that exists): kept, out of the table."""
    stem = f"{folder.name}.stale-{row_code_version(folder)[:10]}"
    aside, k = folder.with_name(stem), 1
    while aside.exists():
        k += 1
        aside = folder.with_name(f"{stem}-{k}")
    return folder.rename(aside)


def policy_suffix(policy: str) -> str:
    """A row label's policy part: none for the expert, else the policy and its checkpoint's stem."""
    name, _, checkpoint = policy.partition(":")
    return "" if name == "expert" else f" {name}" + (f"-{Path(checkpoint).stem}" if checkpoint else "")


def paper_order(label: str) -> tuple[bool, bool, int, list[str]]:
    """The paper's row order: shirts first, hard before easy, fling, pick&place, both
    (the expert's row before another policy's)."""
    category, kind, primitives, *policy = label.split()
    return category != "shirt", kind != "hard", ("fling", "pick_place", "both").index(primitives), policy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=20, help="tasks per row")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--policy", default="expert", type=policy_arg)
    parser.add_argument("--seed", type=seed_arg, default=0)
    parser.add_argument("--tasks-dir", type=Path, default=Path("runs/bench_tasks"))
    parser.add_argument("--categories", default="shirt,pants,skirt,dress,jumpsuit")
    parser.add_argument("--skip-ablation", action="store_true")
    parser.add_argument("--kinds", default="hard,easy", help="task kinds of the primitive ablation")
    parser.add_argument("--primitives", default=",".join(PRIMITIVES), help="primitive rows of the ablation")
    parser.add_argument("--out", type=Path, default=Path("bench/results/funnel_table"),
                        help="one folder per row; a run goes on with the episodes already there")
    parser.add_argument("--images", type=Path, default=Path("runs/funnel_table_images"),
                        help="each episode's final view and true keypoints, one folder per row")
    parser.add_argument("--refling-after", metavar="N|never",
                        help="canonicalize_align's refling_after (default the skill's); rows get its suffix")
    parser.add_argument("--set-aside-stale", action="store_true",
                        help="move an unfinished row of another code version to <row>.stale-<code> and "
                             "run it again (without this, the table stops there and says so)")
    args = parser.parse_args()
    args.tasks_dir.mkdir(parents=True, exist_ok=True)
    try:
        refling = refling_option(args.refling_after)
    except BadInput as exc:
        sys.exit(f"funnel_table: {exc}")
    refling_suffix = "" if args.refling_after is None else f" refling-{args.refling_after}"

    rows: list[tuple[str, dict]] = []
    start = time.monotonic()
    kinds = [k for k in args.kinds.split(",") if k]
    primitive_rows = [p for p in args.primitives.split(",") if p]
    if unknown := sorted(set(primitive_rows) - set(PRIMITIVES)):
        sys.exit(f"funnel_table: --primitives: expected some of {', '.join(PRIMITIVES)}, found {', '.join(unknown)}")
    # Both primitives first (the row the other tables compare with, and the funnelled
    # views keypoint_funnelled.py measures); the table prints the paper's order.
    runs = [] if args.skip_ablation else [("shirt", kind, prim) for kind in kinds
                                          for prim in PRIMITIVES if prim in primitive_rows]
    shirt_hard_done = not args.skip_ablation and "hard" in kinds and "both" in primitive_rows
    runs += [(c, "hard", "both") for c in args.categories.split(",") if c and (c != "shirt" or not shirt_hard_done)]
    for category, kind, primitives in runs:
        tasks = task_file(args.tasks_dir, category, kind, args.n, args.seed)
        label = f"{category} {kind} {primitives}{policy_suffix(args.policy)}{refling_suffix}"
        folder = label.replace(" ", "_")
        print(f"row {label}: {args.n} tasks, {args.steps} steps", flush=True)
        settings = dict(workers=args.workers, policy=policy_spec(args.policy), primitives=primitives, steps=args.steps,
                        backend={"category": category}, resume=True, images=str(args.images / folder), **refling)
        try:
            try:
                results = evaluate.evaluate_funnel(tasks, out=args.out / folder, **settings)
            except evaluate.StaleRun as stale:
                if not args.set_aside_stale:
                    raise ValueError(f"{stale}; or pass --set-aside-stale") from None
                aside = set_aside(args.out / folder)
                print(f"row {label}: its unfinished episodes of another code version moved to {aside}", flush=True)
                results = evaluate.evaluate_funnel(tasks, out=args.out / folder, **settings)
        except ValueError as exc:  # the folder holds another run's episodes
            sys.exit(f"funnel_table: {exc}")
        summary = evaluate.summarise(results)
        rows.append((label, summary, row_code_version(args.out / folder)))
        print(evaluate.format_table(summary, label), flush=True)

    print()
    width = max([28] + [len(label) + 2 for label, _, _ in rows])
    print(f"{'row (final step)':<{width}}{'R_unf':>8}{'R_A':>8}{'R_C':>8}{'IoU':>8}{'Cov':>8}  code")
    for label, summary, code in sorted(rows, key=lambda row: paper_order(row[0])):
        f = summary["final"]
        cells = "".join(f"{f[c][0]:>8.3f}" if c in f else f"{'-':>8}" for c in evaluate.COLUMNS)
        print(f"{label:<{width}}{cells}  {code[:10]}")
    both = [s["final"]["iou"][0] for label, s, _ in rows if label.split()[:3] == ["shirt", "hard", "both"]
            and "iou" in s["final"]]
    who = policy_suffix(args.policy).strip() or "expert"
    headline = f"{who} on hard shirts: final IoU {both[0]:.3f}" if both else "no hard-shirt row"
    print(f"summary: {len(rows)} rows, {args.n} tasks each, {time.monotonic() - start:.0f} s; {headline} "
          "(paper's learned policy 0.728)")


if __name__ == "__main__":
    main()
