"""Benchmarks: scripts that print figures (python -m benchmarks.<name>)."""

import hpe_jax  # noqa: F401  (its XLA:CPU default must precede any JAX backend, as in the library)
