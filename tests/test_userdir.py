"""The per-user folder: made 0700, and refused when it is a symlink, another's, or open to others."""

import os
import stat
import tempfile

import pytest

from dmlram.core.errors import DmlramError
from dmlram.core.userdir import cache_folder, user_folder


@pytest.fixture
def tmp_root(tmp_path, monkeypatch):
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    return tmp_path


def test_made_private_and_reused(tmp_root):
    folder = user_folder()
    assert folder == str(tmp_root / f"dmlram-{os.getuid()}")
    assert stat.S_IMODE(os.lstat(folder).st_mode) == 0o700
    assert user_folder() == folder


def test_a_planted_symlink_is_refused_not_followed(tmp_root):
    elsewhere = tmp_root / "elsewhere"
    elsewhere.mkdir(mode=0o700)
    (tmp_root / f"dmlram-{os.getuid()}").symlink_to(elsewhere)
    with pytest.raises(DmlramError, match="is not a folder .*remove it"):
        user_folder()


def test_a_folder_open_to_others_is_refused(tmp_root):
    folder = tmp_root / f"dmlram-{os.getuid()}"
    folder.mkdir()
    folder.chmod(0o777)
    with pytest.raises(DmlramError, match=r"open to other users \(mode 0777\)"):
        user_folder()


def test_the_runtime_folder_is_used_where_set(tmp_path, monkeypatch):
    runtime = tmp_path / "run"
    runtime.mkdir(mode=0o700)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(runtime))
    assert user_folder() == str(runtime / "dmlram")


def test_the_cache_folder_is_the_users_cache_and_checked_alike(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    folder = cache_folder()
    assert folder == str(tmp_path / "cache" / "dmlram") and stat.S_IMODE(os.lstat(folder).st_mode) == 0o700
    os.chmod(folder, 0o755)
    with pytest.raises(DmlramError, match=r"open to other users \(mode 0755\)"):
        cache_folder()
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache_folder().startswith(str(tmp_path / "home"))  # the platform's user cache, under HOME
