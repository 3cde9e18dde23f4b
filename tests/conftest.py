"""Shared fixtures: the read-only ../shared folder (skip cleanly when absent)."""

from __future__ import annotations

import os
import shutil

# Keep XLA:CPU tests single-process friendly on small CI machines.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

import pytest

from hpe_jax.core.paths import shared_dir


@pytest.fixture(scope="module")
def module_tmp(request, tmp_path_factory):
    """A directory for one test module's shared fixtures (sweeps, exports), removed when the module
    ends unless one of its tests failed. The suite writes ~7 GB in all (each finished cell keeps a
    142 MB ResNet-18 train state); removing it module by module, with pyproject's
    ``tmp_path_retention_policy = "failed"`` for per-test directories, keeps the peak to ~3 GB, and
    CI's disk has been seen nearly full."""
    path = tmp_path_factory.mktemp(request.module.__name__.rsplit(".", 1)[-1])
    failed_before = request.session.testsfailed
    yield path
    if request.session.testsfailed == failed_before:
        shutil.rmtree(path, ignore_errors=True)


@pytest.fixture
def tmpfs(tmp_path):
    """``mount(size_mb) -> Path``: a real small file system (tmpfs), to fill up; skipped where the test
    cannot mount one (not root). Unmounted at the end of the test."""
    import subprocess

    mounted = []

    def mount(size_mb: int):
        mnt = tmp_path / f"tmpfs{len(mounted)}"
        mnt.mkdir()
        r = subprocess.run(
            ["mount", "-t", "tmpfs", "-o", f"size={size_mb}m", "tmpfs", str(mnt)], capture_output=True, text=True
        )
        if r.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or r.returncode})")
        mounted.append(mnt)
        return mnt

    yield mount
    for mnt in mounted:
        subprocess.run(["umount", str(mnt)], check=False)


@pytest.fixture(scope="session")
def jax_cache_dir(tmp_path_factory):
    """The persistent XLA cache for tests that turn it on: jax keeps the directory for the rest of the
    process, so it must outlive the test (or module) whose directory is removed."""
    return tmp_path_factory.mktemp("jax_cache")


def _shared_folder(shared, rel: str):
    """``shared/rel``, or the test skipped when that folder is absent."""
    d = shared / rel
    if not d.is_dir():
        pytest.skip(f"{d} is absent")
    return d


@pytest.fixture(scope="session")
def shared():
    d = shared_dir()
    if d is None:
        pytest.skip("../shared (or $HPE_SHARED_DIR) is absent: real-data checks are skipped in a fresh clone")
    return d


@pytest.fixture(scope="session")
def aflw_sample(shared):
    return _shared_folder(shared, "data/aflw2000_sample")


@pytest.fixture(scope="session")
def w300lp_sample(shared):
    return _shared_folder(shared, "data/300wlp_sample")


@pytest.fixture(scope="session")
def fsanet_dir(shared):
    return _shared_folder(shared, "models/fsanet")


@pytest.fixture(scope="session")
def whenet_dir(shared):
    return _shared_folder(shared, "models/whenet")


@pytest.fixture(scope="session")
def lightweight_dir(shared):
    return _shared_folder(shared, "models/lightweight")


@pytest.fixture(scope="session")
def tddfa_dir(shared):
    return _shared_folder(shared, "models/tddfa_v2_mb05")
