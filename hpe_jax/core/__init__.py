"""The small pieces every layer shares: names and ranges (names), the pose convention, atomic files, locks, paths.
Imports nothing of hpe_jax."""
