"""Where the sim keeps what it computed in a fresh process: reference folds
(reference.py) and generated tasks (task_store.py), one folder each under one root."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable


def cache_root() -> Path | None:
    """``$FUNNELS_CACHE_DIR`` (empty: nothing is kept), else ``$XDG_CACHE_HOME/funnels``,
    else ``~/.cache/funnels``."""
    root = os.environ.get("FUNNELS_CACHE_DIR")
    if root is None:
        root = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "funnels")
    return Path(root) if root else None


def write_whole(path: Path, write: Callable[[Path], None]) -> bool:
    """``write(tmp)`` then rename onto ``path``: a reader finds the whole file or none.
    False when it could not be written (a read-only home, a full disk): a cache that
    cannot be kept only costs the next run the time to compute it again."""
    tmp = path.with_name(f"{path.stem}.{os.getpid()}.tmp{path.suffix}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        write(tmp)
        os.replace(tmp, path)
        return True
    except OSError:
        tmp.unlink(missing_ok=True)
        return False
