"""The schema of a sweep: a :class:`Sweep` is a base preset plus named cells, each a set of overrides; a
:class:`PlannedCell` is one (cell, seed) with its config and directory. Plain data: a sweep module
(``experiments/*_sweep.py``) defines one with no heavy import, so its ``--help`` answers at once.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

from hpe_jax.training.configs import Config

STAGES = ("all", "shared", "cells", "finish")  # what one job of a sweep runs (--stages; experiments.launch)
KEEP_CHECKPOINTS = ("best", "all")  # what a finished stage keeps (--keep-checkpoints)


TEACHER = "teacher"


PRETRAINED = "pretrained"  # <workdir>/pretrained/<key>/: the shared pretraining stage (Config.pretrain_epochs)


@dataclasses.dataclass(frozen=True)
class Inferred:
    """A choice the paper does not state, and the source its value is inferred from; ``if_unset``: it
    holds only while the field is None (a value the user gives, e.g. the official Xi store, replaces it)."""

    source: str
    if_unset: bool = False


@dataclasses.dataclass(frozen=True)
class Cell:
    """One row of a sweep: ``overrides`` on the base config; ``student`` cells start from the teacher."""

    name: str
    label: str
    overrides: dict
    student: bool = False

    def config(self, base: Config, seed: int) -> Config:
        """The cell's config: ``base`` (preset + the sweep's and the user's overrides), then its own."""
        return base.replace(seed=seed, **self.overrides).validate()


@dataclasses.dataclass(frozen=True)
class Sweep:
    name: str
    description: str
    cells: tuple[Cell, ...]
    param: str  # the swept config field, for tables and curves ("alpha", "beta", ...)
    uses_teacher: bool = False
    teacher_row: bool = False  # show the teacher as a row of the table (the paper's "Hopenet")
    base_overrides: dict = dataclasses.field(default_factory=dict)  # per-preset tweaks of this sweep
    eval_sets: Callable[[Config], tuple[str, ...]] | None = None  # evaluation sets other than the preset's
    tables: tuple[str, ...] = ("pairs",)  # which table builders apply (see experiments.tables)
    coverage: bool = False  # measure each spoon level's face coverage (severity_levels.json) for the tables
    # preset -> {config field: Inferred}: the choices of this sweep the paper does not state (the dry-run
    # marks them "inferred"; docs/paper_protocol.md lists them).
    inferred: dict = dataclasses.field(default_factory=dict)

    def inferred_choices(self, preset: str, cfg: Config) -> list[tuple[str, object, str]]:
        """``(field, value, source)`` of every inferred choice that holds for ``cfg``."""
        return [
            (f, getattr(cfg, f), i.source)
            for f, i in self.inferred.get(preset, {}).items()
            if not (i.if_unset and getattr(cfg, f) is not None)
        ]

    def __post_init__(self):
        # A controlled experiment: the cells differ in the swept field only. Any other override must be
        # the same in every cell (e.g. the alpha sweep's beta = 0), so it is part of the shared treatment.
        for key in {k for c in self.cells for k in c.overrides} - {self.param}:
            values = {repr(c.overrides.get(key, "<unset>")) for c in self.cells}
            if len(values) > 1:
                raise ValueError(
                    f"sweep {self.name}: cells differ in {key!r} ({', '.join(sorted(values))}), "
                    f"not only in the swept {self.param!r}"
                )


@dataclasses.dataclass
class PlannedCell:
    cell: Cell
    seed: int
    config: Config  # resolved, except the teacher paths filled in at run time
    directory: Path


def sweep_root(sweep: Sweep, workdir) -> Path:
    return Path(workdir) / sweep.name


def seed_dir(root: Path, cell: str, seed: int) -> Path:
    """Every seed of a cell has its own directory, so running one seed never touches another."""
    return root / cell / f"seed_{seed}"
