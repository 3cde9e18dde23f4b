"""onnxruntime session settings for the peers: images/s of each shipped peer's model under each setting.

    python -m benchmarks.peer_sessions [--peers fsanet,whenet,lightweight,tddfa_v2_mb05] [--batch 32] [--windows 5]

Settings (``SETTINGS``), timed in alternating windows on the same random input batch, so that load from
other processes hits them alike: ``default`` (``SessionOptions()`` as onnxruntime sets it), ``threads``
(intra-op threads = usable cores, one inter-op thread, sequential execution), ``threads_nospin`` (the same,
worker threads do not spin-wait between runs), ``iobinding`` (``threads`` plus the input bound once with
IO binding, outputs kept in onnxruntime's buffers) and ``basic_opt`` (``threads`` with the graph
optimisation level lowered to basic, a control for the default ``ORT_ENABLE_ALL``). What the harness uses is
:func:`hpe_jax.harness.peers.session_options`.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from benchmarks.common import parse_str_list, rate, report, time_windows, usable_cores

SETTINGS = ("default", "threads", "threads_nospin", "iobinding", "basic_opt")


def options(ort, setting: str, cores: int):
    opts = ort.SessionOptions()
    if setting == "default":
        return opts
    opts.intra_op_num_threads = cores
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    if setting == "threads_nospin":
        opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if setting == "basic_opt":
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    return opts


def runner(ort, path, spec, setting: str, x: np.ndarray, cores: int):
    """A no-argument function that runs one batch through a session of ``setting``."""
    session = ort.InferenceSession(
        str(path), sess_options=options(ort, setting, cores), providers=["CPUExecutionProvider"]
    )
    names = list(spec.output_names)
    step = session.get_inputs()[0].shape[0]
    step = step if isinstance(step, int) else len(x)
    if setting == "iobinding":
        binding = session.io_binding()
        chunks = [np.ascontiguousarray(x[i : i + step]) for i in range(0, len(x), step)]

        def run():
            for c in chunks:
                binding.bind_cpu_input(spec.input_name, c)
                for n in names:
                    binding.bind_output(n, "cpu")
                session.run_with_iobinding(binding)
                binding.copy_outputs_to_cpu()

        return run
    return lambda: [session.run(names, {spec.input_name: x[i : i + step]}) for i in range(0, len(x), step)]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.peer_sessions", description=__doc__.split("\n\n")[0])
    p.add_argument("--peers", type=parse_str_list, default=["fsanet", "whenet", "lightweight", "tddfa_v2_mb05"])
    p.add_argument("--model-dir", default=None)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--windows", type=int, default=5)
    p.add_argument("--repeats", type=int, default=3, help="batches per window")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    import onnxruntime as ort

    from hpe_jax.harness.peers import model_paths, resolve_peer

    cores = usable_cores()
    rows = []
    for name in args.peers:
        spec = resolve_peer(name)
        path = model_paths(spec, args.model_dir)[0]
        h, w = spec.input_size
        shape = (args.batch, 3, h, w) if spec.layout == "NCHW" else (args.batch, h, w, 3)
        x = np.random.default_rng(0).normal(size=shape).astype(np.float32)
        runs = {s: runner(ort, path, spec, s, x, cores) for s in SETTINGS}
        for run in runs.values():  # warm-up: allocations, thread pools
            run()
        seconds = {s: [] for s in SETTINGS}
        for _ in range(args.windows):  # alternating windows
            for s, run in runs.items():
                seconds[s] += time_windows(lambda run=run: [run() for _ in range(args.repeats)], windows=1)
        base = rate(args.batch * args.repeats, seconds["default"])["per_s"]
        for s in SETTINGS:
            r = rate(args.batch * args.repeats, seconds[s])
            rows.append(
                {
                    "peer": name,
                    "setting": s,
                    "batch": args.batch,
                    "threads": cores,
                    "images_per_s": r["per_s"],
                    "best_images_per_s": r["best_per_s"],
                    "over_default": round(r["per_s"] / base, 3),
                }
            )
    cols = ("peer", "setting", "batch", "threads", "images_per_s", "best_images_per_s", "over_default")
    report("peer_sessions", rows, cols, args.json)
    return 0


if __name__ == "__main__":
    sys.exit(main())
