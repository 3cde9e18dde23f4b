"""What several tools' command lines share (each tool's parser and ``main()`` are in ``hpe_jax/<tool>.py``):
help texts, the peer arguments, and the training commands' common run. Imports nothing heavy, so every
``--help`` answers before JAX loads."""

from __future__ import annotations

import argparse
import sys

from hpe_jax.harness.peer_spec import SHIPPED_DIR

NO_PROGRESS_HELP = "no progress bars (dataset builds included)"
MODEL_DIR_HELP = "peer model dir (default $HPE_PEER_DIR or ../shared/models)"


def shipped_peers() -> list[str]:
    return sorted(p.stem for p in SHIPPED_DIR.glob("*.toml"))


def add_peer_arguments(parser, default: str | None = "fsanet") -> None:
    """``--peer NAME_OR_FILE`` / ``--peer-spec FILE`` (mutually exclusive), for every command that runs a peer."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument(
        "--peer",
        metavar="NAME_OR_FILE",
        help=f"shipped peer ({', '.join(shipped_peers())}) or a peer spec file (.json / .toml)"
        + (f"; default {default}" if default else ""),
    )
    group.add_argument("--peer-spec", metavar="FILE", help="a peer spec file (.json / .toml) for your own ONNX model")
    parser.set_defaults(default_peer=default)


def add_occluder_argument(parser) -> None:
    """``--occluder-library``; the command resolves it (:func:`hpe_jax.data.occluder_source.resolve_library`)."""
    parser.add_argument(
        "--occluder-library",
        metavar="DIR|synthetic",
        help="what sets that paste occluders on real faces paste: a library (hpe-extract-occluders) or the "
        "synthetic one (default $HPE_OCCLUDER_LIBRARY, else synthetic)",
    )


def positive_int(text: str) -> int:
    """An argparse type: an integer >= 1 (a batch of 0 or -3 images is a typo)."""
    if not text.strip().lstrip("+-").isdigit():
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}")
    if int(text) < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {int(text)}")
    return int(text)


def error(message) -> int:
    """One ``error:`` line on stderr; the exit status 2."""
    print(f"error: {message}", file=sys.stderr)
    return 2


def run_config(args, start, clean=lambda cfg: None):
    """A training command's run (``hpe_jax.train``, ``hpe_jax.lsr``): the preset with ``--set``, its occluders,
    the official folders it reads (``clean(cfg)``: with the clean twins) and the workdir checked, then
    ``start(cfg)``. Returns ``(0, result)``, or ``(exit status, None)`` after one line on stderr."""
    from hpe_jax.builds.datasets import show_build_progress
    from hpe_jax.core.fsutil import check_writable_dir
    from hpe_jax.data import official
    from hpe_jax.training import config_args, configs, loaders
    from hpe_jax.training.train import NonFiniteLossError, Preempted

    show_build_progress(not args.no_progress)
    try:
        cfg = configs.get_config(args.preset, **config_args.parse_overrides(args.set)).check_occluders()
        official.check_present(loaders.sets_used(cfg, clean=clean(cfg)))
        check_writable_dir(args.workdir)
        return 0, start(cfg)
    except Preempted as e:
        print(f"preempted: {e}", file=sys.stderr)
        return e.exit_code, None
    except (ValueError, FileNotFoundError, PermissionError, NonFiniteLossError) as e:
        return error(e), None
