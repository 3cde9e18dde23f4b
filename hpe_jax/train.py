"""``python -m hpe_jax.train``: one training run of a config (:mod:`hpe_jax.training.train`). The arguments are
parsed (:func:`hpe_jax.cli.train_parser`) before the tool and JAX load, so ``--help`` answers at once."""

import sys

from hpe_jax import cli


def main(argv=None) -> int:
    return cli.run("train", argv)


if __name__ == "__main__":
    sys.exit(main())
