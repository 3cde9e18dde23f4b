"""Helpers shared by the real-dataset TFDS builders (300W-LP, AFLW2000-3D, BIWI, Pandora).

* :class:`ReleaseBuilder`, the base of the real-dataset builders (info, finding the release, splits, one
  example from an image file and its labels); the release's files: :mod:`data_builders.release_files`.
* The configs every builder shares (``clean``, ``occluded``, ``spoon_level_1..6``) and the one
  occlusion step, :func:`paste_occluder` (also used by the synthetic builder), which wraps
  ``hpe_jax.occlusion.superimpose``; :func:`occlude` adds the JPEG re-encoding.

Images are decoded by :mod:`hpe_jax.data.images` (truncated / corrupt JPEG or PNG -> one
:class:`~hpe_jax.data.errors.DataError` naming the file).

Occluded examples are re-encoded as JPEG quality 95 (:data:`OCCLUDED_JPEG_QUALITY`); clean examples
keep the release's file bytes unchanged.
"""

from __future__ import annotations

import dataclasses
import functools
import logging

import numpy as np
import tensorflow_datasets as tfds

from data_builders.release_files import FileTree, manual_dir_of, open_release
from hpe_jax.data.features import make_example, tfds_features
from hpe_jax.data.images import ImageTooLargeError, decode_image_noting_corruption, encode_jpeg
from hpe_jax.data.occluder_source import library_dir
from hpe_jax.occlusion import superimpose
from hpe_jax.occlusion.default_library import default_library
from hpe_jax.occlusion.library import load_library

OCCLUDED_JPEG_QUALITY = 95
NUM_SPOON_LEVELS = 6


# ----------------------------------------------------------------------------------------------
# Configs and the occlusion step
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(eq=False)
class PoseConfig(tfds.core.BuilderConfig):
    """A builder config: ``occlusion`` is ``"none"``, ``"mixed"`` (an occluder of any kind) or ``"spoon"``.

    ``occluder_library``: a library dir (``hpe_jax.occlusion.library`` format) for a renamed config
    (:func:`with_occluder_library`, e.g. for ``tfds build``); ``None``: the builder's ``occluder_library``
    argument (hpe_jax's commands pass the run's), else the synthetic default library. ``seed`` is combined with each
    example's id, so the pasted occluder depends only on (config, id). ``placement``: ``"random"`` or
    ``"recorded"`` (the official generator's: ``hpe_jax.occlusion.superimpose.paste_recorded``).
    """

    occlusion: str = "none"
    spoon_level: int = 0
    occluder_library: str | None = None
    seed: int = 0
    placement: str = "random"
    scale_range: tuple[float, float] = (0.5, 0.9)  # "mixed", "random": the occluder's size / the face box's

    @property
    def occluded(self) -> bool:
        return self.occlusion != "none"


def standard_configs(version: str, *, spoon: bool = True, occluded: bool = True) -> list[PoseConfig]:
    """``clean``, ``occluded`` and (``spoon=True``) ``spoon_level_1..6``."""
    configs = [PoseConfig(name="clean", version=version, description="release images, unchanged bytes")]
    if occluded:
        configs.append(
            PoseConfig(
                name="occluded",
                version=version,
                occlusion="mixed",
                description="one occluder from the occluder library pasted on the face box per example "
                f"(deterministic per id); JPEG quality {OCCLUDED_JPEG_QUALITY}",
            )
        )
        configs.append(
            PoseConfig(
                name="occluded_recorded",
                version=version,
                occlusion="mixed",
                placement="recorded",
                description="one recorded occluder frame per example (deterministic per id), kept where it was "
                "recorded relative to the face (the official generator's placement; needs a library "
                f"cut by hpe_jax.occlusion.extract); JPEG quality {OCCLUDED_JPEG_QUALITY}",
            )
        )
    if spoon:
        for level in range(1, NUM_SPOON_LEVELS + 1):
            configs.append(
                PoseConfig(
                    name=f"spoon_level_{level}",
                    version=version,
                    occlusion="spoon",
                    spoon_level=level,
                    description=f"spoon occluder at SPOON_LEVEL_SCALES[{level - 1}] of the face box; "
                    f"JPEG quality {OCCLUDED_JPEG_QUALITY}",
                )
            )
    return configs


def with_occluder_library(config: PoseConfig, library_dir, name: str) -> PoseConfig:
    """A copy of ``config`` using ``library_dir`` (TFDS needs a new, distinct config ``name``)."""
    if not config.occluded:
        raise ValueError(f"config {config.name!r} is clean: an occluder library has no effect")
    return dataclasses.replace(config, name=name, occluder_library=str(library_dir))


@functools.lru_cache(maxsize=4)
def _load_library(library_dir: str | None):
    if library_dir is None:
        return default_library()
    return load_library(library_dir)


def occluder_library_for(config: PoseConfig):
    """The (cached) ``OccluderLibrary`` an occluded config pastes from."""
    return _load_library(library_dir(config.occluder_library))


@dataclasses.dataclass
class Occluded:
    image: bytes  # JPEG, quality OCCLUDED_JPEG_QUALITY
    occluded_fraction: float
    occluder: str


def paste_occluder(image_rgb: np.ndarray, face_box, example_id: str, config: PoseConfig, library, *, face_mask=None):
    """Paste one occluder of ``library`` on ``face_box`` as ``config`` says (``mixed``: any kind,
    ``spoon``: the spoon at ``config.spoon_level``), deterministically for (``example_id``,
    ``config.seed``). Returns ``superimpose.PasteResult`` (the image stays RGB, not encoded)."""
    if config.occlusion == "mixed":
        return superimpose.occlude_example(
            image_rgb,
            face_box,
            library,
            example_id,
            config.seed,
            face_mask=face_mask,
            placement=config.placement,
            scale_range=tuple(config.scale_range),
        )
    if config.occlusion == "spoon":
        if not 1 <= config.spoon_level <= len(superimpose.SPOON_LEVEL_SCALES):
            raise ValueError(f"config {config.name!r}: spoon_level {config.spoon_level} out of range")
        return superimpose.occlude_example(
            image_rgb,
            face_box,
            library,
            example_id,
            config.seed,
            kinds=["spoon"],
            rel_scale=superimpose.SPOON_LEVEL_SCALES[config.spoon_level - 1],
            face_mask=face_mask,
        )
    raise ValueError(f"config {config.name!r}: unknown occlusion {config.occlusion!r}")


def occlude(image_rgb: np.ndarray, face_box, example_id: str, config: PoseConfig) -> Occluded:
    """:func:`paste_occluder` with the config's library, re-encoded as JPEG (quality 95)."""
    res = paste_occluder(image_rgb, face_box, example_id, config, occluder_library_for(config))
    return Occluded(encode_jpeg(res.image, OCCLUDED_JPEG_QUALITY), float(res.occluded_fraction), str(res.occluder_name))


def finish_example(
    *,
    config: PoseConfig,
    id: str,
    image_bytes: bytes,
    image_rgb: np.ndarray,
    angles,
    face_box,
    landmarks=None,
    occluder_box=None,
    landmarks_68=None,
) -> dict:
    """The example in the shared layout: clean keeps the bytes, occluded configs paste an occluder.

    ``angles``: (yaw, pitch, roll) in degrees, stored as the ``yaw`` / ``pitch`` / ``roll`` features.
    ``occluder_box``: the face the occluder is pasted on when it is not the stored ``face_box`` (a config
    that stores another crop reference keeps the very occluded pixels of its twin config).
    """
    yaw, pitch, roll = (float(v) for v in angles)
    if config.occluded:
        occ = occlude(image_rgb, face_box if occluder_box is None else occluder_box, id, config)
        return make_example(
            id=id,
            image=occ.image,
            yaw=yaw,
            pitch=pitch,
            roll=roll,
            face_box=face_box,
            landmarks=landmarks,
            occluded_fraction=occ.occluded_fraction,
            occluder=occ.occluder,
            landmarks_68=landmarks_68,
        )
    return make_example(
        id=id,
        image=image_bytes,
        yaw=yaw,
        pitch=pitch,
        roll=roll,
        face_box=face_box,
        landmarks=landmarks,
        landmarks_68=landmarks_68,
    )


# ----------------------------------------------------------------------------------------------
# The base of the real-dataset builders
# ----------------------------------------------------------------------------------------------


class QuietBuild:
    """Builder mixin. ``occluder_library`` (a constructor argument): the library dir this build pastes from
    (:func:`hpe_jax.builds.datasets.ensure_built` passes the run's; a TFDS config name cannot carry it, since
    a config of one name must have one set of values); None: the config's own, else the synthetic default
    library. TFDS's two bold prints around a build ("Downloading and preparing dataset Unknown size ...") go
    to the log instead: hpe_jax prints its own one line, and a local build downloads nothing."""

    def __init__(self, *, occluder_library: str | None = None, **kwargs):
        self.occluder_library = occluder_library  # before TFDS's constructor, which may read the config
        super().__init__(**kwargs)
        self._original_state["occluder_library"] = occluder_library  # a pickled builder keeps it

    def paste_config(self) -> PoseConfig:
        """The builder config the examples are made with: this build's occluder library in it."""
        cfg = self.builder_config
        if self.occluder_library is None or not isinstance(cfg, PoseConfig) or not cfg.occluded:
            return cfg
        return dataclasses.replace(cfg, occluder_library=self.occluder_library)

    def dataset_info_from_configs(self, **kwargs):
        info = super().dataset_info_from_configs(**kwargs)
        # These datasets are never on TFDS's GCS bucket, and its lookup (at every construction of an unbuilt
        # builder) leaves an empty /tmp/tmp*tfds folder behind: 16 for an 8-set build.
        info.initialize_from_bucket = lambda: None
        return info

    def _log_download_bytes(self) -> None:
        logging.info("preparing %s/%s in %s", self.name, self.builder_config_name, self.data_dir)

    def _log_download_done(self) -> None:
        logging.info("prepared %s/%s in %s", self.name, self.builder_config_name, self.data_dir)


class ReleaseBuilder(QuietBuild, tfds.core.GeneratorBasedBuilder, skip_registration=True):
    """A builder that reads one release folder (or its archive) from TFDS's manual directory.

    A subclass sets ``FOLDER`` (the release's folder name), ``ARCHIVES`` (archive names accepted in its
    place), ``SPLIT``, ``HOMEPAGE``, ``CITATION``, ``MANUAL_DOWNLOAD_INSTRUCTIONS``, ``BUILDER_CONFIGS``
    and writes ``_generate_examples(tree)``. Builders with several splits override
    ``_split_generators`` and call :meth:`open_tree`.
    """

    FOLDER: str = ""
    ARCHIVES: tuple[str, ...] = ()
    SPLIT: str = "test"
    HOMEPAGE: str = ""
    CITATION: str = ""

    LANDMARKS_68 = False  # whether the examples hold the 68 fitted points (features.LANDMARKS_68)

    def _info(self) -> tfds.core.DatasetInfo:
        return self.dataset_info_from_configs(
            features=tfds_features(landmarks_68=self.LANDMARKS_68), homepage=self.HOMEPAGE, citation=self.CITATION
        )

    def open_tree(self, dl_manager, extract_dir=None) -> FileTree:
        """The release as a :class:`FileTree` (errors name the manual directory or the archive)."""
        manual = manual_dir_of(dl_manager, self.name, self.MANUAL_DOWNLOAD_INSTRUCTIONS)
        return open_release(
            manual,
            folder_name=self.FOLDER,
            archive_names=self.ARCHIVES,
            builder_name=self.name,
            instructions=self.MANUAL_DOWNLOAD_INSTRUCTIONS,
            extract_dir=extract_dir,
        )

    def _split_generators(self, dl_manager):
        return {self.SPLIT: self.reporting(self._generate_examples(self.open_tree(dl_manager)), self.SPLIT)}

    def decode(self, image_bytes: bytes, where: str) -> np.ndarray | None:
        """Decode one release image, noting a JPEG that decodes only with libjpeg's corruption warning;
        None (the example is skipped, and named in the build's summary) for an image whose header
        declares more pixels than the cap (:class:`~hpe_jax.data.images.ImageTooLargeError`)."""
        try:
            rgb, warning = decode_image_noting_corruption(image_bytes, where)
        except ImageTooLargeError as e:
            self.__dict__.setdefault("_skipped", []).append(str(e))
            return None
        if warning:
            self.__dict__.setdefault("_corrupt", []).append(f"{where} ({warning})")
        return rgb

    def example(self, tree: FileTree, key: str, image_file: str, **labels) -> tuple[str, dict] | None:
        """``(key, example)`` of one release image and its labels (:func:`finish_example`: the occluder pasted
        where the config pastes one); None for an image over the pixel cap (skipped, named in the summary)."""
        image_bytes = tree.read(image_file)
        image_rgb = self.decode(image_bytes, tree.describe(image_file))
        if image_rgb is None:
            return None
        return key, finish_example(
            config=self.paste_config(), id=key, image_bytes=image_bytes, image_rgb=image_rgb, **labels
        )

    def reporting(self, examples, split: str):
        """``examples``, then the build summary: how many images decoded only with corruption warnings."""
        n = 0
        for n, ex in enumerate(examples, 1):  # noqa: B007  n: the count, read after the loop
            yield ex
        skipped = self.__dict__.pop("_skipped", [])
        if skipped:
            logging.warning(
                "%s/%s:%s: skipped %d image(s) over the pixel cap (not decoded): %s",
                self.name,
                self.builder_config.name,
                split,
                len(skipped),
                "; ".join(skipped[:5]) + (" ..." if len(skipped) > 5 else ""),
            )
        corrupt = self.__dict__.pop("_corrupt", [])
        if corrupt:
            logging.warning(
                "%s/%s:%s: %d of %d images are corrupt JPEGs that decode with libjpeg warnings (kept; check them): %s",
                self.name,
                self.builder_config.name,
                split,
                len(corrupt),
                n,
                "; ".join(corrupt[:5]) + (" ..." if len(corrupt) > 5 else ""),
            )
        else:
            logging.info("%s/%s:%s: %d examples, no corrupt image", self.name, self.builder_config.name, split, n)
