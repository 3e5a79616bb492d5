"""Progress on long work: tqdm's bar on a terminal, one line per finished item in a log
file or CI output (tqdm redraws its bar in place, which a file keeps as one endless line)."""

from __future__ import annotations

import sys
import time
from typing import Any


def progress_bar(total: int, desc: str, unit: str, initial: int = 0) -> Any:
    """A bar with tqdm's ``update`` / ``set_postfix_str`` / ``close``. Callers report each
    finished item with ``update`` then ``set_postfix_str``: the line form prints there."""
    if not sys.stderr.isatty():
        return LineProgress(total, desc, unit, initial)
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit=unit, file=sys.stderr)


class LineProgress:
    """One line per finished item: count, elapsed time and what the item gave."""

    def __init__(self, total: int, desc: str, unit: str, initial: int = 0) -> None:
        self.total, self.desc, self.unit = total, desc, unit
        self.done, self.start = initial, time.monotonic()

    def update(self, n: int = 1) -> None:
        self.done += n

    def set_postfix_str(self, text: str) -> None:
        minutes = (time.monotonic() - self.start) / 60
        print(f"{self.desc}: {self.done}/{self.total} {self.unit}s, {minutes:.1f} min: {text}", file=sys.stderr,
              flush=True)

    def close(self) -> None:
        pass
