"""Atomic writes of files and directories: build in a temporary sibling, rename into place only when complete."""

from __future__ import annotations

import contextlib
import ctypes
import errno
import json
import os
import shutil
import socket
import tempfile
from pathlib import Path


@contextlib.contextmanager
def atomic_directory(out_dir):
    """Yield a temporary directory next to ``out_dir``; on success it replaces ``out_dir``.

    On any exception (a kill between steps included, as far as Python sees it) the temporary directory
    is removed and ``out_dir`` is left as it was, so nothing half-written ever looks complete. The swap
    is one atomic exchange (Linux ``renameat2``): a reader sees the old directory or the new one, never
    none. Temporaries of killed processes of this host (``kill -9``) are removed on the next start.
    """
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(out_dir)
    tmp = Path(tempfile.mkdtemp(prefix=f"{_temp_prefix(out_dir)}{_HOST}-{os.getpid()}-", dir=out_dir.parent))
    try:
        yield tmp
        if out_dir.exists():
            _replace_directory(tmp, out_dir)
        else:
            os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


_HOST = socket.gethostname().replace("-", "_") or "host"
_RENAME_EXCHANGE = 2  # linux/fs.h


def _temp_prefix(out_dir: Path) -> str:
    return f".{out_dir.name}.tmp-"


def _renameat2_exchange(a: Path, b: Path) -> bool:
    """Swap ``a`` and ``b`` in one step; False where the system cannot (no renameat2, another FS type)."""
    fn = getattr(ctypes.CDLL(None, use_errno=True), "renameat2", None)
    if fn is None:
        return False
    at_fdcwd = -100
    return fn(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), _RENAME_EXCHANGE) == 0


def _replace_directory(new: Path, old: Path) -> None:
    """``new`` takes ``old``'s place; the old contents are then removed."""
    if _renameat2_exchange(new, old):
        shutil.rmtree(new, ignore_errors=True)  # now holds the old contents
        return
    aside = Path(tempfile.mkdtemp(prefix=f"{_temp_prefix(old)}{_HOST}-{os.getpid()}-old-", dir=old.parent))
    os.replace(old, aside / old.name)  # two renames: the gap between them is microseconds, not an rmtree
    os.replace(new, old)
    shutil.rmtree(aside, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def remove_stale_temps(out_dir) -> list[Path]:
    """Remove the temporaries beside ``out_dir`` that :func:`atomic_directory` left in processes of this host
    that are gone (a ``kill -9``); those of live processes, and of other hosts, stay."""
    out_dir = Path(out_dir)
    prefix = f"{_temp_prefix(out_dir)}{_HOST}-"
    gone = []
    for p in out_dir.parent.glob(f"{prefix}*") if out_dir.parent.is_dir() else []:
        pid = p.name[len(prefix) :].split("-", 1)[0]
        if pid.isdigit() and not _alive(int(pid)):
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            gone.append(p)
    return gone


def atomic_write(path, data: str | bytes) -> Path:
    """Write ``data`` (text or bytes) to ``path`` through a temporary sibling and a rename: readers see
    the old file or the whole new one, never a part."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        if isinstance(data, bytes):
            tmp.write_bytes(data)
        else:
            tmp.write_text(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path


def write_json_atomic(path, obj) -> Path:
    """``obj`` as indented, key-sorted JSON, written atomically (:func:`atomic_write`)."""
    return atomic_write(path, json.dumps(obj, indent=1, sort_keys=True))


def remove_matching(directory, pattern: str) -> list[Path]:
    """Remove every file or directory in ``directory`` whose name matches ``pattern``; returns them."""
    directory = Path(directory)
    gone = sorted(directory.glob(pattern)) if directory.is_dir() else []
    for p in gone:
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
    return gone


def remove_orphan_temps(out_dir) -> list[Path]:
    """Remove the temporaries :func:`atomic_directory` left beside ``out_dir`` when a process was killed.

    Call it only while no other process can be writing ``out_dir`` (holding its lock, see hpe_jax.core.locks).
    """
    out_dir = Path(out_dir)
    return remove_matching(out_dir.parent, f".{out_dir.name}.tmp-*")


def check_writable_dir(path) -> Path:
    """``path`` if a directory there can be written (it exists, or can be created: its nearest existing
    ancestor is a writable directory); else one ``OSError`` whose message starts with ``path`` and says
    what is in the way. Checked before any work, not after hours of it. The probe is a temporary file,
    removed at once: nothing is created."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise NotADirectoryError(f"{path}: exists and is not a directory")
    probe = path
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir():
        raise NotADirectoryError(f"{path}: {probe} is a file, so no directory can be made under it")
    try:
        with tempfile.TemporaryFile(dir=probe):
            pass
    except OSError as e:
        raise PermissionError(f"{path}: not writable ({probe}: {e.strerror}); choose another directory") from None
    return path


def is_disk_full(e: BaseException) -> bool:
    """Whether ``e``, or an exception it was raised from (TFDS and orbax wrap the OSError), is a full disk."""
    seen = 0
    while e is not None and seen < 10:
        if (isinstance(e, OSError) and e.errno == errno.ENOSPC) or any(
            s in str(e) for s in ("No space left on device", "RESOURCE_EXHAUSTED")
        ):
            return True
        e, seen = e.__cause__ or e.__context__, seen + 1
    return False


def read_json(path, error=None):
    """The JSON in ``path``; a file that is missing, unreadable or not valid JSON raises ``error(message)``
    naming the file (``error=None``: returns None instead)."""
    path = Path(path)
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        if error is None:
            return None
        raise error(f"{path}: unreadable JSON ({e})") from None
