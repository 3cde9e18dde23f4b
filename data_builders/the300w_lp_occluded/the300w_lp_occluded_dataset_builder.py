"""300W-LP (Zhu et al., 2016), clean or occluded, as a TFDS dataset in the shared hpe_jax layout.

The paper trains on occluded 300W-LP. Read: the four subset folders ``AFW``, ``HELEN``, ``IBUG``,
``LFPW`` (61,225 faces). The ``*_Flip`` folders (mirror images, another 61,225) are NOT used: the
input pipeline flips at train time instead (negating yaw and roll), which gives the same pairs without
storing every image twice; the ``landmarks/`` folder is not needed either (the image's own .mat holds
the 68 ``pt2d`` points).

Per example: the full image (release JPEG bytes unchanged for ``clean``), pose from ``Pose_Para``,
the 68 ``pt2d`` landmarks, and ``face_box`` = bounding box of all 68 ``pt2d`` points (Hopenet's crop
reference for 300W-LP; the input pipeline adds the loose margins). id = ``<subset>/<image stem>``,
e.g. ``IBUG/IBUG_image_008_1_0``, identical in both configs.

Configs: ``clean`` and ``occluded`` (one occluder from the occluder library per example, pasted on the
face box, deterministic per id; JPEG quality 95). The library is the builder's ``occluder_library``
argument (hpe_jax's commands pass the one named by ``--set occluder_library=`` / ``--occluder-library`` or
``$HPE_OCCLUDER_LIBRARY``), else the synthetic default library; for ``tfds build`` build a renamed config with
``data_builders.common.with_occluder_library``. Split ``train``.

The official pre-cropped training sets of OcclusionHPE (``Train_Latent.py``) are the configs ``official``
(``300W-LP_Full``) and ``official_occluded`` (``Data_Ocluded_300WLP_FULL_25_2``), paired with the
natsorted ``300W_LP/{AFW,HELEN,IBUG,LFPW}/*.mat`` (:mod:`hpe_jax.data.official`); the official teacher
latents (``Xi/*.mat``) pair with them by id (``python -m hpe_jax.teacher import-official``).
"""

from __future__ import annotations

import logging

import numpy as np
import tensorflow_datasets as tfds

from data_builders import common, official_configs, release_files
from hpe_jax.data import mat_labels
from hpe_jax.data.errors import DataError

_VERSION = "1.0.0"
SUBSETS = ("AFW", "HELEN", "IBUG", "LFPW")
NUM_EXAMPLES = 61225  # faces in the four non-flip subset folders of the release
FOLDER = "300W_LP"
ARCHIVES = ("300W-LP.zip", "300W_LP.zip")

MANUAL_DOWNLOAD_INSTRUCTIONS = """\
Download 300W-LP from http://www.cbsr.ia.ac.cn/users/xiangyuzhu/projects/3DDFA/main.htm
(non-commercial research licence) and put in the manual directory EITHER the official zip
`300W-LP.zip` (read in place, no extraction needed) OR its extracted folder `300W_LP/` with the subset
folders AFW/, HELEN/, IBUG/, LFPW/ of `<name>.jpg` + `<name>.mat` pairs (the *_Flip/ and landmarks/
folders may be present; they are not read).
""" + official_configs.manual_instructions("the300w_lp_occluded")

_CITATION = """\
@inproceedings{zhu2016face,
  title={Face Alignment Across Large Poses: A 3D Solution},
  author={Zhu, Xiangyu and Lei, Zhen and Liu, Xiaoming and Shi, Hailin and Li, Stan Z.},
  booktitle={CVPR}, year={2016}}
"""


def read_label(mat_bytes: bytes, where: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(angles (yaw, pitch, roll) deg, 68x2 pt2d landmarks, bounding box of all of them)."""
    mat = mat_labels.load_mat_bytes(mat_bytes, where)
    angles = mat_labels.angles_from_mat(mat, where)
    lm = mat_labels.landmarks_from_mat(mat, where)
    if not np.all(np.isfinite(lm)):
        raise mat_labels.LabelFileError(f"{where}: 'pt2d' has non-finite values")
    box = np.array([lm[:, 0].min(), lm[:, 1].min(), lm[:, 0].max(), lm[:, 1].max()])
    return angles, lm, box


class Builder(official_configs.OfficialSplits, common.ReleaseBuilder):
    """300W-LP (non-flip subsets), split ``train``, configs clean / occluded and the official pre-cropped sets."""

    VERSION = tfds.core.Version(_VERSION)
    RELEASE_NOTES = {_VERSION: "First release: AFW, HELEN, IBUG, LFPW; full images, pose, 68 pt2d, box."}
    MANUAL_DOWNLOAD_INSTRUCTIONS = MANUAL_DOWNLOAD_INSTRUCTIONS
    BUILDER_CONFIGS = common.standard_configs(_VERSION, spoon=False) + official_configs.official_configs(
        "the300w_lp_occluded", _VERSION, "train"
    )
    FOLDER, ARCHIVES, SPLIT = FOLDER, ARCHIVES, "train"
    HOMEPAGE = "http://www.cbsr.ia.ac.cn/users/xiangyuzhu/projects/3DDFA/main.htm"
    CITATION = _CITATION

    def _generate_examples(self, tree: release_files.FileTree):
        all_files = tree.files()
        total = 0
        for subset in SUBSETS:
            files = [f for f in all_files if f.startswith(subset + "/") and f.count("/") == 1]
            stems = release_files.paired_stems(files, ".jpg", ".mat", tree.describe)
            if not stems:
                raise DataError(f"{tree.describe(subset)}: subset folder missing or empty")
            total += len(stems)
            for stem in stems:
                angles, landmarks, box = read_label(tree.read(stem + ".mat"), tree.describe(stem + ".mat"))
                if ex := self.example(tree, stem, stem + ".jpg", angles=angles, face_box=box, landmarks=landmarks):
                    yield ex
        if total != NUM_EXAMPLES:
            logging.warning("%s: %d faces in %s, the release has %d", tree.describe(""), total, SUBSETS, NUM_EXAMPLES)
