"""A config on the command line: ``--preset`` and ``--set KEY=VALUE`` (values typed by the fields'
annotations, a bad one an error naming the field) and the fields' docs in ``--help``."""

from __future__ import annotations

import argparse
import dataclasses
import functools
import typing
from typing import Any

from hpe_jax.data.occluder_source import resolve_library
from hpe_jax.training.config_checks import unknown_field_error
from hpe_jax.training.configs import PRESETS, Config


def parse_overrides(pairs: list[str]) -> dict[str, Any]:
    """``["alpha=2", "train_sets=a/b:train,c/d:train"]`` -> overrides typed by the fields' annotations.

    A bad value raises ``ValueError`` naming the field: ``epochs: expected an integer, got 'abc'``.
    ``occluder_library`` is resolved here, where the user names it: the given one, else
    ``$HPE_OCCLUDER_LIBRARY`` (:func:`~hpe_jax.data.occluder_source.resolve_library`).
    """
    hints = field_types()
    out: dict[str, Any] = {}
    for p in pairs:
        if "=" not in p:
            raise ValueError(f"override {p!r} must be key=value")
        k, v = p.split("=", 1)
        if k not in hints:
            raise unknown_field_error(k, hints)
        out[k] = _coerce(v, hints[k], k)
    library = resolve_library(out.get("occluder_library"))
    return out | ({"occluder_library": library} if library else {})


@functools.lru_cache(maxsize=1)
def field_types() -> dict[str, Any]:
    """Config field name -> its resolved annotation (``int | None``, ``tuple[str, ...]``, ...)."""
    return typing.get_type_hints(Config)


_TYPE_WORDS = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}


_BOOLS = {"1": True, "true": True, "yes": True, "0": False, "false": False, "no": False}


def _coerce(v: str, tp, key: str):
    """The text ``v`` as a value of annotation ``tp``; ``ValueError`` naming ``key`` if it is not one."""
    args = typing.get_args(tp)
    if type(None) in args:  # Optional[X]
        if v.lower() in ("none", "null"):
            return None
        (tp,) = [a for a in args if a is not type(None)]
        args = typing.get_args(tp)
    if typing.get_origin(tp) is tuple:
        parts = [x for x in v.split(",") if x]
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(x, args[0], key) for x in parts)
        if len(parts) != len(args):
            raise ValueError(f"{key}: expected {len(args)} comma-separated values, got {v!r}")
        return tuple(_coerce(x, a, key) for x, a in zip(parts, args))
    try:
        if tp is bool:
            return _BOOLS[v.lower()]
        return tp(v)
    except (KeyError, ValueError):
        raise ValueError(f"{key}: expected {_TYPE_WORDS.get(tp, tp)}, got {v!r}") from None


def _type_name(tp) -> str:
    return getattr(tp, "__name__", None) if isinstance(tp, type) else str(tp).replace("typing.", "")


def field_docs() -> dict[str, str]:
    """Config field name -> its one-line doc (the field's metadata)."""
    return {f.name: f.metadata.get("doc", "") for f in dataclasses.fields(Config)}


def config_help() -> str:
    """The config fields with their types, defaults, docs and, where it differs, the ``default`` preset's
    value (for ``--help``)."""
    hints, docs, field_default, preset = field_types(), field_docs(), Config(), PRESETS["default"]
    lines = ["config fields (--set KEY=VALUE; tuples comma-separated; none for an optional field):"]
    for f in dataclasses.fields(Config):
        v, p = getattr(field_default, f.name), getattr(preset, f.name)
        in_preset = f" (default preset: {p!r})" if p != v else ""
        lines.append(f"  {f.name} ({_type_name(hints[f.name])}, default {v!r}): {docs.get(f.name, '')}{in_preset}")
    return "\n".join(lines)


def add_config_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """``--preset`` (choices from PRESETS) and ``--set KEY=VALUE``, and the fields' docs in ``--help``."""
    p.add_argument("--preset", default="default", choices=sorted(PRESETS), help="config preset (default: default)")
    p.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="config overrides, e.g. alpha=2 epochs=5 (fields listed below)",
    )
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.epilog = "\n\n".join(x for x in (p.epilog, config_help()) if x)
    return p
