"""Peer models (ONNX, :mod:`hpe_jax.harness.peers`) evaluated on a sweep's very sets, as extra table rows."""

from __future__ import annotations

import datetime
import itertools
from pathlib import Path

from hpe_jax.core.fsutil import write_json_atomic
from hpe_jax.data.refs import DatasetRef
from hpe_jax.evaluation.metrics import mae_metrics
from hpe_jax.harness.peers import evaluate_records, iter_tfds_records, load_peer
from hpe_jax.training.configs import Config


def evaluate_peers(peers, cfg: Config, root: Path, out=print) -> None:
    for target in peers:  # a shipped peer's name or a spec file (hpe_jax.harness.peers.resolve_peer)
        peer = load_peer(target)
        name = peer.spec.name
        ev = {}
        for spec in cfg.eval_sets:
            ref = DatasetRef.parse(spec)
            records = iter_tfds_records(ref.tfds_name, cfg.data_dir, ref.split, cfg.occluder_library)
            # The cells' own cap (their first max_eval_examples examples), so the rows are comparable.
            res = evaluate_records(peer, itertools.islice(records, cfg.max_eval_examples))
            m = mae_metrics(res.predictions, res.labels)
            m["dropped"] = res.dropped
            ev[spec] = m
        d = root / "peers" / name
        d.mkdir(parents=True, exist_ok=True)
        write_json_atomic(
            d / "metrics.json",
            {
                "label": f"{name} (peer)",
                "peer": name,
                "eval": ev,
                "finished_at": datetime.datetime.now(datetime.UTC).isoformat(),
            },
        )
        out(f"[peer] {name}: " + ", ".join(f"{s.split('/')[-1]} {m['mean']:.2f}" for s, m in ev.items()))
