"""The persistent XLA compilation cache: a program compiled once (a ResNet-50 forward: seconds on a
CPU) is read back by later runs and processes."""

from __future__ import annotations

import sys
from pathlib import Path

import jax

from hpe_jax.core.paths import default_workdir


def enable_compilation_cache(directory=None) -> bool:
    """Persist compiled XLA programs (``<workdir>/jax_cache``): later cells and runs skip compiling.
    A folder that cannot be made is one ``note:`` line and no cache (the run goes on, compiling); False."""
    d = Path(directory) if directory else default_workdir() / "jax_cache"
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"note: {d}: no compilation cache ({e.strerror or e}); every run compiles", file=sys.stderr)
        return False
    jax.config.update("jax_compilation_cache_dir", str(d))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    return True
