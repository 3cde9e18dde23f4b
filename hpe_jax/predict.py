"""``python -m hpe_jax.predict``: head poses of the faces in photos and videos (:mod:`hpe_jax.tools.predict`).
The arguments are parsed (:func:`hpe_jax.cli.predict_parser`) before the tool and JAX load, so ``--help``
answers at once."""

import sys

from hpe_jax import cli


def main(argv=None) -> int:
    return cli.run("predict", argv)


if __name__ == "__main__":
    sys.exit(main())
