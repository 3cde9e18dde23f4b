"""The XLA:CPU setting hpe_jax makes at import, before any JAX backend starts.

jaxlib 0.10.2 runs convolutions on XLA:CPU through YNNPACK fusions by default. On the large maps of a
224 px ResNet-50 they are several times slower than XLA's older Eigen convolutions (measured on the
2-core AMD EPYC, load 0.9-1.5, batch 32, 3x3 conv on 56 px x 64 ch: forward 114 vs 69 ms, input gradient 102 vs
61, weight gradient 484 vs 70), while YNNPACK's matmuls stay as fast as PyTorch's. So hpe_jax turns
YNNPACK off for convolutions only (``EIGEN_CONV_FLAG``), through ``XLA_FLAGS``, which XLA reads when
its first backend starts.

Left alone when ``XLA_FLAGS`` already says anything about YNN fusions (the user's choice), when
``HPE_XLA_DEFAULTS=0``, on a jaxlib other than 0.10.2 or a newer 0.10.x (an unknown flag aborts XLA),
or when a JAX backend already started before hpe_jax was imported (too late to take effect).
:func:`eigen_convolutions` tells :func:`hpe_jax.model.hybrid_path` which of the two it is tuning for.
"""

from __future__ import annotations

import os
import re
import sys
from importlib import metadata

EIGEN_CONV_FLAG = "--xla_cpu_experimental_ynn_fusion_type=-individual_convolution"
_YNN_OPTION = "xla_cpu_experimental_ynn_fusion_type"


def _jaxlib_has_flag() -> bool:
    """jaxlib 0.10.2 (where :data:`EIGEN_CONV_FLAG` was measured) or a later 0.10.x."""
    try:
        version = metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        return False
    match = re.match(r"0\.10\.(\d+)", version)
    return bool(match) and int(match.group(1)) >= 2


def _backend_started() -> bool:
    """A JAX backend already exists (jax computed before hpe_jax was imported): XLA_FLAGS is read."""
    bridge = sys.modules.get("jax._src.xla_bridge")
    return bool(getattr(bridge, "_backends", None))


def apply_defaults(environ=os.environ) -> bool:
    """Add :data:`EIGEN_CONV_FLAG` to ``environ["XLA_FLAGS"]`` unless the user decided; True if added."""
    flags = environ.get("XLA_FLAGS", "")
    if (environ.get("HPE_XLA_DEFAULTS", "1") == "0" or _YNN_OPTION in flags or not _jaxlib_has_flag()
            or _backend_started()):
        return False
    environ["XLA_FLAGS"] = f"{flags} {EIGEN_CONV_FLAG}".strip()
    return True


def eigen_convolutions(environ=os.environ) -> bool:
    """Whether XLA:CPU convolutions run on Eigen (:data:`EIGEN_CONV_FLAG` in effect), not YNNPACK."""
    return EIGEN_CONV_FLAG in environ.get("XLA_FLAGS", "").split()
