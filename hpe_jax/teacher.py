"""``python -m hpe_jax.teacher``: the teacher-latent store (build, import-official, info)
(:mod:`hpe_jax.training.teacher`). The arguments are parsed (:func:`hpe_jax.cli.teacher_parser`) before the
tool and JAX load, so ``--help`` answers at once."""

import sys

from hpe_jax import cli


def main(argv=None) -> int:
    return cli.run("teacher", argv)


if __name__ == "__main__":
    sys.exit(main())
