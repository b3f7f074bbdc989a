"""Build a model directory beside its target and swap it in only when it is complete.

An export writes into ``.<name>.export-<pid>-<token>`` next to ``<name>`` (same filesystem, so
the swap is a rename), with :data:`~admap.deploy.model_dir.INCOMPLETE_MARKER` inside for as
long as it builds: :meth:`ModelDir.open` refuses such a directory. :func:`commit` swaps it with
the old directory in one atomic ``renameat2(RENAME_EXCHANGE)`` (two renames where the call is
missing) and then deletes the old one; a failure before that removes the build directory and
leaves the old one as it was. A build directory left by a killed export (its process gone) is
deleted by the next export to the same target (:func:`clean_stale`).
"""
from __future__ import annotations

import ctypes
import errno
import os
import secrets
import shutil
from pathlib import Path

from admap.deploy.model_dir import INCOMPLETE_MARKER, MANIFEST

_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


class StagingError(RuntimeError):
    """The target cannot be written or replaced."""


def _prefix(target: Path) -> str:
    return f".{target.name}.export-"


def check_target(target: str | Path) -> Path:
    """``target`` as an absolute path an export may replace; :class:`StagingError` (one line)
    when it is a file, a directory that is not a model directory, or not writable."""
    target = Path(target).absolute()
    if target.exists() or target.is_symlink():
        if target.is_symlink() or not target.is_dir():
            raise StagingError(f"--out {target}: exists and is not a directory")
        if any(target.iterdir()) and not (target / MANIFEST).is_file():
            raise StagingError(f"--out {target}: a non-empty directory that is not an admap model directory "
                               f"(no {MANIFEST}); refusing to replace it")
    parent = target.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StagingError(f"--out {target}: cannot create {parent} ({exc.strerror or exc})") from None
    if not parent.is_dir():
        raise StagingError(f"--out {target}: {parent} is not a directory")
    probe = parent / f"{_prefix(target)}probe-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        probe.mkdir()
        probe.rmdir()
    except OSError as exc:
        raise StagingError(f"--out {target}: cannot write in {parent} ({exc.strerror or exc})") from None
    return target


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def clean_stale(target: str | Path) -> list[Path]:
    """Delete the build directories beside ``target`` whose export process is gone; returns them."""
    target = Path(target).absolute()
    removed = []
    if not target.parent.is_dir():
        return removed
    for p in target.parent.glob(_prefix(target) + "*"):
        pid_text = p.name[len(_prefix(target)):].split("-", 1)[0]
        if p.is_dir() and not p.is_symlink() and pid_text.isdigit() and not _alive(int(pid_text)):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


def stage(target: str | Path) -> Path:
    """A new, marked build directory beside ``target``."""
    target = Path(target).absolute()
    d = target.parent / f"{_prefix(target)}{os.getpid()}-{secrets.token_hex(4)}"
    d.mkdir()
    (d / INCOMPLETE_MARKER).write_text(f"export of {target.name} in progress (pid {os.getpid()})\n")
    return d


def discard(staged: Path) -> None:
    shutil.rmtree(staged, ignore_errors=True)


def _exchange(a: Path, b: Path) -> bool:
    """Atomically swap two paths (Linux ``renameat2``); False where the call is unavailable."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def commit(staged: Path, target: str | Path) -> None:
    """Put the complete build directory ``staged`` at ``target``, replacing what was there."""
    target = Path(target).absolute()
    (staged / INCOMPLETE_MARKER).unlink()
    if not target.exists():
        os.rename(staged, target)
        return
    if not _exchange(staged, target):
        old = target.parent / f"{_prefix(target)}{os.getpid()}-old-{secrets.token_hex(4)}"
        os.rename(target, old)
        os.rename(staged, target)
        staged = old
    # ``staged`` now holds the old directory: marked, then deleted
    (staged / INCOMPLETE_MARKER).write_text("replaced by a newer export; being deleted\n")
    shutil.rmtree(staged, ignore_errors=True)
