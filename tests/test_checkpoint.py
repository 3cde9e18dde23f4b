"""Model exports are validated when opened: schema, types, ranges, and agreement with the weights; every
problem is one error naming the file and the field."""

import json
import shutil

import jax
import pytest

from hpe_jax import checkpoint as ckpt_lib
from hpe_jax.configs import get_config
from hpe_jax.evaluate import check_export, main as evaluate_main
from hpe_jax.inference import ExportRunner
from hpe_jax.train import Trainer, model_meta


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    cfg = get_config("smoke")
    tr = Trainer(cfg)
    st = tr.init_state()
    path = tmp_path_factory.mktemp("export") / "model"
    ckpt_lib.export_model(path, jax.device_get(st.params), jax.device_get(st.batch_stats), model_meta(cfg, tr.model(st)))
    return path


def edited(export, tmp_path, edit):
    copy = tmp_path / "edited"
    shutil.copytree(export, copy)
    f = copy / ckpt_lib.MODEL_META
    meta = json.loads(f.read_text())
    out = edit(meta)
    f.write_text(out if isinstance(out, str) else json.dumps(meta if out is None else out))
    return copy


def _set(**kw):
    def edit(meta):
        for k, v in kw.items():
            if "." in k:
                a, b = k.split(".")
                meta[a][b] = v
            else:
                meta[k] = v
    return edit


@pytest.mark.parametrize("edit, field", [
    (_set(eval_k=-5), "eval_k"),  # issue 33: the same MAE on every set
    (_set(image_size=64), "image_size"),  # a 32 px model silently evaluated at 64 px
    (_set(image_size=100000, **{"config.image_size": 100000}), "image_size"),
    (_set(format="something.else"), "format"),
    (_set(version=7), "version"),
    (_set(latent_dim=2048), "latent_dim"),
    (_set(depth="18"), "depth"),
    (_set(angle_mode="middle"), "angle_mode"),
    (_set(config=[1, 2]), "config"),
    (lambda meta: [meta], None),  # a JSON list instead of an object
    (lambda meta: json.dumps(meta)[:-20], None),  # truncated: not JSON
    (_set(depth=34, **{"config.depth": 34}), "depth"),  # agrees with itself, not with the ResNet-18 weights
])
def test_a_bad_export_is_one_error_naming_the_file_and_field(export, tmp_path, edit, field):
    bad = edited(export, tmp_path, edit)
    for open_it in (check_export, ExportRunner, lambda p: Trainer(get_config("smoke", init_checkpoint=str(p)))):
        with pytest.raises(ckpt_lib.CheckpointError) as e:
            open_it(bad)
        msg = str(e.value)
        assert str(bad / ckpt_lib.MODEL_META) in msg and "\n" not in msg and len(msg) < 400, msg
        if field:
            assert f"field {field!r}" in msg, msg


def test_the_depth_mismatch_names_what_the_weights_are(export, tmp_path):
    bad = edited(export, tmp_path, _set(depth=50, latent_dim=2048, **{"config.depth": 50}))
    with pytest.raises(ckpt_lib.CheckpointError, match=r"'depth' is 50, but the weights are a ResNet-18"):
        check_export(bad)
    assert ckpt_lib.weights_summary(export) == {"depth": 18, "blocks": (2, 2, 2, 2), "block": "basic",
                                                "latent_dim": 512, "bins": 66}


def test_the_evaluate_command_prints_one_error_line(export, tmp_path, capsys):
    bad = edited(export, tmp_path, _set(eval_k=-5))
    assert evaluate_main(["--checkpoint", str(bad), "--dataset", "synthetic_heads/clean_smoke:test"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "eval_k" in err, err


def test_a_valid_export_opens(export):
    assert check_export(export) == export
    assert ExportRunner(export).crop.image_size == 32
