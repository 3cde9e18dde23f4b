"""Model exports are validated when opened: schema, types, ranges, and agreement with the weights; every
problem is one error naming the file and the field."""

import json
import shutil
from pathlib import Path

import jax
import pytest

from hpe_jax.evaluate import main as evaluate_main
from hpe_jax.evaluation.evaluate import check_export
from hpe_jax.evaluation.inference import ExportRunner
from hpe_jax.nn import checkpoint as ckpt_lib
from hpe_jax.nn import export_meta
from hpe_jax.training.configs import get_config
from hpe_jax.training.trainer import Trainer, model_meta


@pytest.fixture(scope="module")
def export(tmp_path_factory):
    cfg = get_config("smoke")
    tr = Trainer(cfg)
    st = tr.init_state()
    path = tmp_path_factory.mktemp("export") / "model"
    ckpt_lib.export_model(
        path, jax.device_get(st.params), jax.device_get(st.batch_stats), model_meta(cfg, tr.model(st))
    )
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


@pytest.mark.parametrize(
    "edit, field",
    [
        (_set(eval_k=-5), "eval_k"),  # issue 33: the same MAE on every set
        (_set(image_size=64), "image_size"),  # a 32 px model silently evaluated at 64 px
        (_set(image_size=100000, **{"config.image_size": 100000}), "image_size"),
        # issue 38: edited in both places (MAE 22.371 instead of 14.353); the checkpoint sealed 32
        (_set(image_size=64, **{"config.image_size": 64}), "image_size"),
        (_set(angle_mode="hopenet", **{"config.angle_mode": "hopenet"}), "angle_mode"),
        (_set(format="something.else"), "format"),
        (_set(version=7), "version"),
        (_set(latent_dim=2048), "latent_dim"),
        (_set(depth="18"), "depth"),
        (_set(angle_mode="middle"), "angle_mode"),
        (_set(config=[1, 2]), "config"),
        (lambda meta: [meta], None),  # a JSON list instead of an object
        (lambda meta: json.dumps(meta)[:-20], None),  # truncated: not JSON
        (_set(depth=34, **{"config.depth": 34}), "depth"),  # agrees with itself, not with the ResNet-18 weights
    ],
)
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
    assert ckpt_lib.weights_summary(export) == {
        "backbone": "resnet",
        "depth": 18,
        "blocks": (2, 2, 2, 2),
        "block": "basic",
        "head": "bins",
        "latent_dim": 512,
        "bins": 66,
    }


def test_the_evaluate_command_prints_one_error_line(export, tmp_path, capsys):
    bad = edited(export, tmp_path, _set(eval_k=-5))
    assert evaluate_main(["--checkpoint", str(bad), "--dataset", "synthetic_heads/clean_smoke:test"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "eval_k" in err, err


def test_a_valid_export_opens(export):
    assert check_export(export) == export
    assert ExportRunner(export).crop.image_size == 32


# ---------------------------------------------------------------------------------------------------
# A full disk is one error line naming the path and the free space, and leaves nothing half-written.


def test_a_checkpoint_that_does_not_fit_is_refused_before_writing(tmp_path, monkeypatch):
    import collections

    from hpe_jax.training.trainer import Trainer

    tr = Trainer(get_config("smoke"))
    st = tr.init_state()
    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr(ckpt_lib.shutil, "disk_usage", lambda p: usage(1 << 30, 1 << 30, 5 << 20))
    ckpts = ckpt_lib.TrainCheckpoints(tmp_path / "checkpoints")
    with pytest.raises(ckpt_lib.DiskFullError) as e:
        ckpts.save(4, st, {"step": 4})
    msg = str(e.value)
    assert msg.startswith(f"{tmp_path / 'checkpoints'}: disk full") and "5 MB free" in msg and "\n" not in msg, msg
    assert not list((tmp_path / "checkpoints").rglob("*orbax*")) and ckpts.latest_step() is None
    with pytest.raises(ckpt_lib.DiskFullError, match="the model export needs"):
        ckpt_lib.export_model(
            tmp_path / "model",
            jax.device_get(st.params),
            jax.device_get(st.batch_stats),
            export_meta.model_record(18, 32),
        )
    assert not (tmp_path / "model").exists()


@pytest.fixture
def small_disk(tmpfs):
    """A real 40 MB file system (tmpfs), where the test may mount one (root); skipped elsewhere."""
    return tmpfs(40)


@pytest.mark.slow
def test_training_on_a_full_disk_is_one_error_line(small_disk, tmp_path):
    import os
    import subprocess
    import sys
    from pathlib import Path

    repo = Path(__file__).resolve().parent.parent
    env = {**os.environ, "HPE_DATA_DIR": str(tmp_path / "tfds"), "HPE_WORKDIR": str(tmp_path / "work")}
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "hpe_jax.train",
            "--preset",
            "smoke",
            "--workdir",
            str(small_disk / "w"),
            "--no-progress",
            "--set",
            "max_steps=4",
        ],
        cwd=repo,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr and "RESOURCE_EXHAUSTED" not in r.stderr, r.stderr[-3000:]
    lines = [x for x in r.stderr.strip().splitlines() if not x.startswith("built ")]  # the data builds' notes
    assert len(lines) == 1 and lines[0].startswith(f"error: {small_disk / 'w' / 'checkpoints'}: disk full"), r.stderr[
        -3000:
    ]
    assert "MB free" in lines[0]
    assert not list((small_disk / "w").rglob("*orbax-checkpoint-tmp*"))


def test_evaluate_reads_a_folder_of_pairs_as_its_built_dataset_scores_it(export, tmp_path, capsys, monkeypatch):
    """Issue 43: ``--dataset-dir`` (AFLW2000-style image + .mat pairs) needs no build, scores what the built
    ``aflw2000_3d/clean`` of the same folder scores, and a synthetic-world model says it is not for real faces."""
    folder = Path(__file__).resolve().parent.parent / "data_builders" / "aflw2000_3d" / "dummy_data" / "AFLW2000"
    assert evaluate_main(["--checkpoint", str(export), "--dataset-dir", str(folder)]) == 0
    out = capsys.readouterr()
    assert "not meant for real faces" in out.err and out.err.count("note:") == 1
    (row,) = [line for line in out.out.splitlines() if f"| {folder} |" in line]
    manual = tmp_path / "manual" / "aflw2000_3d"
    manual.mkdir(parents=True)
    (manual / "AFLW2000").symlink_to(folder)
    monkeypatch.setenv("HPE_MANUAL_DIR", str(tmp_path / "manual"))
    built = ["--dataset", "aflw2000_3d/clean:test", "--data-dir", str(tmp_path / "tfds")]
    assert evaluate_main(["--checkpoint", str(export), *built]) == 0
    (ref,) = [line for line in capsys.readouterr().out.splitlines() if "| aflw2000_3d/clean:test |" in line]
    assert row.split("|")[3:] == ref.split("|")[3:]  # yaw .. geodesic, kept, dropped
    assert evaluate_main(["--checkpoint", str(export), "--dataset-dir", str(tmp_path / "none")]) == 2
    assert capsys.readouterr().err.startswith(f"error: --dataset-dir {tmp_path / 'none'}: no such folder")


def test_a_damaged_resume_checkpoint_falls_back_to_the_one_before(tmp_path):
    """Issue 38: a corrupt resume checkpoint was a 173-line ValueError. Now it is moved aside with one line,
    training resumes from the step before, and the damaged step is saved anew; none left is one error."""
    from hpe_jax.training.trainer import Trainer

    st = Trainer(get_config("smoke")).init_state()
    ckpts = ckpt_lib.TrainCheckpoints(tmp_path / "checkpoints")
    for step in (4, 8):
        ckpts.save(step, st.replace(step=step), {"step": step})
    for f in (tmp_path / "checkpoints" / "latest" / "8").rglob("*"):
        if f.is_file() and f.stat().st_size > 0 and f.name != "_CHECKPOINT_METADATA":
            f.write_bytes(b"\x00garbage" * 16)
    said = []
    again = ckpt_lib.TrainCheckpoints(tmp_path / "checkpoints")
    state, meta, step = again.restore_resumable(st, say=said.append)
    assert step == 4 and int(state.step) == 4 and meta == {"step": 4}
    assert len(said) == 1 and said[0].startswith(f"{tmp_path / 'checkpoints' / 'latest' / '8'}: damaged checkpoint (")
    assert (tmp_path / "checkpoints" / "latest" / "8.damaged").is_dir() and again.latest_step() == 4
    again.save(8, st.replace(step=8), {"step": 8})  # reached again: saved, not skipped as present
    assert again.restore_resumable(st)[2] == 8
    for step in (4, 8):
        for f in (tmp_path / "checkpoints" / "latest" / str(step)).rglob("*"):
            if f.is_file() and f.stat().st_size > 0 and f.name != "_CHECKPOINT_METADATA":
                f.write_bytes(b"\x00garbage" * 16)
    with pytest.raises(ckpt_lib.CheckpointError, match=r"no resume checkpoint restores \(8\.damaged-2, 4\.damaged"):
        ckpt_lib.TrainCheckpoints(tmp_path / "checkpoints").restore_resumable(st, say=said.append)


def test_evaluate_pastes_from_the_library_it_is_given_else_the_variables(export, tmp_path, monkeypatch):
    """Issue 51: the command resolves the library once (--occluder-library, else $HPE_OCCLUDER_LIBRARY) and
    the build it makes pastes from that one; --json records it."""
    import json

    from hpe_jax.builds.datasets import SOURCE_RECORD
    from hpe_jax.data.occluder_source import OCCLUDER_LIBRARY_ENV
    from tests.helpers.release import tiny_library

    folder = Path(__file__).resolve().parent.parent / "data_builders" / "aflw2000_3d" / "dummy_data"
    (tmp_path / "manual").mkdir()
    (tmp_path / "manual" / "aflw2000_3d").symlink_to(folder)
    monkeypatch.setenv("HPE_MANUAL_DIR", str(tmp_path / "manual"))
    ours, theirs = tiny_library(tmp_path / "ours"), tiny_library(tmp_path / "theirs")
    monkeypatch.setenv(OCCLUDER_LIBRARY_ENV, str(theirs))

    def pasted_from(*flags) -> str:
        data = tmp_path / f"tfds{len(list(tmp_path.glob('tfds*')))}"
        run = ["--checkpoint", str(export), "--dataset", "aflw2000_3d/occluded:test", "--data-dir", str(data)]
        assert evaluate_main([*run, "--json", str(data) + ".json", *flags]) == 0
        (record,) = data.rglob(SOURCE_RECORD)
        library = json.loads(record.read_text())["occluder_library"]
        assert json.loads(Path(str(data) + ".json").read_text())["occluder_library"] == (
            flags[1] if flags else str(theirs)
        )
        return library

    assert pasted_from("--occluder-library", str(ours)) == str(ours)
    assert pasted_from() == str(theirs)
    assert pasted_from("--occluder-library", "synthetic") == "synthetic"
