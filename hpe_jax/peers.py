"""``python -m hpe_jax.peers`` / ``hpe-peers``: other authors' models (ONNX) on the paper's protocols
(:mod:`hpe_jax.harness.peers`). The arguments are parsed before the library and JAX load.

    python -m hpe_jax.peers list
    python -m hpe_jax.peers check --peer-spec my_model.toml
    python -m hpe_jax.peers evaluate --peer fsanet --dataset aflw2000_3d/clean [--dataset-dir DIR]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hpe_jax.cli import MODEL_DIR_HELP, add_occluder_argument, add_peer_arguments, error, positive_int


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hpe_jax.peers", description="Peer head-pose models (ONNX) on the same evaluation protocol."
    )
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="list shipped peers")
    ck = sub.add_parser("check", help="check a peer's files and that its models match its spec")
    add_peer_arguments(ck)
    ck.add_argument("--model-dir", help=MODEL_DIR_HELP)
    ev = sub.add_parser("evaluate", help="MAE of a peer on a dataset (standard |angle| < 99 filter)")
    add_peer_arguments(ev)
    src = ev.add_mutually_exclusive_group(required=True)
    src.add_argument("--dataset", help="TFDS dataset builder/config, e.g. aflw2000_3d/clean (built on first use)")
    src.add_argument("--dataset-dir", help="raw folder of AFLW2000-style imageNNNNN.jpg + .mat pairs")
    ev.add_argument("--data-dir", help="TFDS data dir (default $HPE_DATA_DIR or workdir/tfds)")
    ev.add_argument("--split", default="test")
    add_occluder_argument(ev)
    ev.add_argument("--model-dir", help=MODEL_DIR_HELP)
    ev.add_argument(
        "--batch-size", type=positive_int, default=64, help="images per run (the figures do not depend on it)"
    )
    ev.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    ev.add_argument("--predictions", help="write per-sample predictions as JSON lines here")
    ev.add_argument("--each", action="store_true", help="also report each ensemble member")
    ev.add_argument("--digits", type=int, default=2, help="decimals of the table (default 2)")
    ev.add_argument(
        "--decoding",
        default=None,
        help="another decoding of the same outputs, where the peer offers one: tddfa_param_synergynet "
        "(tddfa_v2_mb05 with SynergyNet's yaw, the published row's decoding)",
    )
    return p


def peer_argument(args) -> str | None:
    """What :func:`add_peer_arguments` parsed: the spec file, the peer, or the default."""
    if getattr(args, "peer_spec", None):
        from pathlib import Path

        from hpe_jax.harness.peer_spec import PeerSpecError

        if not Path(args.peer_spec).is_file():
            raise PeerSpecError(f"--peer-spec {args.peer_spec}: file not found")
        return args.peer_spec
    return args.peer or args.default_peer


def evaluate(args) -> int:
    """``peers evaluate``: the peer's table on a set, its speed and published row."""
    import numpy as np

    from hpe_jax.data.folders import images_without_labels, iter_folder_records
    from hpe_jax.data.occluder_source import resolve_library
    from hpe_jax.evaluation.inference import note_if_synthetic_on_real, spec_meta
    from hpe_jax.evaluation.metrics import ANGLE_NAMES, NonFiniteError
    from hpe_jax.harness import peers

    spec = peers.with_decoding(peers.resolve_peer(peer_argument(args)), args.decoding)  # fails before any data
    if args.dataset_dir:
        records, set_name = iter_folder_records(args.dataset_dir), Path(args.dataset_dir).name
        unlabelled = images_without_labels(args.dataset_dir)
        if unlabelled:
            print(
                f"skipped {len(unlabelled)} image(s) without a .mat label file, e.g. {unlabelled[0].name}",
                file=sys.stderr,
            )
    else:
        library = resolve_library(args.occluder_library)
        records = peers.iter_tfds_records(args.dataset, args.data_dir, args.split, library)
        set_name = f"{args.dataset}:{args.split}"
    note_if_synthetic_on_real(
        spec.name,
        spec_meta(spec.trained_on, spec.input_size[0]),
        [] if args.dataset_dir else [args.dataset],
        real_images=bool(args.dataset_dir),
        say=lambda line: print(line, file=sys.stderr),
    )
    peer = peers.load_peer(spec, args.model_dir, threads=args.threads)
    result = peers.evaluate_records(peer, records, batch_size=args.batch_size)
    if result.kept == 0:
        print(f"no in-range samples in {set_name} ({result.dropped} dropped)", file=sys.stderr)
        return 1
    try:
        rows = [{"model": peer.spec.name, "set": set_name, **peers.mae_row(result.predictions, result.labels)}]
    except NonFiniteError as e:
        raise peers.PeerError(f"{peer.spec.name} on {set_name}: {e}") from None
    if args.each and len(peer.paths) > 1:
        for path, member in zip(peer.paths, result.per_model):
            rows.append(
                {"model": f"{peer.spec.name}:{path.stem}", "set": set_name, **peers.mae_row(member, result.labels)}
            )
    print(peers.peer_table(rows, args.digits))
    print(
        f"\nkept {result.kept}, dropped {result.dropped} (a label outside [-99, 99); predictions are not filtered); "
        f"{result.kept / max(result.seconds, 1e-9):.1f} samples/s"
    )
    if peer.spec.published_mae:
        pm = peer.spec.published_mae
        mean = np.mean([pm[a] for a in ANGLE_NAMES])
        print(
            f"published ({pm['set']}): yaw {pm['yaw']:g}, pitch {pm['pitch']:g}, roll {pm['roll']:g}, mean {mean:.3f}"
        )
    if args.predictions:
        peers.write_predictions(args.predictions, result)
    return 0


def main(argv=None) -> int:
    args = build_parser().parse_args(sys.argv[1:] if argv is None else argv)
    from hpe_jax.harness import peers

    try:
        if args.command == "list":
            for name, spec in sorted(peers.PEERS.items()):
                print(
                    f"{name}: {len(spec.files)} file(s) in <model dir>/{spec.subdir}/, input {spec.layout} "
                    f"{spec.input_size} {spec.channel_order}, crop {spec.crop.rule}, output {spec.decoding}"
                )
            return 0
        if args.command == "check":
            spec = peers.resolve_peer(peer_argument(args))
            paths = peers.check_peer(spec, args.model_dir)
            print(
                f"ok: peer {spec.name!r}: {', '.join(map(str, paths))} match the spec "
                f"(input {spec.input_name!r} {spec.layout} {list(spec.input_size)}, outputs {list(spec.output_names)})"
            )
            return 0
        return evaluate(args)
    except (peers.PeerError, FileNotFoundError, ValueError) as e:
        return error(e)


if __name__ == "__main__":
    sys.exit(main())
