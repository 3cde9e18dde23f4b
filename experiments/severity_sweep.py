"""Occlusion-severity sweep (the paper's Table 6 and Fig. 7): teacher vs the LSR student on the spoon
occluder at six increasing sizes, reported with the mean % of face pixels covered per level, plus a
plot of average MAE per level (``tables/severity_<dataset>.png``).

    python -m experiments.severity_sweep [--preset default|smoke|paper] [--set beta=0.99]
"""

import sys

from experiments.grid import Cell, Sweep
from experiments.grid import main as grid_main
from experiments.tables import set_parts


def spoon_sets(cfg):
    """spoon_level_1..6 (and the clean set) of every dataset the preset evaluates on."""
    out = []
    for spec in cfg.eval_sets:
        builder, config, split = set_parts(spec)
        if config.startswith("clean"):
            suffix = config[len("clean"):]
            out += [f"{builder}/spoon_level_{k}{suffix}:{split}" for k in range(1, 7)]
    return tuple(out)


SWEEP = Sweep(
    name="severity_sweep",
    description="teacher vs the best LSR student (beta = 0.999) on spoon occlusion levels 1-6",
    param="beta",
    cells=(Cell("lsr_beta_0.999", "LSR (β = 0.999)", {"beta": 0.999}, student=True),),
    uses_teacher=True,
    teacher_row=True,
    eval_sets=spoon_sets,
    tables=("severity",),
)


def main(argv=None) -> int:
    """``hpe-severity-sweep`` / ``python -m experiments.severity_sweep``."""
    return grid_main(SWEEP, argv)


if __name__ == "__main__":
    sys.exit(main())
