"""Config validation: a frozen stem needs weights, and the sweeps' weight requirements (before any data)."""

import pytest

from data_builders.aflw2000_3d import aflw2000_3d_dataset_builder as aflw
from hpe_jax.data.refs import DatasetRef
from hpe_jax.training.configs import PRESETS, get_config, require_init

INIT_CMD = "python -m hpe_jax.pretrained import resnet50-0676ba61.pth --out workdir/imagenet_r50"
TEACHER_CMD = "python -m hpe_jax.pretrained import hopenet_robust_alpha1.pkl --out workdir/hopenet"


def test_frozen_stem_without_weights_is_an_error_naming_fields_and_commands():
    with pytest.raises(ValueError, match="lr_mult_stem=0") as e:
        get_config("paper")
    msg = str(e.value)
    assert "init_checkpoint=" in msg and INIT_CMD in msg and "teacher_checkpoint=" in msg and TEACHER_CMD in msg
    with pytest.raises(ValueError, match="lr_mult_stem=0"):
        get_config("smoke", lr_mult_stem=0.0)
    get_config("paper", init_checkpoint="workdir/imagenet_r50")
    get_config("paper", teacher_checkpoint="workdir/hopenet")
    get_config("paper", lr_mult_stem=1.0)  # training the stem from scratch is a choice, not an error


def test_sweep_requirements():
    teacher_only = get_config("paper", teacher_checkpoint="workdir/hopenet")
    init_only = get_config("paper", init_checkpoint="workdir/imagenet_r50")
    with pytest.raises(ValueError, match="trains from init_checkpoint") as e:
        require_init(teacher_only, needs_teacher=False)  # the alpha sweep
    assert INIT_CMD in str(e.value)
    assert require_init(init_only, needs_teacher=False) is init_only
    assert require_init(teacher_only, needs_teacher=True) is teacher_only  # beta / severity
    assert require_init(init_only, needs_teacher=True) is init_only  # trains a teacher from ImageNet
    bare = PRESETS["paper"]  # unvalidated: the hook alone
    with pytest.raises(ValueError, match="needs a teacher") as e:
        require_init(bare, needs_teacher=True)
    assert TEACHER_CMD in str(e.value) and INIT_CMD in str(e.value)
    for needs_teacher in (False, True):  # a trainable stem has no requirement (synthetic presets)
        require_init(get_config("smoke"), needs_teacher=needs_teacher)


def test_bn_modes_and_paper_preset():
    for mode in ("train", "frozen", "hopenet"):
        get_config("smoke", bn_mode=mode, student_bn_mode=mode)
    with pytest.raises(ValueError, match="bn_mode must be one of"):
        get_config("smoke", bn_mode="eval")
    with pytest.raises(ValueError, match="student_bn_mode must be one of"):
        get_config("smoke", student_bn_mode="eval")
    paper = PRESETS["paper_raw"]
    assert paper.bn_mode == paper.student_bn_mode == "hopenet"
    assert "biwi_kinect/clean:test_01_05" in paper.eval_sets
    assert "biwi_kinect/occluded_recorded:test_01_05" in paper.eval_sets


def test_the_paper_preset_is_the_official_release_as_train_latent_trains():
    """Issue 37: --preset paper trains and evaluates on the official sets, no flip, no blur, in every entry
    point (the preset itself holds them, not a sweep's override)."""
    paper = get_config("paper", teacher_checkpoint="workdir/hopenet")
    assert paper.train_sets == ("the300w_lp_occluded/official_occluded:train",)
    assert paper.clean_train_set == "the300w_lp_occluded/official:train"
    assert paper.eval_sets == (
        "aflw2000_3d/official_occluded:test",
        "aflw2000_3d/official:test",
        "biwi_kinect/official_occluded:test",
        "biwi_kinect/official:test",
    )
    assert paper.flip_prob == paper.blur_prob == 0.0 and paper.teacher_mode == "store"
    assert (paper.depth, paper.image_size, paper.batch_size, paper.epochs, paper.lr) == (50, 224, 128, 25, 1e-5)
    raw = PRESETS["paper_raw"]
    same = {f for f in paper.to_dict() if getattr(raw, f) == getattr(paper, f)}
    assert set(paper.to_dict()) - same == {
        "preset",
        "teacher_checkpoint",
        "flip_prob",
        "blur_prob",
        "train_sets",
        "clean_train_set",
        "eval_sets",
    }


def test_the_paper_raw_preset_keeps_the_aspect_on_hopenets_boxes_and_the_synthetic_presets_squash():
    paper = get_config("paper_raw", teacher_checkpoint="workdir/hopenet")
    assert paper.crop_spec().geometry == "keep_aspect"
    assert "aflw2000_3d/clean_hopenet_box:test" in paper.eval_sets
    assert "aflw2000_3d/occluded_recorded_hopenet_box:test" in paper.eval_sets
    configs = {c.name for c in aflw.Builder.BUILDER_CONFIGS}
    assert {DatasetRef.parse(s).config for s in paper.eval_sets if s.startswith("aflw")} <= configs
    assert get_config("default").crop_spec().geometry == get_config("smoke").crop_spec().geometry == "squash"
    with pytest.raises(ValueError, match="crop_geometry must be one of"):
        get_config("smoke", crop_geometry="whole_image")  # the official sets' own rule, not a choice
