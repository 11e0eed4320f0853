"""Write outputs under a temporary name and rename them when complete.

A stage killed half-way then leaves only `*.tmp-<pid>` names behind, which nothing reads and
.gitignore hides; the next run removes its own stale ones.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from pathlib import Path


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    elif path.exists() or path.is_symlink():
        path.unlink()


def clear_stale(path: Path) -> None:
    for stale in path.parent.glob(f"{path.name}.tmp-*"):
        _remove(stale)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, is_dir: bool = False):
    """Yield a temporary path next to `path`; on success it replaces `path`, on error it is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    clear_stale(path)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    if is_dir:
        tmp.mkdir()
    try:
        yield tmp
    except BaseException:
        _remove(tmp)
        raise
    if path.exists():
        _remove(path)
    os.replace(tmp, path)


def write_json(path: str | os.PathLike, obj) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=2, sort_keys=False) + "\n")


def write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def sweep_stale(roots=("data", "models", "metrics", "plots")) -> int:
    """Remove temporaries left by killed processes (their pid no longer runs); returns how many."""
    removed = 0
    for root in roots:
        for tmp in Path(root).rglob("*.tmp-*") if Path(root).is_dir() else ():
            pid = tmp.name.rsplit(".tmp-", 1)[-1]
            if pid.isdigit() and not _alive(int(pid)):
                _remove(tmp)
                removed += 1
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
