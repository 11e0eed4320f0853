"""A folder of this user's under the temp dir, for files other users must not plant or read."""

from __future__ import annotations

import os
import tempfile


def user_folder() -> str:
    """`<temp dir>/dmlram-<uid>`, mode 0700 (the warm servers' sockets, the Panda's URDF); refused
    if another user owns it."""
    folder = os.path.join(tempfile.gettempdir(), f"dmlram-{os.getuid()}")
    os.makedirs(folder, mode=0o700, exist_ok=True)
    if os.stat(folder).st_uid != os.getuid():
        raise PermissionError(f"{folder} belongs to another user; remove it, or set TMPDIR to a folder of your own")
    return folder
