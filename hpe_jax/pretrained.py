"""``python -m hpe_jax.pretrained``: import torchvision / Hopenet weights as a model export
(:mod:`hpe_jax.harness.pretrained`). The arguments are parsed (:func:`hpe_jax.cli.pretrained_parser`) before
the tool and JAX load, so ``--help`` answers at once."""

import sys

from hpe_jax import cli


def main(argv=None) -> int:
    return cli.run("pretrained", argv)


if __name__ == "__main__":
    sys.exit(main())
