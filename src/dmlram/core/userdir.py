"""Folders of this user's, for files other users must not plant or read: `user_folder` for
small files made on the fly (the Panda's URDF), `cache_folder` for what is worth keeping across
logins (the text encoder, extracted from its wheel).

`cache_folder`: `$XDG_CACHE_HOME/dmlram`, else the platform's user cache (platformdirs:
~/.cache/dmlram on Linux, ~/Library/Caches/dmlram on macOS), never a RAM disk that logout empties.
`user_folder`:
`$XDG_RUNTIME_DIR/dmlram` where that is set (a per-user folder the OS made, mode 0700), else
`<temp dir>/dmlram-<uid>`. Either is checked with lstat, never followed: it must be a real
folder (not a symlink), owned by this user, with no access for group or others. Anything else
is refused with a line naming the folder and the fix, since a folder that another user created
first, or a symlink planted there, would let them read or redirect what this user writes.
"""

from __future__ import annotations

import os
import stat
import tempfile

from dmlram.core.errors import DmlramError


def user_folder() -> str:
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime and os.path.isabs(runtime):
        folder = os.path.join(runtime, "dmlram")
    else:
        folder = os.path.join(tempfile.gettempdir(), f"dmlram-{os.getuid()}")
    return _checked(folder)


def cache_folder() -> str:
    from platformdirs import user_cache_dir

    xdg = os.environ.get("XDG_CACHE_HOME")
    parent = xdg if xdg and os.path.isabs(xdg) else user_cache_dir()
    os.makedirs(parent, exist_ok=True)
    return _checked(os.path.join(parent, "dmlram"))


def _checked(folder: str) -> str:
    try:
        os.mkdir(folder, mode=0o700)
    except FileExistsError:
        pass
    info = os.lstat(folder)
    problem = None
    if stat.S_ISLNK(info.st_mode) or not stat.S_ISDIR(info.st_mode):
        problem = "is not a folder (a symlink or a file)"
    elif info.st_uid != os.getuid():
        problem = f"belongs to another user (uid {info.st_uid})"
    elif stat.S_IMODE(info.st_mode) & 0o077:
        problem = f"is open to other users (mode {stat.S_IMODE(info.st_mode):04o})"
    if problem:
        raise DmlramError(f"{folder} {problem}: remove it (or `chmod 700` a folder of yours), "
                          "or set TMPDIR to a folder of your own")
    return folder
