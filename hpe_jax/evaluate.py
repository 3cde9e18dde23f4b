"""``python -m hpe_jax.evaluate``: MAE of a model export on datasets (:mod:`hpe_jax.evaluation.evaluate`). The
arguments are parsed (:func:`hpe_jax.cli.evaluate_parser`) before the tool and JAX load, so ``--help`` answers
at once."""

import sys

from hpe_jax import cli


def main(argv=None) -> int:
    return cli.run("evaluate", argv)


if __name__ == "__main__":
    sys.exit(main())
