"""Alpha sweep (the paper's Tables 1-2): the regression weight of the multi-loss, no latent loss.

Each cell trains on the occluded training set (add the clean one with
``--set train_sets=<occluded>,<clean>``) and is evaluated on the occluded and the clean test sets. The
``paper`` preset trains on both, occluded and clean 300W-LP (Section 5.1: "synthetically occluded and
non-occluded images"); the beta sweep keeps occluded images only, as the official ``Train_Latent.py``.

    python -m experiments.alpha_sweep [--preset default|smoke|paper] [--dry-run] [--only alpha_2]
"""

import sys

from experiments.cli import main as sweep_main
from experiments.sweep import Cell, Sweep
from hpe_jax.configs import PRESETS

ALPHAS = (0.5, 1.0, 2.0, 5.0, 10.0)

SWEEP = Sweep(
    name="alpha_sweep",
    description="alpha in {0.5, 1, 2, 5, 10}, beta = 0, trained on the preset's train_sets (paper: occluded + clean)",
    param="alpha",
    cells=tuple(Cell(f"alpha_{a:g}", f"α = {a:g}", {"alpha": a, "beta": 0.0}) for a in ALPHAS),
    base_overrides={"paper": {"train_sets": (*PRESETS["paper"].train_sets, PRESETS["paper"].clean_train_set)}},
)


def main(argv=None) -> int:
    """``hpe-alpha-sweep`` / ``python -m experiments.alpha_sweep``."""
    return sweep_main(SWEEP, argv)


if __name__ == "__main__":
    sys.exit(main())
