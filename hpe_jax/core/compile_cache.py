"""The persistent XLA compilation cache: a program compiled once (a ResNet-50 forward: seconds on a
CPU) is read back by later runs and processes."""

from __future__ import annotations

from pathlib import Path

import jax

from hpe_jax.core.paths import default_workdir


def enable_compilation_cache(directory=None) -> None:
    """Persist compiled XLA programs (``<workdir>/jax_cache``): later cells and runs skip compiling."""
    d = Path(directory) if directory else default_workdir() / "jax_cache"
    d.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
