"""``python -m hpe_jax.lsr``: teacher -> teacher store -> LSR student (:mod:`hpe_jax.training.lsr`). The
arguments are parsed (:func:`hpe_jax.cli.lsr_parser`) before the tool and JAX load, so ``--help`` answers at
once."""

import sys

from hpe_jax import cli


def main(argv=None) -> int:
    return cli.run("lsr", argv)


if __name__ == "__main__":
    sys.exit(main())
