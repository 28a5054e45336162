"""One advisory file lock (``fcntl.flock``) for whatever two local processes could write at once:
an embedding store, a dataset folder being collected, a SQLite file's first schema (MLflow and
Optuna each create theirs on first use: ``sqlite_init_lock``).

The lock file lives beside what it guards, never inside a folder that a writer may delete. A
second writer says what it waits for, then waits; when its turn comes, it sees the first one's
finished work (a current store, collected episodes) and skips it.
"""

from __future__ import annotations

import fcntl
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def file_lock(path: str | os.PathLike, what: str = "", log=print) -> Iterator[None]:
    """Hold an exclusive lock on ``path`` (created if missing) for the block."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as fh:
        try:
            fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            if what:
                log(f"[lock] waiting for another process writing {what} ({path})", flush=True)
            fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


@contextmanager
def sqlite_init_lock(uri: str):
    """Serialise first-time schema creation of a SQLite file between local processes."""
    if not uri.startswith("sqlite:///"):
        yield
        return
    db = Path(uri.removeprefix("sqlite:///"))
    with file_lock(db.with_name(db.name + ".lock")):
        yield
