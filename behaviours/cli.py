"""``funnels``: run, validate, list and document behaviour trees.

Exit codes: 0 success, 1 task failure, 2 bad input (tree, config, arguments), 130 Ctrl-C.
Bad input is reported as one line per problem, ``file:line:column: message``; a traceback
is printed only with ``--debug``.
"""

from __future__ import annotations

import argparse
import inspect
import json
import random
import sys
import time
import traceback
from pathlib import Path
from typing import Any, Sequence

from funnels.behaviours.errors import Diagnostic, TreeError, display_path
from funnels.behaviours.runner import EXIT_BAD_INPUT, EXIT_FAILURE, EXIT_INTERRUPTED, EXIT_SUCCESS

DEFAULT_SCHEMA = Path("trees/funnels.schema.json")


class BadInput(Exception):
    """Bad command-line input, a config or a file: printed as is, exit code 2."""


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return EXIT_BAD_INPUT
    try:
        return args.func(args)
    except TreeError as exc:
        print(str(exc), file=sys.stderr)
        return EXIT_BAD_INPUT
    except BadInput as exc:
        print(f"funnels: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("funnels: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except BrokenPipeError:  # `funnels list | head`: the reader left; stop quietly, as shell tools do
        return stdout_closed()


def stdout_closed() -> int:
    """The exit status once stdout's reader has gone; stdout now goes nowhere, so Python's
    last flush at exit does not print a BrokenPipeError of its own."""
    import os

    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return EXIT_FAILURE


EVAL_CONFIG_HELP = ("sim backend settings (YAML, as `funnels run --config`) for every episode; part of the "
                    "run's key, so --resume keeps runs with other settings apart")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="funnels", description=__doc__.splitlines()[0])
    parser.add_argument("--debug", action="store_true", help="print tracebacks of internal errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("run", help="validate and run a tree")
    p.add_argument("tree", type=Path)
    p.add_argument("--backend", default="sim", help="sim (default), ur5, ur5-sim (the UR5 backend on a simulated cell), null")
    p.add_argument("--config", type=Path, help="backend config file (YAML)")
    p.add_argument("--seed", type=seed_arg, default=0, help="seed for the backend and random choices")
    p.add_argument("--max-ticks", type=int, default=100_000, help="stop after this many ticks")
    p.add_argument("--tick-period", type=float, default=0.1, help="run-clock seconds an idle tick takes")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="initial blackboard value (YAML scalar), repeatable")
    sink = p.add_mutually_exclusive_group()
    sink.add_argument("--rrd", type=Path, help="recording path (default runs/<tree>-<time>.rrd)")
    sink.add_argument("--no-log", action="store_true", help="write no recording")
    p.add_argument("--spawn", action="store_true", help="also stream to a new Rerun viewer")
    p.add_argument("--connect", metavar="URL", help="also stream to a running viewer (rerun+http://...)")
    p.add_argument("--quiet", action="store_true", help="no progress line")
    p.add_argument("--dry-run", action="store_true",
                   help="ur5: plan and check every motion and log the arms, send nothing to hardware")
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("validate", help="check tree files; prints nothing when they are valid")
    p.add_argument("trees", type=Path, nargs="+")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE")
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("list", help="every node type with its parameters")
    p.add_argument("--json", action="store_true", help="machine-readable")
    p.set_defaults(func=cmd_list)

    p = sub.add_parser("schema", help="write the JSON Schema of tree files")
    p.add_argument("--out", type=Path, default=DEFAULT_SCHEMA, help=f"default {DEFAULT_SCHEMA}; '-' for stdout")
    p.set_defaults(func=cmd_schema)

    p = sub.add_parser("tasks", help="generate task files (garment start states and goals)")
    tsub = p.add_subparsers(dest="tasks_command", metavar="ACTION", required=True)
    g = tsub.add_parser("generate", help="write N tasks to an .npz task file")
    g.add_argument("--category", default="shirt", help="shirt, pants, skirt, dress, jumpsuit")
    g.add_argument("--kind", default="hard", choices=["hard", "easy"])
    g.add_argument("--split", default="test", choices=["train", "test"])
    g.add_argument("--n", type=int, default=20)
    g.add_argument("--seed", type=seed_arg, default=0)
    g.add_argument("--out", type=Path, required=True)
    g.set_defaults(func=cmd_tasks_generate)

    p = sub.add_parser("eval", help="evaluate a skill over a task set")
    esub = p.add_subparsers(dest="eval_command", metavar="SKILL", required=True)
    e = esub.add_parser("funnel", help="canonicalize-align: the paper's R_unf, R_A, R_C, IoU, coverage")
    e.add_argument("--category", default="shirt")
    e.add_argument("--tasks", type=Path, required=True, help="task file from `funnels tasks generate`")
    e.add_argument("--policy", default="expert", type=policy_arg, help="expert, or value_maps:CHECKPOINT")
    e.add_argument("--primitives", default="both", choices=["both", "fling", "pick_place"])
    e.add_argument("--steps", type=int, default=10, help="actions per episode (paper: 10)")
    which = e.add_mutually_exclusive_group()
    which.add_argument("--n", type=int, help="only the first N tasks")
    which.add_argument("--only", type=task_list, metavar="I,J,...", help="only these tasks (indices in the file)")
    e.add_argument("--workers", type=int, default=2, help="parallel sim workers on Ray; 0: in this process")
    e.add_argument("--ray-address", help="join this Ray cluster instead of starting a local one")
    e.add_argument("--out", type=Path, help="results folder (default runs/eval-funnel-<time>), rewritten after "
                                            "every episode")
    e.add_argument("--resume", action="store_true", help="keep the episodes already in --out (the same tasks, "
                                                         "settings and code) and run only the others")
    e.add_argument("--images", action="store_true", help="also write each episode's final view and the "
                                                         "simulator's keypoints on it (OUT/images)")
    e.add_argument("--config", type=Path, metavar="FILE", help=EVAL_CONFIG_HELP)
    e.add_argument("--refling-after", metavar="N|never",
                   help="canonicalize_align's refling_after (steps without a better IoU before a forced "
                        "fling; default the skill's, 1); never: the policy chooses every primitive")
    e.set_defaults(func=cmd_eval_funnel)
    f = esub.add_parser("fold", help="the folding table: fold success from the crumpled start, after flings, "
                                     "after the funnel")
    f.add_argument("--tasks", type=Path, required=True,
                   help="task file from `funnels tasks generate` (shirt or pants: the fold follows the garment)")
    f.add_argument("--starts", default="crumpled,coverage,fling,funnel",
                   help="comma-separated rows: crumpled (no unfolding), coverage (flings for coverage only, blind to "
                        "the target), fling (the policy's flings only), funnel (full)")
    f.add_argument("--policy", default="expert", type=policy_arg,
                   help="unfolding policy: expert, or value_maps:CHECKPOINT")
    f.add_argument("--steps", type=int, default=10, help="funnel actions at most (paper: 10)")
    f.add_argument("--fling-steps", type=int, default=3, help="flings at most for the fling row")
    f.add_argument("--funnel-attempts", type=int, default=3,
                   help="funnel row: funnels (each after the first from a fresh fling) until the keypoints are found, "
                        "as trees/subtrees/funnel_keypoints.yaml")
    f.add_argument("--until-iou", type=float, metavar="IOU",
                   help="IoU at which the funnel and fling rows stop (default 0.75, as the trees' funnel_keypoints)")
    f.add_argument("--detector", default="template", type=detector_list,
                   help="keypoint detector the folds use: template, learned or truth; or several, comma-separated, "
                        "tried in order (learned,template: the template where the learned one refuses)")
    which = f.add_mutually_exclusive_group()
    which.add_argument("--n", type=int, help="only the first N tasks")
    which.add_argument("--only", type=task_list, metavar="I,J,...", help="only these tasks (indices in the file)")
    f.add_argument("--workers", type=int, default=2, help="parallel sim workers on Ray; 0: in this process")
    f.add_argument("--ray-address", help="join this Ray cluster instead of starting a local one")
    f.add_argument("--images", action="store_true", help="also write before/after-fold camera images")
    f.add_argument("--config", type=Path, metavar="FILE", help=EVAL_CONFIG_HELP)
    f.add_argument("--out", type=Path, help="results folder (default runs/eval-fold-<time>), rewritten after "
                                            "every episode")
    f.add_argument("--resume", action="store_true", help="keep the folds already in --out (the same tasks, "
                                                         "settings and code) and run only the others")
    f.set_defaults(func=cmd_eval_fold)

    p = sub.add_parser("train", help="train a learned model (funnel policy, keypoint detector)",
                       add_help=False)
    p.add_argument("model", choices=["funnel", "keypoints"], help="what to train; `funnels train MODEL -h` for options")
    p.add_argument("rest", nargs=argparse.REMAINDER)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("check-robot", help="connect to the UR5 arms and camera, report, move nothing")
    p.add_argument("--config", type=Path, required=True, help="robot config (see examples/robot.yaml)")
    p.set_defaults(func=cmd_check_robot)

    p = sub.add_parser("calibrate", help="calibrate the camera or an arm base in the table frame")
    p.add_argument("what", choices=["camera", "arm"])
    p.add_argument("--config", type=Path, required=True, help="robot config (see examples/robot.yaml)")
    p.add_argument("--arm", choices=["left", "right"], help="which arm (calibrate arm)")
    p.add_argument("--frames", type=int, default=5, help="camera frames to average (calibrate camera)")
    p.add_argument("--corners", help="board corner ids to touch, comma-separated (calibrate arm)")
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("view", help="open a recording in the Rerun viewer, or screenshot it")
    p.add_argument("rrd", type=Path)
    p.add_argument("--screenshot", type=Path, metavar="OUT.png", help="render headless to a PNG instead")
    p.add_argument("--tick", type=int, help="the tick to show (default: the last)")
    p.set_defaults(func=cmd_view)
    return parser


# ------------------------------------------------------------------------- commands
def cmd_validate(args: argparse.Namespace) -> int:
    from funnels.behaviours.loader import validate_tree

    overrides = parse_sets(args.sets)
    problems: list[Diagnostic] = []
    for tree in args.trees:
        problems.extend(validate_tree(tree, overrides=overrides))
    for problem in problems:
        print(problem, file=sys.stderr)
    return EXIT_BAD_INPUT if problems else EXIT_SUCCESS


def cmd_run(args: argparse.Namespace) -> int:
    from funnels.behaviours import runner
    from funnels.behaviours.loader import load_tree
    from funnels.robots.base import make_backend

    built = load_tree(args.tree, overrides=parse_sets(args.sets))
    config = dict(built.backend.get(args.backend, {}))  # what the tree asks of this backend ...
    config.update(load_backend_config(args.config, args.backend))  # ... the config file wins
    random.seed(args.seed)
    try:
        import numpy as np

        np.random.seed(args.seed)
    except ImportError:
        pass
    if "seed" not in config and _accepts(args.backend, "seed"):
        config["seed"] = args.seed
    world = getattr(_factory(args.backend), "world_settings", None)
    if world is not None and "sim" not in config:  # a simulated cell: its world as that backend's
        config["sim"] = {"seed": args.seed, **built.backend.get(world, {})}
    if args.dry_run:
        if not _accepts(args.backend, "dry_run"):
            raise BadInput(f"--dry-run: backend '{args.backend}' has no dry run")
        config["dry_run"] = True
    missing = _required(args.backend) - set(config)
    if missing:  # before the backend's own TypeError, which names its __init__, not the flag
        if missing == {"config"}:
            raise BadInput(f"backend '{args.backend}' needs --config FILE, its robot config "
                           "(examples/robot.yaml is one to copy)")
        raise BadInput(f"backend '{args.backend}' needs --config FILE giving {', '.join(sorted(missing))}")
    try:
        backend = make_backend(args.backend, config)
    except KeyError as exc:
        raise BadInput(exc.args[0]) from None
    except (TypeError, ValueError) as exc:
        where = display_path(args.config) if args.config else f"backend '{args.backend}'"
        raise BadInput(f"{where}: {exc}") from None
    except TreeError:
        raise
    except Exception as exc:  # a backend that refuses to start (calibration, connection) says why
        if args.debug:
            traceback.print_exc()
        raise BadInput(f"backend '{args.backend}' cannot start: {exc}") from None

    log = _open_log(args, built.name)
    result = None
    try:
        result = runner.run(built, backend, log, max_ticks=args.max_ticks, tick_period=args.tick_period,
                            progress=not args.quiet and sys.stderr.isatty())
    except Exception as exc:
        log.close(summary=f"ERROR: {exc}")
        backend.close()
        print(f"funnels: {built.name}: ERROR: {exc}", file=sys.stderr)
        if args.debug:
            traceback.print_exc()
        else:
            print("funnels: run with --debug for the traceback", file=sys.stderr)
        if getattr(log, "path", None):
            print(f"funnels: the recording up to the error is in {log.path}", file=sys.stderr)
        return EXIT_FAILURE
    summary = result.summary(built.name)
    log.close(summary=summary)
    backend.close()
    print(summary)
    return result.exit_code


def cmd_list(args: argparse.Namespace) -> int:
    from funnels.behaviours.registry import REGISTRY

    entries = []
    for node_type in REGISTRY.all():
        params = []
        for name, info in node_type.params.model_fields.items():
            port = "input" if name in node_type.inputs else "output" if name in node_type.outputs else "param"
            default = None if info.is_required() else info.get_default(call_default_factory=True)
            params.append({
                "name": name,
                "type": _type_name(info.annotation),
                "default": default,
                "required": info.is_required(),
                "port": port,
                "doc": info.description or "",
            })
        entries.append({"name": node_type.name, "kind": node_type.kind, "doc": node_type.doc,
                        "children": node_type.children, "params": params})
    entries.append({"name": "subtree", "kind": "subtree", "doc": "include another tree file with arguments",
                    "children": "none", "params": [
                        {"name": "file", "type": "str", "default": None, "required": True, "port": "param",
                         "doc": "tree file, relative to the including file"},
                        {"name": "args", "type": "dict", "default": {}, "required": False, "port": "param",
                         "doc": "values or {key} remaps for the file's args"}]})
    if args.json:
        print(json.dumps(entries, indent=2, default=str))
        return EXIT_SUCCESS
    for entry in entries:
        kids = {"many": " [children]", "one": " [child]"}.get(entry["children"], "")
        print(f"{entry['name']} ({entry['kind']}){kids}: {entry['doc']}")
        for p in entry["params"]:
            default = "required" if p["required"] else f"default {json.dumps(p['default'], default=str)}"
            port = {"input": " [input: literal or {key}]", "output": " [output: {key}]"}.get(p["port"], "")
            print(f"    {p['name']}: {p['type']}, {default}{port}  {p['doc']}")
    return EXIT_SUCCESS


def cmd_schema(args: argparse.Namespace) -> int:
    from funnels.behaviours.registry import REGISTRY
    from funnels.behaviours.spec import json_schema

    text = json.dumps(json_schema(REGISTRY), indent=2, default=str) + "\n"
    if str(args.out) == "-":
        sys.stdout.write(text)
    else:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text)
        print(f"wrote {args.out}", file=sys.stderr)
    return EXIT_SUCCESS


def cmd_tasks_generate(args: argparse.Namespace) -> int:
    from funnels.robots.sim.garments import CATEGORIES
    from funnels.robots.sim.tasks import generate_tasks, save_tasks

    if args.n < 1:
        raise BadInput(f"--n {args.n}: expected at least 1 task")
    if args.category not in CATEGORIES:
        raise BadInput(f"--category {args.category!r}: expected one of {', '.join(CATEGORIES)}")
    print(f"generating {args.n} {args.kind} {args.category} tasks ({args.split} split)...", file=sys.stderr)
    try:
        tasks = generate_tasks(args.category, args.kind, args.split, args.n, seed=args.seed, progress=True)
    except (KeyError, ValueError) as exc:
        raise BadInput(str(exc.args[0] if exc.args else exc)) from None
    path = save_tasks(tasks, args.out)
    print(f"wrote {len(tasks)} tasks to {path}")
    return EXIT_SUCCESS


SEED_MAX = 2**32 - 1  # numpy's and pybullet's seeds are unsigned 32-bit


def seed_arg(text: str) -> int:
    """``--seed N``: a whole number 0 .. 2**32 - 1 (an argparse type: numpy refuses others
    with a traceback deep in the run)."""
    try:
        seed = int(text)
    except ValueError:
        seed = -1
    if not 0 <= seed <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"expected a whole number from 0 to {SEED_MAX}, got {text!r}")
    return seed


def task_list(text: str) -> list[int]:
    """``--only 5,7,9``: task indices."""
    try:
        indices = [int(i) for i in text.split(",") if i.strip()]
    except ValueError:
        indices = []
    if not indices or min(indices) < 0:
        raise argparse.ArgumentTypeError(f"expected comma-separated task indices (e.g. 5,7,9), got {text!r}")
    return indices


def detector_list(text: str) -> str:
    """``--detector learned,template``: a detector, or a chain tried in order."""
    from funnels.skills.evaluate import detector_chain

    try:
        return ",".join(detector_chain(text))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def policy_arg(text: str) -> str:
    """``--policy expert|value_maps:CHECKPOINT``, checked before any work starts (an argparse
    type: a typo is one line now, not a broken row after the task's reference fold)."""
    from funnels.skills import resolve_checkpoint_path
    from funnels.skills.policies import policy_names

    name, colon, arg = text.partition(":")
    known = policy_names()
    if name not in known:
        raise argparse.ArgumentTypeError(f"expected one of {', '.join(known)} (value_maps:CHECKPOINT for a "
                                         f"trained policy), got {text!r}")
    if name == "value_maps" and arg and not resolve_checkpoint_path(arg).is_file():
        raise argparse.ArgumentTypeError(f"{text!r}: checkpoint {arg} not found (nor a shipped one of that name)")
    if name != "value_maps" and colon:
        raise argparse.ArgumentTypeError(f"{text!r}: policy '{name}' takes no checkpoint")
    return text


def policy_spec(text: str) -> Any:
    """``expert`` or ``value_maps:CHECKPOINT`` as the tree's policy spec."""
    name, _, arg = text.partition(":")
    if name == "value_maps":
        return {"value_maps": {"checkpoint": arg}} if arg else "value_maps"
    return name


def cmd_eval_funnel(args: argparse.Namespace) -> int:
    from funnels.skills import evaluate

    if not args.tasks.is_file():
        raise BadInput(f"{args.tasks}: task file not found (make one with `funnels tasks generate`)")
    out = args.out or Path("runs") / f"eval-funnel-{time.strftime('%Y%m%d-%H%M%S')}"
    start = time.monotonic()
    if args.resume and args.out is None:
        raise BadInput("--resume needs --out: the folder of the evaluation to go on with")
    backend = {"category": args.category, **load_backend_config(args.config, "sim")}
    try:
        results = evaluate.evaluate_funnel(str(args.tasks), n=args.n, indices=args.only, workers=args.workers,
                                           ray_address=args.ray_address, out=out, resume=args.resume,
                                           policy=policy_spec(args.policy), primitives=args.primitives,
                                           steps=args.steps, backend=backend,
                                           images=str((out / "images").resolve()) if args.images else None,
                                           **refling_option(args.refling_after))
    except ValueError as exc:  # --resume on a folder of another run, --only past the file's end
        raise BadInput(str(exc)) from None
    summary = evaluate.summarise(results)
    label = f"{args.policy}/{args.primitives}"
    print(evaluate.format_table(summary, label))
    failed = [r for r in results if r.error]
    early = [r for r in results if r.ended]
    csv_path = out / "episodes.csv"
    print(f"{len(results) - len(failed)} episodes ({len(failed)} failed, {len(early)} stopped before "
          f"--steps {args.steps}: the ended column says why), "
          f"{time.monotonic() - start:.0f} s wall; results in {csv_path.parent}")
    return EXIT_FAILURE if len(failed) == len(results) else EXIT_SUCCESS


def refling_option(text: str | None) -> dict[str, Any]:
    """``--refling-after N|never`` as run_funnel_episode's keyword; nothing when not given,
    so the runs stored before the option existed still resume."""
    if text is None:
        return {}
    if text == "never":
        return {"refling_after": None}
    if not text.isdigit() or int(text) < 1:
        raise BadInput(f"--refling-after: expected a whole number of steps >= 1 or 'never', got {text!r}")
    return {"refling_after": int(text)}


def fold_starts(text: str) -> list[str]:
    """``--starts crumpled,funnel``: the fold table's rows, checked."""
    from funnels.skills.evaluate import FOLD_STARTS

    starts = [s.strip() for s in text.split(",") if s.strip()]
    if not starts or any(s not in FOLD_STARTS for s in starts):
        raise BadInput(f"--starts: expected some of {', '.join(FOLD_STARTS)}, got {text!r}")
    return starts


def cmd_eval_fold(args: argparse.Namespace) -> int:
    from funnels.robots.sim.tasks import load_tasks
    from funnels.skills import evaluate

    if not args.tasks.is_file():
        raise BadInput(f"{args.tasks}: task file not found (make one with `funnels tasks generate`)")
    starts = fold_starts(args.starts)
    try:
        count = len(load_tasks(args.tasks))
    except Exception as exc:  # noqa: BLE001 - any unreadable file gets the same one-line answer
        raise BadInput(f"{args.tasks}: not a task file ({type(exc).__name__}: {exc})") from None
    if count == 0 or (args.n is not None and args.n < 1):
        raise BadInput(f"{args.tasks}: expected at least one task, got {count if count == 0 else f'--n {args.n}'}")
    if args.resume and args.out is None:
        raise BadInput("--resume needs --out: the folder of the evaluation to go on with")
    if args.until_iou is not None and not 0.0 < args.until_iou <= 1.0:
        raise BadInput(f"--until-iou: expected an IoU in (0, 1], got {args.until_iou}")
    # Only when given, so the runs stored before these options existed still resume.
    given = {} if args.until_iou is None else {"stop_iou": args.until_iou}
    config = load_backend_config(args.config, "sim")
    if config:
        given["backend"] = config
    out = args.out or Path("runs") / f"eval-fold-{time.strftime('%Y%m%d-%H%M%S')}"
    start = time.monotonic()
    try:
        results = evaluate.evaluate_fold(str(args.tasks), n=args.n, indices=args.only, workers=args.workers,
                                         ray_address=args.ray_address, starts=starts, policy=policy_spec(args.policy),
                                         steps=args.steps, fling_steps=args.fling_steps,
                                         funnel_attempts=args.funnel_attempts, detector=args.detector, out=out,
                                         **given,
                                         resume=args.resume,
                                         images=str((out / "images").resolve()) if args.images else None,
                                         references=str((out / "references").resolve()))
    except ValueError as exc:  # --resume on a folder of another run, --only past the file's end
        raise BadInput(str(exc)) from None
    print(evaluate.format_fold_table(evaluate.summarise_fold(results)))
    broken = [r for r in results if r.error]
    path = out / "folds.csv"
    print(f"{len(results)} folds ({len(broken)} broke), {time.monotonic() - start:.0f} s wall; results in {path.parent}")
    return EXIT_FAILURE if len(broken) == len(results) else EXIT_SUCCESS


def cmd_train(args: argparse.Namespace) -> int:
    """Hands over to the trainer's own argument parser (its options are its own)."""
    if args.model == "funnel":
        from funnels.skills.policies import training

        return training.main(args.rest)
    return train_keypoints_main(args.rest)


def train_keypoints_main(argv: list[str]) -> int:
    """``funnels train keypoints``: the DeepLabv3 heatmap detector on sim renders."""
    ap = argparse.ArgumentParser(prog="funnels train keypoints", description="train a keypoint detector")
    ap.add_argument("--category", default="shirt")
    ap.add_argument("--out", type=Path, required=True, help="checkpoint to write (.pt)")
    ap.add_argument("--samples", type=int, default=200, help="sim configurations (coverage >= 60%%)")
    ap.add_argument("--epochs", type=int, default=40)
    ap.add_argument("--seed", type=seed_arg, default=0)
    ap.add_argument("--cache", type=Path, help="dataset cache (.npz), reused when present")
    ap.add_argument("--turn-over", type=float, default=0.0,
                    help="share of renders turned back side up (the funnel leaves some shirts so)")
    ap.add_argument("--recolour", type=float, default=0.0, help="share of renders with the cloth's colours changed")
    a = ap.parse_args(argv)
    from funnels.perception.keypoint_model import Augment, KeypointError, names_for, train_keypoints

    try:
        names_for(a.category)
    except KeypointError as exc:
        raise BadInput(f"--category: {exc}") from None
    for name, share in (("--turn-over", a.turn_over), ("--recolour", a.recolour)):
        if not 0.0 <= share <= 1.0:
            raise BadInput(f"{name}: expected a share between 0 and 1, got {share}")
    report = train_keypoints(a.category, a.out, n_samples=a.samples, epochs=a.epochs, seed=a.seed, cache=a.cache,
                             augment=Augment(turn_over=a.turn_over, recolour=a.recolour))
    shown = {k: v for k, v in report.items() if k != "loss_history"}
    print(json.dumps(shown, indent=1, default=str))
    return EXIT_SUCCESS


def cmd_check_robot(args: argparse.Namespace) -> int:
    from funnels.robots.ur5.backend import check_robot_report
    from funnels.robots.ur5.config import load_config

    report, ok = check_robot_report(load_config(args.config))
    print(report)
    return EXIT_SUCCESS if ok else EXIT_FAILURE


def cmd_calibrate(args: argparse.Namespace) -> int:
    from funnels.robots.ur5.calibration import run_arm_calibration, run_camera_calibration
    from funnels.robots.ur5.config import load_config

    cfg = load_config(args.config)
    if args.what == "camera":
        report, ok = run_camera_calibration(cfg, frames=args.frames)
    else:
        if args.arm is None:
            raise BadInput("calibrate arm: say which with --arm left|right")
        corners = None
        if args.corners:
            try:
                corners = [int(c) for c in args.corners.split(",")]
            except ValueError:
                raise BadInput(f"--corners {args.corners!r}: expected comma-separated corner ids") from None
        report, ok = run_arm_calibration(cfg, args.arm, corners=corners)
    print(report)
    return EXIT_SUCCESS if ok else EXIT_FAILURE


def cmd_view(args: argparse.Namespace) -> int:
    from funnels.behaviours import viewer

    if not args.rrd.is_file():
        raise BadInput(f"{args.rrd}: recording not found")
    if args.screenshot:
        viewer.screenshot(args.rrd, args.screenshot, tick=args.tick)
        print(f"wrote {args.screenshot}")
        return EXIT_SUCCESS
    viewer.open_viewer(args.rrd)
    return EXIT_SUCCESS


# -------------------------------------------------------------------------- helpers
def parse_sets(items: list[str]) -> dict[str, Any]:
    """``--set key=value`` pairs; values are YAML scalars (``3``, ``true``, ``[1, 2]``)."""
    import yaml

    from funnels.behaviours.registry import KEY_REF

    values: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not KEY_REF.match("{" + key.strip() + "}"):
            raise BadInput(f"--set {item!r}: expected KEY=VALUE with KEY an identifier")
        try:
            values[key.strip()] = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError as exc:
            raise BadInput(f"--set {key}: value is not valid YAML ({exc.__class__.__name__})") from None
    return values


def load_backend_config(path: Path | None, backend: str) -> dict[str, Any]:
    """The backend config file as keyword arguments, checked with file:line:column errors
    by the backend's own ``config_from_node``, ``Config`` model or ``check_settings`` (names
    and values, nested ones included), else against its signature's names."""
    if path is None:
        return {}
    from funnels.behaviours.source import read_yaml

    display = display_path(path)
    doc = read_yaml(path, display)
    if not isinstance(doc.value, dict):
        raise TreeError([Diagnostic(display, doc.line, doc.column, "expected a mapping of backend settings")])
    factory = _factory(backend)
    model = getattr(factory, "Config", None)
    from_node = getattr(factory, "config_from_node", None)
    if from_node is not None:  # the backend validates its own file, with positions
        return {"config": from_node(doc, display, base_dir=path.resolve().parent), "config_path": path}
    if model is not None:
        from pydantic import ValidationError

        try:
            return {"config": model.model_validate(doc.plain()), "config_path": path}
        except ValidationError as exc:
            problems = []
            for err in exc.errors():
                line, col = doc.at(err["loc"])
                dotted = ".".join(str(p) for p in err["loc"])
                problems.append(Diagnostic(display, line, col, f"'{dotted}': {err['msg']}"))
            raise TreeError(problems) from None
    checker = getattr(factory, "check_settings", None)
    if checker is not None:  # the backend walks its own settings, names and values
        from funnels.robots.base import SettingError

        try:
            checker(doc.plain())
        except SettingError as exc:
            if exc.known is not None:
                owner_path, key = exc.path[:-1], exc.path[-1]
                owner = f"'{'.'.join(owner_path)}'" if owner_path else f"backend '{backend}'"
                raise _unknown_setting(_node_at(doc, owner_path), key, exc.known, display, owner) from None
            line, col = doc.at(exc.path)
            raise TreeError([Diagnostic(display, line, col, str(exc))]) from None
        return doc.plain()
    accepted = _parameters(factory)
    if accepted is not None:
        for key in doc.value:
            if key not in accepted:
                raise _unknown_setting(doc, key, accepted, display, f"backend '{backend}'")
    return doc.plain()


def _node_at(doc: Any, path: tuple[str, ...]) -> Any:
    node = doc
    for part in path:
        node = node.value[part]
    return node


def _unknown_setting(node: Any, key: str, known: set[str], display: str, owner: str) -> TreeError:
    """``owner`` has no setting ``key``: at its line, with a did-you-mean and the known ones."""
    import difflib

    close = difflib.get_close_matches(str(key), sorted(known), n=1)
    hint = f" (did you mean '{close[0]}'?)" if close else ""
    line, col = node.key_marks.get(key, (node.line, node.column))
    return TreeError([Diagnostic(display, line, col, f"{owner} has no setting '{key}'{hint}; "
                                                     f"settings: {', '.join(sorted(known))}")])


def _factory(backend: str) -> Any:
    import importlib

    from funnels.robots import base

    factory = base._BACKENDS.get(backend)
    if factory is None:
        raise BadInput(f"unknown backend '{backend}' (known: {', '.join(base.backend_names())})")
    if isinstance(factory, str):
        module, _, attr = factory.partition(":")
        factory = getattr(importlib.import_module(module), attr)
    return factory


def _parameters(factory: Any, required: bool = False) -> set[str] | None:
    """The settings ``factory`` takes by name (``required``: those with no default); None
    when it has no signature to read."""
    try:
        sig = inspect.signature(factory)
    except (TypeError, ValueError):
        return None
    names = {n for n, p in sig.parameters.items() if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)
             and not (required and p.default is not p.empty)}
    return names - {"self"}


def _required(backend: str) -> set[str]:
    """The backend's settings that have no default."""
    try:
        return _parameters(_factory(backend), required=True) or set()
    except (BadInput, ImportError):
        return set()


def _accepts(backend: str, name: str) -> bool:
    try:
        params = _parameters(_factory(backend))
    except (BadInput, ImportError):
        return False
    return params is None or name in params


def _open_log(args: argparse.Namespace, tree_name: str) -> Any:
    from funnels.behaviours.tick_log import NullLog, TickLog

    if args.no_log and not (args.spawn or args.connect):
        return NullLog()
    path = None
    if not args.no_log:
        path = args.rrd or Path("runs") / f"{tree_name}-{time.strftime('%Y%m%d-%H%M%S')}.rrd"
    return TickLog.open(tree_name=tree_name, rrd_path=path, spawn=args.spawn, connect=args.connect)


def _type_name(annotation: Any) -> str:
    import typing

    if typing.get_origin(annotation) is typing.Literal:
        return " | ".join(repr(a) for a in typing.get_args(annotation))
    text = str(annotation) if typing.get_origin(annotation) else getattr(annotation, "__name__", str(annotation))
    return text.replace("typing.", "")


if __name__ == "__main__":
    sys.exit(main())
