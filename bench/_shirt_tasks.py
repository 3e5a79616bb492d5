"""What the small shirt benches share: their arguments and the 50 hard test shirts' file."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

HARD_TEST_SHIRTS = "runs/bench_tasks/shirt_hard_test_50_s0.npz"  # bench/fold_table.py makes it


def parse(doc: str, tasks_help: str) -> argparse.Namespace | None:
    """``--n`` (4), ``--workers`` (2) and ``--tasks``; None, after saying so, when the task
    file is missing."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--n", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--tasks", default=HARD_TEST_SHIRTS, help=tasks_help)
    args = parser.parse_args()
    if not Path(args.tasks).exists():
        print(f"{args.tasks}: no such task file (make one with `funnels tasks generate --category shirt "
              "--kind hard --split test --n 50 --out FILE`, or run bench/fold_table.py)", file=sys.stderr)
        return None
    return args
