"""Where a dataset's pasted occluders come from, said out loud.

Occluded configs of the real builders paste occluders from the library a command names (one cut from
RGB-D recordings by ``hpe-extract-occluders``), else the synthetic default library. The official
pre-cropped sets (``official_*``) and the synthetic world's own sets paste nothing here.

The library is resolved once, where the user names it: a command's ``--set occluder_library=...`` or
``--occluder-library``, else ``$HPE_OCCLUDER_LIBRARY`` (:func:`resolve_library`, the one reader of the
variable; no code sets it). The resolved value (an absolute dir, ``"synthetic"``, or None: nothing named)
travels down as an argument: a config's ``occluder_library`` field, ``open_source(occluder_library=...)``, the
builder's constructor. Called from Python, the library functions read no variable. The paper presets never
paste synthetic occluders on real faces unless asked to (:func:`check_paper_occluders`).
"""

from __future__ import annotations

import os
from pathlib import Path

from hpe_jax.data.refs import SYNTHETIC_BUILDERS, DatasetRef

OCCLUDER_LIBRARY_ENV = "HPE_OCCLUDER_LIBRARY"
SYNTHETIC = "synthetic"  # the embedded default library, by choice


def pastes_on_real_faces(spec: str | DatasetRef) -> bool:
    """Whether ``spec`` (``builder/config:split``) is a real dataset whose images get occluders pasted
    at build time (not an official pre-occluded folder, not the synthetic world)."""
    ref = spec if isinstance(spec, DatasetRef) else DatasetRef.parse(spec)
    config = ref.config or ""
    return (
        ref.builder not in SYNTHETIC_BUILDERS
        and not config.startswith("official")
        and ("occluded" in config or "spoon_level" in config)
    )


def resolve_library(given: str | None) -> str | None:
    """The library a command pastes from: ``given`` (a dir, or ``"synthetic"``), else
    ``$HPE_OCCLUDER_LIBRARY``, else None (nothing named: the synthetic default, unasked). A dir comes back
    absolute, so a run that changes directory pastes from the same one."""
    choice = given or os.environ.get(OCCLUDER_LIBRARY_ENV) or None
    return choice if choice in (None, SYNTHETIC) else str(Path(choice).absolute())


def describe(spec: str, occluder_library: str | None) -> str:
    """The occluder source of ``spec`` in words, for a plan."""
    ref = DatasetRef.parse(spec)
    if ref.builder in SYNTHETIC_BUILDERS:
        return (
            "the synthetic world's own occluders"
            if "occluded" in (ref.config or "") or "spoon" in (ref.config or "")
            else "no occluders"
        )
    if (ref.config or "").startswith("official"):
        return "the official release's images as they are"
    if not pastes_on_real_faces(spec):
        return "no occluders"
    if occluder_library in (None, SYNTHETIC):
        return "the synthetic default library" + ("" if occluder_library else " (unasked)")
    return f"the occluder library {occluder_library}"


def check_paper_occluders(preset: str, sets, occluder_library: str | None, *, strict: bool) -> None:
    """A ``strict`` preset (the paper's) pastes occluders on real faces only from a library the user
    named (``occluder_library``, resolved by :func:`resolve_library`): a dir or ``"synthetic"``."""
    choice = occluder_library
    if choice not in (None, SYNTHETIC) and not (Path(choice) / "manifest.json").is_file():
        what = "no manifest.json: not an occluder library" if Path(choice).is_dir() else "no such directory"
        raise ValueError(
            f"invalid config: occluder_library={choice}: {what} (cut one with hpe-extract-occluders, or 'synthetic')"
        )
    pasted = [s for s in sets if pastes_on_real_faces(s)]
    if strict and pasted and choice is None:
        raise ValueError(
            f"invalid config: the {preset} preset pastes occluders on real faces ({', '.join(pasted)}) but no occluder "
            "library is named: set occluder_library=DIR (cut from real RGB-D recordings by hpe-extract-occluders), or "
            "occluder_library=synthetic to paste the synthetic default library, or use the official occluded sets "
            "(e.g. aflw2000_3d/official_occluded:test)"
        )


def library_dir(occluder_library: str | None) -> str | None:
    """The library dir a build pastes from (absolute), or None for the synthetic default library."""
    return None if occluder_library in (None, SYNTHETIC) else str(Path(occluder_library).absolute())


def library_identity(library: str | None) -> dict:
    """What a build pastes from (a library dir, or None: the synthetic default), for a built dataset's
    source record: a change rebuilds."""
    if not library:
        return {"occluder_library": SYNTHETIC}
    manifest = Path(library) / "manifest.json"
    stat = manifest.stat() if manifest.is_file() else None
    return {
        "occluder_library": str(Path(library).absolute()),
        "occluder_manifest": [stat.st_size, int(stat.st_mtime)] if stat else None,
    }
