"""Beta sweep (the paper's Tables 3-4): weight of the latent-space regression loss.

Stage 1 trains the teacher on clean data (its row is the paper's "Hopenet" baseline), stage 2 builds
the teacher-latent store, and every cell is a student initialised from the teacher and trained on the
occluded images with ``(1 - beta) * pose + beta * latent`` (alpha fixed, 2 by default:
``--set alpha=1`` changes it). ``--peers fsanet`` adds a row per peer model on the same sets.

    python -m experiments.beta_sweep [--preset default|smoke|paper] [--dry-run] [--only beta_0.999]
"""

import sys

from experiments.cli import main as sweep_main
from experiments.sweep import Cell, Sweep

BETAS = (0.0, 0.5, 0.99, 0.999, 1.0)
# The paper's students train as the official Train_Latent.py: Resize(240) + RandomCrop(224), no flip, no
# blur (the paper preset's alpha cells keep Hopenet's flips and blur, as train_hopenet.py).
PAPER_STUDENTS = {"flip_prob": 0.0, "blur_prob": 0.0}


def beta_cell(beta: float, name: str | None = None, label: str | None = None) -> Cell:
    """The student cell of ``beta``: the base config with only ``beta`` set (every student of a sweep
    trains on the same images, crops and budget; ``student_epochs`` is the sweep's one budget)."""
    return Cell(name or f"beta_{beta:g}", label or f"β = {beta:g}", {"beta": beta}, student=True)


SWEEP = Sweep(
    name="beta_sweep",
    description="beta in {0, 0.5, 0.99, 0.999, 1}: students from a clean-trained teacher, on occluded images",
    param="beta",
    cells=tuple(beta_cell(b) for b in BETAS),
    uses_teacher=True,
    teacher_row=True,
    base_overrides={"paper": PAPER_STUDENTS},
)


def main(argv=None) -> int:
    """``hpe-beta-sweep`` / ``python -m experiments.beta_sweep``."""
    return sweep_main(SWEEP, argv)


if __name__ == "__main__":
    sys.exit(main())
