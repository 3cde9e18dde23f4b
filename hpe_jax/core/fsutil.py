"""Atomic writes of files and directories: build in a temporary sibling, rename into place only when complete."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from pathlib import Path


@contextlib.contextmanager
def atomic_directory(out_dir):
    """Yield a temporary directory next to ``out_dir``; on success it replaces ``out_dir``.

    On any exception (a kill between steps included, as far as Python sees it) the temporary directory
    is removed and ``out_dir`` is left as it was, so nothing half-written ever looks complete.
    """
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    try:
        yield tmp
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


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
