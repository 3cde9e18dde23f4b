"""hpe_jax: occlusion-robust head-pose estimation (latent space regression) in JAX/Flax."""

from hpe_jax.nn import xla_cpu as _xla_cpu

_xla_cpu.apply_defaults()  # before any JAX backend starts: XLA reads XLA_FLAGS once
