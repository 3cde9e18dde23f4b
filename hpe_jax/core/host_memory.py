"""Transparent huge pages for glibc's malloc in the commands that run a model (:func:`reexec_with_hugepages`).

Why: XLA:CPU takes a program's temporaries from malloc, which maps large blocks afresh on every call,
so each ResNet-50 / 224 px forward pass of 16 images faulted ~44,000 4 KiB pages in (~170 MB). With
glibc's ``glibc.malloc.hugetlb=1`` tunable (glibc >= 2.35) malloc asks the kernel for transparent huge
pages: ~600 faults a batch, and the forward passes run faster (``docs/performance.md``, "Huge pages").
glibc reads ``GLIBC_TUNABLES`` only when a process starts, so the command re-executes itself once,
before loading anything heavy, with the tunable added: the same process id, arguments and streams.

Left alone: ``HPE_HUGEPAGES=0``; ``GLIBC_TUNABLES`` already naming the tunable (the user's choice, and
the re-executed process); not glibc >= 2.35; transparent huge pages set to ``never``; and arguments
that are not this process's own command line (a command called in-process, by a test or a notebook).
"""

from __future__ import annotations

import os
import sys

TUNABLE = "glibc.malloc.hugetlb"
SETTING = f"{TUNABLE}=1"
THP_ENABLED = "/sys/kernel/mm/transparent_hugepage/enabled"


def glibc_version() -> tuple[int, int] | None:
    """``(major, minor)`` of the C library this process runs on, None if it is not glibc."""
    try:
        name, version = os.confstr("CS_GNU_LIBC_VERSION").split()
        major, minor = version.split(".")[:2]
        return (int(major), int(minor)) if name == "glibc" else None
    except (AttributeError, OSError, ValueError):
        return None


def huge_pages_possible(path: str = THP_ENABLED) -> bool:
    """The kernel offers transparent huge pages to a process that asks (``always`` or ``madvise``)."""
    try:
        with open(path) as f:
            return "[never]" not in f.read()
    except OSError:
        return False


def with_setting(tunables: str) -> str:
    """``GLIBC_TUNABLES`` with :data:`SETTING` appended (its entries are colon-separated)."""
    return ":".join(t for t in (tunables, SETTING) if t)


def should_reexec(argv, environ=os.environ) -> bool:
    """Whether :func:`reexec_with_hugepages` re-executes for a command parsing ``argv``."""
    return (
        environ.get("HPE_HUGEPAGES", "1") != "0"
        and TUNABLE not in environ.get("GLIBC_TUNABLES", "")
        and bool(sys.executable)
        and bool(argv)
        and list(argv) == sys.argv[1:]
        and list(sys.orig_argv[len(sys.orig_argv) - len(argv) :]) == list(argv)
        and (glibc_version() or (0, 0)) >= (2, 35)
        and huge_pages_possible()
    )


def reexec_with_hugepages(argv) -> None:
    """Re-execute this process with :data:`SETTING` in ``GLIBC_TUNABLES`` when :func:`should_reexec`;
    otherwise return. Call it after the arguments are parsed (``--help`` and errors answer at once) and
    before JAX loads."""
    if not should_reexec(argv):
        return
    env = {**os.environ, "GLIBC_TUNABLES": with_setting(os.environ.get("GLIBC_TUNABLES", ""))}
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, sys.orig_argv, env)
