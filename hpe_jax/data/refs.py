"""Dataset names: ``<builder>/<config>:<split>`` (e.g. ``synthetic_heads/occluded_smoke:test``).

:class:`DatasetRef` is the one type for such names: it parses them and knows the naming scheme of the
evaluation sets (``occluded<suffix>``, ``clean<suffix>``, ``spoon_level_<k><suffix>``, and the official
family's ``official``, ``official_occluded``, ``official_spoon_level_<k>``), so no caller edits the
strings. Plain data, importable without TFDS (sweep definitions use it).
"""

from __future__ import annotations

import dataclasses
import re

from hpe_jax.data.crop_spec import OFFICIAL_FAMILY
from hpe_jax.data.errors import DataError

SYNTHETIC_BUILDERS = ("synthetic_heads",)  # the embedded world: built on first use, its occluders its own
KINDS = ("occluded", "clean")  # config prefixes of the twin sets; spoon_level_<k> is the third kind
# Occluded configs that differ in how the occluder is placed or sized, not in the faces: their clean twin
# is ``clean<suffix>`` too (``occluded_recorded`` -> ``clean``).
OCCLUDED_PLACEMENTS = ("occluded_recorded", "occluded_heavy", "occluded")
SEVERITY_LEVELS = tuple(range(1, 7))  # the paper's six spoon sizes
_SPOON = re.compile(r"spoon_level_(\d+)")
# Config families named ``<family>`` (clean), ``<family>_occluded`` and ``<family>_spoon_level_<k>``: the
# official pre-cropped sets of OcclusionHPE (hpe_jax.data.official), their twins paired by id.
FAMILIES = (OFFICIAL_FAMILY,)


@dataclasses.dataclass(frozen=True)
class DatasetRef:
    builder: str
    config: str
    split: str

    @classmethod
    def parse(cls, spec: str) -> DatasetRef:
        try:
            name, split = spec.split(":") if ":" in spec else (spec, "test")
            builder, config = name.split("/")
        except ValueError:
            raise DataError(
                f"dataset spec {spec!r} must look like 'builder/config:split', e.g. 'synthetic_heads/clean:test'"
            ) from None
        return cls(builder, config, split)

    @classmethod
    def try_parse(cls, name: str) -> DatasetRef | None:
        """The ref of a full ``builder/config:split`` name, or None for a name of another shape (result
        tables pass such names through as they are)."""
        if ":" not in name:
            return None
        try:
            return cls.parse(name)
        except DataError:
            return None

    @property
    def tfds_name(self) -> str:
        return f"{self.builder}/{self.config}"

    def __str__(self):
        return f"{self.builder}/{self.config}:{self.split}"

    # -- the evaluation sets' naming scheme --------------------------------------------------------
    @property
    def family(self) -> str:
        """The config's family (``"official"`` for ``official``, ``official_occluded``, ...), else ``""``."""
        return next((f for f in FAMILIES if self.config == f or self.config.startswith(f + "_")), "")

    def _kind_prefix(self) -> tuple[str, int | None, str]:
        """``(kind, spoon level or None, the config's prefix of that kind)``."""
        if self.family:  # exactly <family>, <family>_occluded, <family>_spoon_level_<k>: no suffix
            rest = self.config[len(self.family) + 1 :]
            m = _SPOON.fullmatch(rest)
            if m:
                return "spoon", int(m.group(1)), self.config
            kind = {"": "clean", "occluded": "occluded"}.get(rest, "other")
            return kind, None, self.config if kind != "other" else ""
        m = _SPOON.match(self.config)
        if m:
            return "spoon", int(m.group(1)), m.group(0)
        for prefix in OCCLUDED_PLACEMENTS:
            if self.config.startswith(prefix):
                return "occluded", None, prefix
        if self.config.startswith("clean"):
            return "clean", None, "clean"
        return "other", None, ""

    @property
    def kind(self) -> str:
        """``"occluded" | "clean" | "spoon" | "other"``, from the config's prefix."""
        return self._kind_prefix()[0]

    @property
    def level(self) -> int | None:
        """The spoon level of a ``spoon_level_<k>`` set, else None."""
        return self._kind_prefix()[1]

    @property
    def suffix(self) -> str:
        """What follows the kind in the config (``"_smoke"`` of ``occluded_smoke``); the whole config for
        an ``other`` set."""
        return self.config[len(self._kind_prefix()[2]) :]

    def with_config(self, config: str) -> DatasetRef:
        return dataclasses.replace(self, config=config)

    def clean_twin(self) -> DatasetRef:
        """The same faces without the occluder: ``occluded<s>`` / ``spoon_level_<k><s>`` -> ``clean<s>``
        (``official_occluded`` -> ``official``)."""
        if self.kind == "other":
            raise DataError(f"{self}: not an occluded, clean or spoon-level set, so it has no clean twin")
        return self.with_config(self.family or f"clean{self.suffix}")

    def severity_level(self, k: int) -> DatasetRef:
        """The spoon-level-``k`` twin: ``<kind><s>`` -> ``spoon_level_<k><s>`` (``official*`` ->
        ``official_spoon_level_<k>``)."""
        if self.kind == "other":
            raise DataError(f"{self}: not an occluded, clean or spoon-level set, so it has no spoon-level twins")
        if self.family:
            return self.with_config(f"{self.family}_spoon_level_{int(k)}")
        return self.with_config(f"spoon_level_{int(k)}{self.suffix}")

    def severity_levels(self) -> tuple[DatasetRef, ...]:
        """The spoon-level twins of every level (1..6)."""
        return tuple(self.severity_level(k) for k in SEVERITY_LEVELS)

    @property
    def display_name(self) -> str:
        """The dataset as a table labels it: the builder, with the split unless it is ``test``."""
        return self.builder if self.split == "test" else f"{self.builder}:{self.split}"


def as_ref(spec: str | DatasetRef) -> DatasetRef:
    return DatasetRef.parse(spec) if isinstance(spec, str) else spec
