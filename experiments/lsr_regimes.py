"""When does latent regression help? The gap ``combined(beta = 0) - combined(beta = 0.999)`` at plateau,
over the student's share of the occluded training data, the share of the face covered and the teacher.

Each regime is a beta sweep of two cells that differ in beta alone (``Sweep`` refuses anything else),
run by the same runner and cache as the other sweeps, in ``<workdir>/lsr_regimes/<regime>/``. Every
student trains until the stopping rule ends it (``plateau_checks``: its error on 300 held-out training
images improved by under 1% over the last two checks), with a constant lr, one check per ~2700 images
seen, whatever its data share. The report (``lsr_regimes.{md,csv,json,png}``) gives each gap with its
95% interval, paired by seed.

    python -m experiments.lsr_regimes [--seeds 3] [--only f5_c58_t4] [--dry-run]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from experiments.beta_sweep import beta_cell
from experiments.sweep import Sweep

NAME = "lsr_regimes"
HOLDOUT = {"default": 300, "smoke": 32}  # the last ids of the training set: the stopping rule's validation set
FRACTIONS = (1.0, 0.25, 0.05)  # the student's share of the trainable (not held-out) occluded images
# Mean % of the face the occluders cover (docs/results.md) -> the synthetic config.
COVERS = {30: "occluded", 58: "occluded_heavy"}
# The teacher: the shared pretraining stage on clean faces, at its default 4 epochs or 16 (a better one).
TEACHERS = {"t4": 4, "t16": 16}
STOP_CHECKS = 2  # the stopping rule: stop once the last 2 checks improved the validation error by < 1%
STOP_TOL = 0.01
MAX_CHECKS = 6  # the cap: a cell that has not plateaued after 6 checks stops there (the table says so)
BETAS = (0.0, 0.999)


@dataclasses.dataclass(frozen=True)
class Regime:
    fraction: float
    cover: int
    teacher: str

    @property
    def name(self) -> str:
        return f"f{round(100 * self.fraction)}_c{self.cover}_{self.teacher}"

    def overrides(self, preset: str) -> dict:
        """The regime's config: its data, occluders, teacher and schedule (every cell of it shares them)."""
        suffix = "_smoke" if preset == "smoke" else ""
        occluded = f"synthetic_heads/{COVERS[self.cover]}{suffix}"
        sizes = {"default": 3000, "smoke": 256}[preset]
        trainable = sizes - HOLDOUT[preset]
        # One check per `trainable` images seen, so the rule sees the same number of steps per check at
        # every data share (1 epoch of all the data, 4 of a quarter, 20 of a twentieth).
        every = round(1 / self.fraction)
        return {
            "train_sets": (f"{occluded}:train",),
            "eval_sets": (f"{occluded}:test", f"synthetic_heads/clean{suffix}:test"),
            "pretrain_epochs": TEACHERS[self.teacher],
            "train_holdout": HOLDOUT[preset],
            "student_train_examples": None if self.fraction == 1 else round(self.fraction * trainable),
            "student_lr_schedule": "constant",
            "plateau_checks": STOP_CHECKS,
            "plateau_tol": STOP_TOL,
            "eval_every_epochs": every,
            "student_epochs": MAX_CHECKS * every,
        }

    def sweep(self) -> Sweep:
        return Sweep(
            name=self.name,
            description=f"beta 0 vs 0.999: {100 * self.fraction:g}% of the occluded data, {self.cover}% cover, "
            f"teacher {self.teacher}",
            param="beta",
            cells=tuple(beta_cell(b) for b in BETAS),
            uses_teacher=True,
            teacher_row=True,
            base_overrides={p: self.overrides(p) for p in HOLDOUT},
        )


# The map, sized to ~1.5 h of the 2-core machine: every data share at the default world's 58% cover with
# both teachers, and at 30% cover with today's (left out: the better teacher at 30%, and a heavier cover).
REGIMES = (
    *(Regime(f, 58, "t4") for f in FRACTIONS),
    *(Regime(f, 58, "t16") for f in FRACTIONS),
    *(Regime(f, 30, "t4") for f in FRACTIONS),
)
PRESETS = tuple(HOLDOUT)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"python -m experiments.{NAME}", description=__doc__.split("\n\n")[0])
    p.add_argument("--preset", default="default", choices=PRESETS, help="the synthetic world (smoke: tests)")
    p.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides for every regime")
    p.add_argument("--workdir", default=None, help=f"results root; the map goes to <workdir>/{NAME}/")
    p.add_argument("--only", nargs="*", default=None, metavar="REGIME", help=f"run only these ({REGIMES[0].name}, ...)")
    p.add_argument("--seed", type=int, default=0, help="the first seed")
    p.add_argument("--seeds", type=int, default=3, help="seeds per cell (default 3; the gaps are paired by seed)")
    p.add_argument("--dry-run", action="store_true", help="print every regime's plan and exit")
    p.add_argument("--rerun", nargs="*", default=[], metavar="CELL", help="replace these finished cells")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def main(argv=None) -> int:
    """``hpe-lsr-regimes`` / ``python -m experiments.lsr_regimes``: parsed first, so ``--help`` answers before
    JAX loads."""
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    from experiments import lsr_regimes_report  # after parsing: it loads JAX

    return lsr_regimes_report.run_cli(args)


if __name__ == "__main__":
    sys.exit(main())
