"""The command lines of hpe_jax's tools, parsed before any tool (or JAX) is imported: ``hpe-* --help``
and bad arguments answer at once. Each ``<tool>_parser()`` builds one parser; each entry point
(``hpe-train`` -> :func:`train`, ...) parses, then imports its tool and runs ``<tool>.run_cli(args)``.
``python -m hpe_jax.<tool>`` runs the same parser through the command module of that name (``hpe_jax/<tool>.py``).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from hpe_jax.core.host_memory import reexec_with_hugepages
from hpe_jax.core.names import (
    DETECTORS,
    IMPORT_KINDS,
    IMPORT_READERS,
    IMPORTED_IMAGE_SIZE,
    MTCNN_PACKAGE,
    ONNX_LAYOUTS,
    ONNX_OPSET,
    STORE_DTYPES,
)
from hpe_jax.harness.peer_spec import SHIPPED_DIR
from hpe_jax.occlusion.extract_args import extract_parser
from hpe_jax.training.config_args import add_config_arguments

NO_PROGRESS_HELP = "no progress bars (dataset builds included)"
MODEL_DIR_HELP = "peer model dir (default $HPE_PEER_DIR or ../shared/models)"


def train_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m hpe_jax.train", description="Training: one run of a config.")
    add_config_arguments(p)
    p.add_argument("--workdir", required=True, help="output directory (resumes if it has checkpoints)")
    p.add_argument("--no-progress", action="store_true", help=NO_PROGRESS_HELP)
    return p


def lsr_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m hpe_jax.lsr", description="teacher -> store -> LSR student")
    add_config_arguments(p)
    p.add_argument("--workdir", required=True)
    p.add_argument("--no-progress", action="store_true", help=NO_PROGRESS_HELP)
    return p


def evaluate_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hpe_jax.evaluate",
        description="MAE (yaw, pitch, roll, average, geodesic) of a model export on datasets",
    )
    p.add_argument("--checkpoint", required=True, help="model export directory (train/lsr output, or an import)")
    p.add_argument(
        "--dataset",
        action="append",
        default=[],
        metavar="SPEC",
        help="builder/config:split, e.g. aflw2000_3d/clean:test (repeatable; built on first use)",
    )
    p.add_argument(
        "--dataset-dir",
        action="append",
        default=[],
        metavar="DIR",
        help="a folder of AFLW2000-style imageNNNNN.jpg + .mat pairs, read as it is (repeatable; no build)",
    )
    p.add_argument("--data-dir", default=None, help="TFDS data dir (default $HPE_DATA_DIR or workdir/tfds)")
    p.add_argument("--max-examples", type=int, default=None, help="cap per dataset")
    p.add_argument("--batch-size", type=int, default=64)
    return p


def teacher_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m hpe_jax.teacher", description="Teacher-embedding store")
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("build", help="run a teacher over a clean split and write a store")
    b.add_argument("--checkpoint", required=True, help="teacher model export (e.g. WORKDIR/model)")
    b.add_argument("--dataset", required=True, help="NAME/CONFIG, e.g. synthetic_heads/clean")
    b.add_argument("--split", default="train")
    b.add_argument("--out", required=True)
    b.add_argument("--data-dir", default=None)
    b.add_argument("--dtype", default="float32", choices=STORE_DTYPES)
    b.add_argument("--batch-size", type=int, default=64)
    b.add_argument("--max-examples", type=int, default=None)
    b.add_argument("--overwrite", action="store_true")
    b.add_argument(
        "--mirrored",
        action="store_true",
        help="also store the latents of the mirrored crops (students trained with flips need them)",
    )
    o = sub.add_parser("import-official", help="import OcclusionHPE's official teacher latents (Xi/*.mat) as a store")
    o.add_argument("xi_dir", help="the official Xi/ folder (one Xi_values 1 x 2048 .mat per training image)")
    o.add_argument(
        "--dataset", required=True, help="the official clean training set, the300w_lp_occluded/official:train"
    )
    o.add_argument("--out", required=True)
    o.add_argument("--manual-dir", default=None, help="the builder's manual dir (default $HPE_MANUAL_DIR/<builder>)")
    o.add_argument("--dtype", default="float32", choices=STORE_DTYPES)
    o.add_argument("--overwrite", action="store_true")
    o.add_argument("--no-progress", action="store_true")
    i = sub.add_parser("info", help="print a store's manifest (and verify its checksum)")
    i.add_argument("store")
    return p


def pretrained_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hpe_jax.pretrained",
        description="Import pretrained weights (torchvision ResNets, Hopenet) as model exports.",
    )
    sub = p.add_subparsers(dest="command", required=True)
    imp = sub.add_parser("import", help="import a torchvision ResNet or Hopenet .pth/.pkl as a model export")
    imp.add_argument("weights_file")
    imp.add_argument("--out", required=True, help="export directory to write")
    imp.add_argument(
        "--kind",
        choices=IMPORT_KINDS,
        default="auto",
        help="torchvision (ImageNet backbone, fresh heads) or hopenet (heads too); auto: by the keys",
    )
    imp.add_argument("--seed", type=int, default=0, help="initialisation of fresh heads (torchvision imports)")
    imp.add_argument("--reader", choices=IMPORT_READERS, default="auto", help="restricted (torch-free), torch, or auto")
    imp.add_argument(
        "--image-size",
        type=int,
        default=IMPORTED_IMAGE_SIZE,
        help=f"input side the export records (default {IMPORTED_IMAGE_SIZE}; smaller for quick tests)",
    )
    return p


def export_onnx_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hpe_jax.export_onnx",
        description="Export a model export to ONNX (inference mode, dynamic batch).",
        epilog="Writes OUT.onnx and OUT.peer.json. Exit status: 0 written (and checked), "
        "1 written but the check failed, 2 nothing written.",
    )
    p.add_argument("export", metavar="EXPORT", help="model export directory (model.json + weights)")
    p.add_argument("out", metavar="OUT.onnx", help="ONNX file to write (its peer spec goes next to it)")
    p.add_argument("--layout", choices=ONNX_LAYOUTS, default="NHWC", help="input layout (default NHWC)")
    p.add_argument("--opset", type=int, default=ONNX_OPSET, help=f"ONNX opset (default {ONNX_OPSET})")
    p.add_argument("--no-check", action="store_true", help="skip the onnxruntime-vs-JAX check")
    return p


def shipped_peers() -> list[str]:
    return sorted(p.stem for p in SHIPPED_DIR.glob("*.toml"))


def add_peer_arguments(parser, default: str | None = "fsanet") -> None:
    """``--peer NAME_OR_FILE`` / ``--peer-spec FILE`` (mutually exclusive), for every command that runs a peer."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument(
        "--peer",
        default=None,
        metavar="NAME_OR_FILE",
        help=f"shipped peer ({', '.join(shipped_peers())}) or a peer spec file (.json / .toml)"
        + (f"; default {default}" if default else ""),
    )
    group.add_argument("--peer-spec", metavar="FILE", help="a peer spec file (.json / .toml) for your own ONNX model")
    parser.set_defaults(default_peer=default)


def peers_parser() -> argparse.ArgumentParser:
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
    ev.add_argument("--model-dir", help=MODEL_DIR_HELP)
    ev.add_argument("--batch-size", type=int, default=64)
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


def predict_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hpe_jax.predict",
        description="Head pose of every face in images, folders and videos.",
        epilog="Exit status: 0 all inputs ok, 1 some input failed, 2 nothing processed.",
    )
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="image, video or folder")
    p.add_argument("--out", required=True, help="output folder")
    model = p.add_mutually_exclusive_group()
    model.add_argument(
        "--peer",
        metavar="NAME_OR_FILE",
        help="ONNX peer: shipped (fsanet, the default; whenet; lightweight) or a spec file (.json / .toml)",
    )
    model.add_argument("--peer-spec", metavar="FILE", help="a peer spec file (.json / .toml) for your own ONNX model")
    model.add_argument("--checkpoint", help="one of our checkpoints (directory)")
    p.add_argument("--model-dir", help=MODEL_DIR_HELP)
    p.add_argument("--box-file", help="JSON lines of face boxes instead of detection")
    p.add_argument(
        "--detector",
        choices=DETECTORS,
        default="auto",
        help=f"face detector: mtcnn (weights in the {MTCNN_PACKAGE} wheel: finds profile faces), haar "
        "(OpenCV's frontal + profile cascades, no extra package), yunet (needs --detector-model); "
        f"auto (default): mtcnn when {MTCNN_PACKAGE} is installed, else haar",
    )
    p.add_argument(
        "--detector-model",
        metavar="PATH",
        help="YuNet ONNX file, face_detection_yunet_2023mar.onnx from opencv_zoo (MIT)",
    )
    p.add_argument("--smooth", type=int, default=1, help="video: moving average over N frames per face track")
    p.add_argument("--batch-frames", type=int, default=16, help="video frames per model call")
    p.add_argument("--threads", type=int, default=None, help="onnxruntime intra-op threads")
    p.add_argument(
        "--draw-uncertainty",
        action="store_true",
        help="insist on drawing each angle's predicted std (deg) under the box: an error for a model that gives "
        "none (our checkpoints always have it drawn, unless --no-uncertainty)",
    )
    p.add_argument("--no-uncertainty", action="store_true", help="do not draw the predicted std")
    p.add_argument(
        "--image-format",
        choices=("same", "png", "jpg"),
        default="same",
        help="annotated images: the input's format (same, default), or PNG / JPEG",
    )
    p.add_argument(
        "--max-pixels",
        type=int,
        default=None,
        help="refuse images (and video frames) larger than this many pixels, read from the header "
        "before decoding (default $HPE_MAX_IMAGE_PIXELS or 50000000)",
    )
    return p


PARSERS = {
    "train": train_parser,
    "lsr": lsr_parser,
    "evaluate": evaluate_parser,
    "teacher": teacher_parser,
    "pretrained": pretrained_parser,
    "occlusion.extract": extract_parser,
    "export_onnx": export_onnx_parser,
    "peers": peers_parser,
    "predict": predict_parser,
}


# Each tool's implementation, imported only once its arguments are parsed.
TOOL_MODULES = {
    "train": "hpe_jax.training.train",
    "lsr": "hpe_jax.training.lsr",
    "evaluate": "hpe_jax.evaluation.evaluate",
    "teacher": "hpe_jax.training.teacher",
    "pretrained": "hpe_jax.harness.pretrained",
    "occlusion.extract": "hpe_jax.occlusion.extract",
    "export_onnx": "hpe_jax.harness.export_onnx",
    "peers": "hpe_jax.harness.peers",
    "predict": "hpe_jax.tools.predict",
}


# The tools whose time is forward passes on XLA:CPU: re-executed with huge pages (hpe_jax.core.host_memory).
HUGEPAGE_TOOLS = ("evaluate",)


def run(tool: str, argv=None) -> int:
    """Parse ``argv`` with ``tool``'s parser, then import its module (:data:`TOOL_MODULES`) and run its
    ``run_cli``."""
    argv = sys.argv[1:] if argv is None else argv
    args = PARSERS[tool]().parse_args(argv)
    if tool in HUGEPAGE_TOOLS:
        reexec_with_hugepages(argv)
    # Only now: the tools import JAX, TFDS or onnxruntime (seconds); --help must not wait for them.
    return importlib.import_module(TOOL_MODULES[tool]).run_cli(args)


def train(argv=None) -> int:
    return run("train", argv)


def lsr(argv=None) -> int:
    return run("lsr", argv)


def evaluate(argv=None) -> int:
    return run("evaluate", argv)


def teacher(argv=None) -> int:
    return run("teacher", argv)


def pretrained(argv=None) -> int:
    return run("pretrained", argv)


def extract(argv=None) -> int:
    return run("occlusion.extract", argv)


def export_onnx(argv=None) -> int:
    return run("export_onnx", argv)


def peers(argv=None) -> int:
    return run("peers", argv)


def predict(argv=None) -> int:
    return run("predict", argv)
