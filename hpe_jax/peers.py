"""``python -m hpe_jax.peers``: other authors' models (ONNX) on the paper's protocols
(:mod:`hpe_jax.harness.peers`). The arguments are parsed (:func:`hpe_jax.cli.peers_parser`) before the tool
and JAX load, so ``--help`` answers at once."""

import sys

from hpe_jax import cli


def main(argv=None) -> int:
    return cli.run("peers", argv)


if __name__ == "__main__":
    sys.exit(main())
