"""``python -m hpe_jax.export_onnx``: a model export as an ONNX file (and its peer spec)
(:mod:`hpe_jax.harness.export_onnx`). The arguments are parsed (:func:`hpe_jax.cli.export_onnx_parser`) before
the tool and JAX load, so ``--help`` answers at once."""

import sys

from hpe_jax import cli


def main(argv=None) -> int:
    return cli.run("export_onnx", argv)


if __name__ == "__main__":
    sys.exit(main())
