"""Atomic directories: readers never see a missing directory during a swap, and temporaries of killed
processes are cleared at the next start."""

from __future__ import annotations

import subprocess
import sys
import threading

from hpe_jax.core import fsutil


def test_a_reader_never_sees_the_directory_missing_while_it_is_replaced(tmp_path):
    """Issue 38: concurrent reproduce runs saw "not a model export (no model.json)" once in 6 tries: the old
    folder was removed before the new one was renamed into place."""
    out = tmp_path / "model"
    with fsutil.atomic_directory(out) as tmp:
        (tmp / "model.json").write_text("0")
    missing, stop = [], threading.Event()

    def read():
        while not stop.is_set():
            if not (out / "model.json").is_file():
                missing.append(1)

    reader = threading.Thread(target=read)
    reader.start()
    try:
        for i in range(1, 40):
            with fsutil.atomic_directory(out) as tmp:
                for k in range(20):  # an rmtree of a few files is a window a reader falls into
                    (tmp / f"w{k}").write_bytes(bytes(100))
                (tmp / "model.json").write_text(str(i))
    finally:
        stop.set()
        reader.join()
    assert not missing and (out / "model.json").read_text() == "39"
    assert [p.name for p in tmp_path.iterdir()] == ["model"]  # no temporaries left


def test_temporaries_of_a_killed_process_are_removed_at_the_next_start(tmp_path):
    """Issue 38: a kill -9 during ``teacher build`` left an orphan ``.store.tmp-*``."""
    out = tmp_path / "store"
    code = (
        "import os, sys\n"
        "from hpe_jax.core import fsutil\n"
        f"with fsutil.atomic_directory({str(out)!r}) as tmp:\n"
        "    (tmp / 'latents.npy').write_bytes(bytes(10))\n"
        "    os._exit(9)  # killed mid-write: no cleanup runs\n"
    )
    assert subprocess.run([sys.executable, "-c", code]).returncode == 9
    (orphan,) = tmp_path.glob(".store.tmp-*")
    other_host = tmp_path / ".store.tmp-otherhost-1-abc"  # maybe live on another machine: kept
    other_host.mkdir()
    with fsutil.atomic_directory(out) as tmp:
        assert not orphan.exists() and other_host.exists()
        (tmp / "latents.npy").write_bytes(bytes(10))
    assert sorted(p.name for p in tmp_path.iterdir()) == [other_host.name, "store"]
