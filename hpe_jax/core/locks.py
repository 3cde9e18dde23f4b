"""Advisory file locks for stages shared by several jobs on one work directory (``fcntl.flock``).

A lock is a small file beside what it guards; it holds ``pid host time what`` of its holder, which a
waiting job prints. ``flock`` is released by the kernel when the holder dies (``kill -9`` included), so
a stale lock file never blocks anyone: only a live holder does. Lock files are never removed (removing
one while another job waits on it would let a third job in).
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def lock_path(target) -> Path:
    """The lock file of ``target`` (a file or directory): ``.<name>.lock`` beside it."""
    target = Path(target)
    return target.parent / f".{target.name}.lock"


def holder(path) -> str:
    """Who holds (or last held) the lock file ``path``, as written by the holder."""
    try:
        text = Path(path).read_text().strip()
    except OSError:
        text = ""
    return text or "an unknown process"


class FileLock:
    """An exclusive ``flock`` on ``path``; ``what`` names the guarded stage in messages."""

    def __init__(self, path, what: str):
        self.path = Path(path)
        self.what = what
        self._fd: int | None = None

    def try_acquire(self) -> bool:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return False
        os.ftruncate(fd, 0)
        os.write(
            fd,
            f"pid {os.getpid()} on {platform.node()}"
            f" since {time.strftime('%Y-%m-%d %H:%M:%S')} ({self.what})\n".encode(),
        )
        self._fd = fd
        return True

    def acquire(
        self, *, out: Callable[[str], None] = _stderr, poll_s: float = 0.5, report_every_s: float = 60.0
    ) -> None:
        """Wait until the lock is ours, printing who holds it (once, then every ``report_every_s``)."""
        t0 = last = None
        while not self.try_acquire():
            now = time.monotonic()
            if last is None or now - last >= report_every_s:
                t0 = t0 or now
                out(f"waiting for {self.what}: locked by {holder(self.path)} (waited {now - t0:.0f} s)")
                last = now
            time.sleep(poll_s)

    def release(self) -> None:
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> FileLock:
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()


@contextlib.contextmanager
def locked(path, what: str, *, out: Callable[[str], None] = _stderr):
    """Hold the lock ``path`` for the block, waiting (with progress lines) while another job has it."""
    lock = FileLock(path, what)
    lock.acquire(out=out)
    try:
        yield lock
    finally:
        lock.release()


@contextlib.contextmanager
def try_locked(path, what: str):
    """Yield True holding the lock, or False at once when another job holds it."""
    lock = FileLock(path, what)
    ok = lock.try_acquire()
    try:
        yield ok
    finally:
        lock.release()
