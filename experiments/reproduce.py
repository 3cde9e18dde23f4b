"""``python -m experiments.reproduce`` (``hpe-reproduce``): the paper's rows from the official OcclusionHPE
release (:mod:`experiments.reproduction`). The arguments are parsed before the reproduction (JAX, TFDS)
loads, so ``--help`` and bad arguments answer at once."""

from __future__ import annotations

import argparse
import sys

from hpe_jax.core.host_memory import reexec_with_hugepages

REPRODUCE_DESCRIPTION = "The paper's rows from the official OcclusionHPE release, on a CPU: nothing is trained."


def reproduce_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m experiments.reproduce",
        description=REPRODUCE_DESCRIPTION,
        epilog="See docs/official_release.md for the folder layout and the whole sequence.",
    )
    p.add_argument("--models", required=True, help="folder of the official models (*.pkl / *.pth)")
    p.add_argument("--data", required=True, help="the manual root holding <builder>/ folders ($HPE_MANUAL_DIR)")
    p.add_argument("--workdir", default=None, help="imports, results.json and tables.md (default WORKDIR/reproduce)")
    p.add_argument("--data-dir", default=None, help="TFDS data dir the official sets are built into")
    p.add_argument("--peers", default="", help="comma-separated peer models evaluated too (e.g. fsanet,whenet)")
    p.add_argument("--peer-dir", default=None, help="peer model dir (default $HPE_PEER_DIR or ../shared/models)")
    p.add_argument("--label", action="append", metavar="FILE=LABEL", help="the paper row of a model file")
    p.add_argument(
        "--sets",
        default="",
        help="comma-separated builder/config names to evaluate (default: every "
        "official set found), e.g. aflw2000_3d/official_occluded",
    )
    p.add_argument("--batch-size", type=int, default=32)
    p.add_argument("--max-examples", type=int, default=None, help="cap per set (a quick look; not the paper's rows)")
    p.add_argument("--num-threads", type=int, default=0, help="input-pipeline threads (0: all CPUs)")
    p.add_argument("--no-progress", action="store_true", help="no dataset-build progress bars")
    return p


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    args = reproduce_parser().parse_args(argv)
    reexec_with_hugepages(argv)  # the forward passes are most of the time: huge pages speed them up
    from experiments import reproduction  # after parsing: it loads JAX and TFDS

    return reproduction.run_cli(args)


if __name__ == "__main__":
    sys.exit(main())
