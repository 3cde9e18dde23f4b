"""The evaluation commands re-execute themselves once with glibc's huge-page tunable (hpe_jax.core.host_memory)."""

import os
import subprocess
import sys

import pytest

from hpe_jax.core import host_memory

HERE = ["--models", "m", "--data", "d"]


@pytest.fixture
def command_line(monkeypatch):
    """This process as if started as ``python -m experiments.reproduce`` + :data:`HERE`."""
    monkeypatch.setattr(sys, "argv", ["reproduce", *HERE])
    monkeypatch.setattr(sys, "orig_argv", [sys.executable, "-m", "experiments.reproduce", *HERE])
    monkeypatch.setattr(host_memory, "glibc_version", lambda: (2, 36))
    monkeypatch.setattr(host_memory, "huge_pages_possible", lambda: True)


def test_what_is_left_alone(command_line, monkeypatch):
    env = {"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}
    assert host_memory.should_reexec(HERE, env)
    assert not host_memory.should_reexec(HERE, {"HPE_HUGEPAGES": "0"})
    assert not host_memory.should_reexec(HERE, {"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"})  # the user's own
    assert not host_memory.should_reexec(["--models", "other"], env)  # not this process's command line
    assert not host_memory.should_reexec([], {})
    monkeypatch.setattr(sys, "orig_argv", [sys.executable, "-m", "pytest", "tests"])  # run in-process
    assert not host_memory.should_reexec(HERE, env)


def test_old_or_other_c_libraries_are_left_alone(command_line, monkeypatch):
    monkeypatch.setattr(host_memory, "glibc_version", lambda: (2, 34))  # the tunable came in 2.35
    assert not host_memory.should_reexec(HERE, {})
    monkeypatch.setattr(host_memory, "glibc_version", lambda: None)  # musl, macOS
    assert not host_memory.should_reexec(HERE, {})


def test_the_users_tunables_are_kept():
    assert host_memory.with_setting("") == "glibc.malloc.hugetlb=1"
    assert host_memory.with_setting("glibc.malloc.arena_max=2") == "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"


def test_transparent_huge_pages_never_is_read(tmp_path):
    f = tmp_path / "enabled"
    f.write_text("always madvise [never]\n")
    assert not host_memory.huge_pages_possible(str(f))
    f.write_text("always [madvise] never\n")
    assert host_memory.huge_pages_possible(str(f))
    assert not host_memory.huge_pages_possible(str(tmp_path / "absent"))


# Prints its pid, its tunables and the page faults of filling a fresh 64 MiB malloc block 8 times (over
# glibc's largest mmap threshold, 32 MiB: mapped afresh each time, as XLA's temporaries are), then
# re-executes (once: the second process has the tunable). Not numpy: it asks for huge pages itself.
PROBE = """
import ctypes, os, resource, sys
from hpe_jax.core import host_memory
libc = ctypes.CDLL(None)
libc.malloc.restype, libc.free.argtypes = ctypes.c_void_p, [ctypes.c_void_p]
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(8):
    block = libc.malloc(64 << 20)
    ctypes.memset(block, 1, 64 << 20)
    libc.free(block)
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
print(os.getpid(), os.environ.get("GLIBC_TUNABLES", ""), faults, sys.argv[1:], flush=True)
host_memory.reexec_with_hugepages(sys.argv[1:])
"""


@pytest.mark.skipif(
    (host_memory.glibc_version() or (0, 0)) < (2, 35) or not host_memory.huge_pages_possible(),
    reason="needs glibc >= 2.35 and transparent huge pages",
)
def test_the_process_reexecutes_once_with_huge_pages_and_faults_less():
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "HPE_HUGEPAGES")}
    out = subprocess.run(
        [sys.executable, "-c", PROBE, "--flag", "x y"], capture_output=True, text=True, env=env, check=True
    ).stdout.splitlines()
    assert len(out) == 2, out  # the first process, then the re-executed one; no loop
    first, second = out[0].split(" ", 3), out[1].split(" ", 3)
    assert first[0] == second[0]  # exec keeps the process
    assert first[1] == "" and second[1] == host_memory.SETTING
    assert first[3] == second[3] == "['--flag', 'x y']"
    # 8 x 64 MiB: ~131,000 faults in 4 KiB pages, ~4,400 with huge pages (measured: 131,080 and 4,352).
    assert int(second[2]) < int(first[2]) / 4, out


def test_reproduce_and_evaluate_ask_for_huge_pages_once_their_arguments_parse(monkeypatch, tmp_path):
    from experiments import reproduce
    from hpe_jax import cli

    asked = []
    monkeypatch.setattr(reproduce, "reexec_with_hugepages", asked.append)
    monkeypatch.setattr(cli, "reexec_with_hugepages", asked.append)
    absent = str(tmp_path / "absent")
    assert reproduce.main(["--models", absent, "--data", absent]) == 2  # runs on, then answers error:
    assert cli.run("evaluate", ["--checkpoint", absent]) == 2
    assert asked == [["--models", absent, "--data", absent], ["--checkpoint", absent]]
    with pytest.raises(SystemExit):
        reproduce.main(["--batch-size", "x"])  # a bad argument answers before
    assert len(asked) == 2
