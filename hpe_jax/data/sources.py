"""Helpers shared by the real-dataset TFDS builders (300W-LP, AFLW2000-3D, BIWI, Pandora).

* Finding the release in TFDS's manual directory, whether the user put the official archive there
  (read in place for ``.zip``, extracted once for ``.tgz``) or its extracted folder.
* Checking encoded images (truncated / corrupt JPEG or PNG -> one error naming the file).
* The configs every builder shares (``clean``, ``occluded``, ``spoon_level_1..6``) and the one
  occlusion step, :func:`occlude`, which wraps ``hpe_jax.occlusion.superimpose``.

Occluded examples are re-encoded as JPEG quality 95 (:data:`OCCLUDED_JPEG_QUALITY`); clean examples
keep the release's file bytes unchanged.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import shutil
import tarfile
import tempfile
import zipfile
from pathlib import Path, PurePosixPath
from typing import Callable, Iterable

import cv2
import numpy as np
import tensorflow_datasets as tfds

OCCLUDED_JPEG_QUALITY = 95
OCCLUDER_LIBRARY_ENV = "HPE_OCCLUDER_LIBRARY"
NUM_SPOON_LEVELS = 6


class SourceError(ValueError):
    """A manual-download source that is missing, incomplete or corrupt (the message names the file)."""


# ----------------------------------------------------------------------------------------------
# File trees: an extracted folder or a zip archive read in place, behind one small interface.
# ----------------------------------------------------------------------------------------------


class FileTree:
    """Read-only view of a release: relative POSIX paths -> bytes."""

    def files(self) -> list[str]:
        raise NotImplementedError

    def read(self, rel: str) -> bytes:
        raise NotImplementedError

    def describe(self, rel: str) -> str:
        """Where ``rel`` lives, for error messages."""
        raise NotImplementedError


class DirTree(FileTree):
    def __init__(self, root):
        self.root = Path(root)

    def files(self) -> list[str]:
        return sorted(p.relative_to(self.root).as_posix() for p in self.root.rglob("*") if p.is_file())

    def read(self, rel: str) -> bytes:
        path = self.root / rel
        try:
            return path.read_bytes()
        except OSError as e:
            raise SourceError(f"{path}: cannot read ({e})") from e

    def describe(self, rel: str) -> str:
        return str(self.root / rel)


class ZipTree(FileTree):
    """A zip archive read member by member (no extraction: 300W-LP's zip is ~3 GB)."""

    def __init__(self, path):
        self.path = Path(path)
        try:
            self._zip = zipfile.ZipFile(self.path)
        except (zipfile.BadZipFile, OSError) as e:
            raise SourceError(f"{self.path}: not a readable zip archive ({e})") from e

    def files(self) -> list[str]:
        return sorted(i.filename for i in self._zip.infolist() if not i.is_dir())

    def read(self, rel: str) -> bytes:
        try:
            return self._zip.read(rel)
        except (KeyError, zipfile.BadZipFile, OSError, EOFError) as e:
            raise SourceError(f"{self.describe(rel)}: cannot read from the archive ({e})") from e

    def describe(self, rel: str) -> str:
        return f"{self.path}:{rel}"


class SubTree(FileTree):
    """The part of another tree under ``prefix`` (e.g. ``AFLW2000/`` inside the zip)."""

    def __init__(self, tree: FileTree, prefix: str):
        self.tree = tree
        self.prefix = prefix.strip("/") + "/" if prefix.strip("/") else ""

    def files(self) -> list[str]:
        n = len(self.prefix)
        return [f[n:] for f in self.tree.files() if f.startswith(self.prefix)]

    def read(self, rel: str) -> bytes:
        return self.tree.read(self.prefix + rel)

    def describe(self, rel: str) -> str:
        return self.tree.describe(self.prefix + rel)


def find_prefix(tree: FileTree, folder_name: str, max_depth: int = 3) -> str | None:
    """The shallowest ``.../<folder_name>/`` prefix in ``tree`` ("" if the tree IS that folder)."""
    best = None
    for f in tree.files():
        parts = PurePosixPath(f).parts[:-1]
        for i, part in enumerate(parts[:max_depth]):
            if part == folder_name:
                prefix = "/".join(parts[: i + 1])
                if best is None or prefix.count("/") < best.count("/"):
                    best = prefix
                break
    return best


def manual_dir_of(dl_manager, builder_name: str, instructions: str) -> Path:
    """``dl_manager.manual_dir`` with one clear error naming the directory when it is missing/empty."""
    raw = getattr(dl_manager, "_manual_dir", None)
    try:
        return Path(os.fspath(dl_manager.manual_dir))
    except AssertionError as e:
        raise SourceError(
            f"{builder_name}: manual directory {raw} does not exist or is empty. Put the release there as "
            f"described in {builder_name}'s MANUAL_DOWNLOAD_INSTRUCTIONS (pass it with "
            f"DownloadConfig(manual_dir=...) or `tfds build --manual_dir=...`):\n{instructions}"
        ) from e


def open_release(
    manual_dir,
    *,
    folder_name: str,
    archive_names: Iterable[str],
    builder_name: str,
    instructions: str,
    extract_dir=None,
) -> FileTree:
    """The release's ``folder_name`` folder as a :class:`FileTree`.

    Looks in ``manual_dir`` for, in order: the extracted folder (at any depth up to 3, or
    ``manual_dir`` itself named ``folder_name``), then one of ``archive_names`` (``.zip`` read in place;
    ``.tgz`` / ``.tar.gz`` extracted once into ``extract_dir``).
    """
    manual_dir = Path(manual_dir)
    if not manual_dir.is_dir():
        raise SourceError(
            f"{builder_name}: manual directory {manual_dir} does not exist; see MANUAL_DOWNLOAD_INSTRUCTIONS:\n"
            f"{instructions}"
        )
    if manual_dir.name == folder_name:
        return DirTree(manual_dir)
    for depth_glob in (folder_name, f"*/{folder_name}", f"*/*/{folder_name}"):
        hits = sorted(p for p in manual_dir.glob(depth_glob) if p.is_dir())
        if hits:
            return DirTree(hits[0])
    for name in archive_names:
        archive = manual_dir / name
        if not archive.is_file():
            continue
        if name.endswith(".zip"):
            tree = ZipTree(archive)
        else:
            tree = DirTree(extract_tar_once(archive, Path(extract_dir or manual_dir.parent / "extracted")))
        prefix = find_prefix(tree, folder_name)
        if prefix is None:
            raise SourceError(f"{archive}: no {folder_name}/ folder inside the archive")
        return SubTree(tree, prefix) if prefix else tree
    raise SourceError(
        f"{builder_name}: found neither a {folder_name}/ folder nor any of {list(archive_names)} in manual "
        f"directory {manual_dir}; see MANUAL_DOWNLOAD_INSTRUCTIONS:\n{instructions}"
    )


def extract_tar_once(archive: Path, extract_root: Path) -> Path:
    """Extract ``archive`` to ``extract_root/<archive name>`` (atomically; reused when already there)."""
    dest = extract_root / archive.name.replace(".", "_")
    if dest.is_dir():
        return dest
    extract_root.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.tmp-", dir=extract_root))
    try:
        with tarfile.open(archive) as tar:
            _check_tar_members(tar, archive)
            tar.extractall(tmp)
        os.replace(tmp, dest)
    except (tarfile.TarError, OSError, EOFError) as e:
        shutil.rmtree(tmp, ignore_errors=True)
        raise SourceError(f"{archive}: cannot extract ({type(e).__name__}: {e})") from e
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return dest


def _check_tar_members(tar: tarfile.TarFile, archive: Path) -> None:
    """Refuse members that would land outside the extraction folder (absolute paths, '..', links)."""
    for m in tar.getmembers():
        parts = PurePosixPath(m.name).parts
        if m.name.startswith("/") or ".." in parts or m.issym() or m.islnk() or m.isdev():
            raise SourceError(f"{archive}: unsafe archive member {m.name!r}")


# ----------------------------------------------------------------------------------------------
# Images
# ----------------------------------------------------------------------------------------------

_JPEG_SOI, _JPEG_EOI = b"\xff\xd8", b"\xff\xd9"
_PNG_SIG, _PNG_IEND = b"\x89PNG\r\n\x1a\n", b"IEND\xaeB`\x82"


def decode_image(data: bytes, where: str) -> np.ndarray:
    """Decode JPEG/PNG bytes to HxWx3 uint8 RGB; a truncated or corrupt file raises naming ``where``.

    OpenCV decodes a truncated JPEG without failing (grey bottom rows, a warning on stderr), so the
    end-of-image marker is checked explicitly (trailing NUL/whitespace padding is tolerated).
    """
    if data.startswith(_JPEG_SOI):
        if not data.rstrip(b"\x00\r\n\t ").endswith(_JPEG_EOI):
            raise SourceError(f"{where}: truncated JPEG (no end-of-image marker)")
    elif data.startswith(_PNG_SIG):
        if _PNG_IEND not in data[-64:]:
            raise SourceError(f"{where}: truncated PNG (no IEND chunk)")
    else:
        raise SourceError(f"{where}: not a JPEG or PNG file (starts with {data[:8]!r})")
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None or bgr.size == 0:
        raise SourceError(f"{where}: corrupt image (OpenCV cannot decode it)")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def encode_jpeg(image_rgb: np.ndarray, quality: int = OCCLUDED_JPEG_QUALITY) -> bytes:
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(np.ascontiguousarray(image_rgb), cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise SourceError("could not encode JPEG")
    return buf.tobytes()


# ----------------------------------------------------------------------------------------------
# Configs and the occlusion step
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(eq=False)
class PoseConfig(tfds.core.BuilderConfig):
    """A builder config: ``occlusion`` is ``"none"``, ``"library"`` (any occluder) or ``"spoon"``.

    ``occluder_library``: a library dir (``hpe_jax.occlusion.library`` format); ``None`` means
    ``$HPE_OCCLUDER_LIBRARY`` if set, else the synthetic default library. ``seed`` is combined with each
    example's id, so the pasted occluder depends only on (config, id). ``placement``: ``"random"`` or
    ``"recorded"`` (the official generator's: ``hpe_jax.occlusion.superimpose.paste_recorded``).
    """

    occlusion: str = "none"
    spoon_level: int = 0
    occluder_library: str | None = None
    seed: int = 0
    placement: str = "random"

    @property
    def occluded(self) -> bool:
        return self.occlusion != "none"


def standard_configs(version: str, *, spoon: bool = True, occluded: bool = True) -> list[PoseConfig]:
    """``clean``, ``occluded`` and (``spoon=True``) ``spoon_level_1..6``."""
    configs = [PoseConfig(name="clean", version=version, description="release images, unchanged bytes")]
    if occluded:
        configs.append(PoseConfig(
            name="occluded", version=version, occlusion="library",
            description="one occluder from the occluder library pasted on the face box per example "
                        f"(deterministic per id); JPEG quality {OCCLUDED_JPEG_QUALITY}"))
        configs.append(PoseConfig(
            name="occluded_recorded", version=version, occlusion="library", placement="recorded",
            description="one recorded occluder frame per example (deterministic per id), kept where it was "
                        "recorded relative to the face (the official generator's placement; needs a library "
                        f"cut by hpe_jax.occlusion.extract); JPEG quality {OCCLUDED_JPEG_QUALITY}"))
    if spoon:
        for level in range(1, NUM_SPOON_LEVELS + 1):
            configs.append(PoseConfig(
                name=f"spoon_level_{level}", version=version, occlusion="spoon", spoon_level=level,
                description=f"spoon occluder at SPOON_LEVEL_SCALES[{level - 1}] of the face box; "
                            f"JPEG quality {OCCLUDED_JPEG_QUALITY}"))
    return configs


def with_occluder_library(config: PoseConfig, library_dir, name: str) -> PoseConfig:
    """A copy of ``config`` using ``library_dir`` (TFDS needs a new, distinct config ``name``)."""
    if not config.occluded:
        raise ValueError(f"config {config.name!r} is clean: an occluder library has no effect")
    return dataclasses.replace(config, name=name, occluder_library=str(library_dir))


def library_dir_for(config: PoseConfig) -> str | None:
    """The library dir a config uses: its own, else ``$HPE_OCCLUDER_LIBRARY``, else None (default)."""
    return config.occluder_library or os.environ.get(OCCLUDER_LIBRARY_ENV) or None


@functools.lru_cache(maxsize=4)
def _load_library(library_dir: str | None):
    if library_dir is None:
        from hpe_jax.synthetic.occluder_library import default_library

        return default_library()
    from hpe_jax.occlusion.library import load_library

    return load_library(library_dir)


def occluder_library_for(config: PoseConfig):
    """The (cached) ``OccluderLibrary`` an occluded config pastes from."""
    return _load_library(library_dir_for(config))


def superimpose_available() -> bool:
    """Whether the shared superimposition code and default library can be imported."""
    try:
        import hpe_jax.occlusion.superimpose  # noqa: F401
        import hpe_jax.synthetic.occluder_library  # noqa: F401
    except ImportError:
        return False
    return True


@dataclasses.dataclass
class Occluded:
    image: bytes  # JPEG, quality OCCLUDED_JPEG_QUALITY
    occluded_fraction: float
    occluder: str


def occlude(image_rgb: np.ndarray, face_box, example_id: str, config: PoseConfig) -> Occluded:
    """Paste one occluder on ``face_box`` as ``config`` says, deterministically for ``example_id``."""
    from hpe_jax.occlusion import superimpose

    library = occluder_library_for(config)
    if config.occlusion == "library":
        res = superimpose.occlude_example(image_rgb, face_box, library, example_id, config.seed,
                                          placement=config.placement)
    elif config.occlusion == "spoon":
        if not 1 <= config.spoon_level <= len(superimpose.SPOON_LEVEL_SCALES):
            raise ValueError(f"config {config.name!r}: spoon_level {config.spoon_level} out of range")
        res = superimpose.occlude_example(
            image_rgb, face_box, library, example_id, config.seed,
            kinds=["spoon"], rel_scale=superimpose.SPOON_LEVEL_SCALES[config.spoon_level - 1])
    else:
        raise ValueError(f"config {config.name!r}: unknown occlusion {config.occlusion!r}")
    return Occluded(encode_jpeg(res.image), float(res.occluded_fraction), str(res.occluder_name))


def finish_example(
    *, config: PoseConfig, id: str, image_bytes: bytes, image_rgb: np.ndarray, pose, face_box, landmarks=None
) -> dict:
    """The example in the shared layout: clean keeps the bytes, occluded configs paste an occluder."""
    from hpe_jax.data.features import make_example

    yaw, pitch, roll = (float(v) for v in pose)
    if config.occluded:
        occ = occlude(image_rgb, face_box, id, config)
        return make_example(id=id, image=occ.image, yaw=yaw, pitch=pitch, roll=roll, face_box=face_box,
                            landmarks=landmarks, occluded_fraction=occ.occluded_fraction, occluder=occ.occluder)
    return make_example(id=id, image=image_bytes, yaw=yaw, pitch=pitch, roll=roll, face_box=face_box,
                        landmarks=landmarks)


def paired_stems(files: Iterable[str], first_ext: str, second_ext: str, where: Callable[[str], str]) -> list[str]:
    """Stems (path without extension) having both ``first_ext`` and ``second_ext``; a stem with only one
    of the two raises naming the file that lacks its partner."""
    files = set(files)
    a = {f[: -len(first_ext)] for f in files if f.endswith(first_ext)}
    b = {f[: -len(second_ext)] for f in files if f.endswith(second_ext)}
    for stem in sorted(a ^ b):
        have, missing = (first_ext, second_ext) if stem in a else (second_ext, first_ext)
        raise SourceError(f"{where(stem + have)}: has no matching {missing} file")
    return sorted(a)


def build_and_read(builder_cls, data_dir, config, manual_dir) -> dict[str, list[dict]]:
    """Build ``config`` (a name or a :class:`PoseConfig`) of ``builder_cls`` from ``manual_dir`` into
    ``data_dir`` (array_record) and read every split back with ``tfds.data_source``:
    ``{split: [example, ...]}`` sorted by id (ids and occluder names as str)."""
    builder = builder_cls(data_dir=str(data_dir), config=config, file_format="array_record")
    builder.download_and_prepare(download_config=tfds.download.DownloadConfig(manual_dir=str(manual_dir)))
    name = config if isinstance(config, str) else config.name
    sources_by_split = tfds.data_source(f"{builder.name}/{name}", data_dir=str(data_dir))
    out = {}
    for split, source in sources_by_split.items():
        examples = [dict(source[i]) for i in range(len(source))]
        for ex in examples:
            ex["id"] = ex["id"].decode() if isinstance(ex["id"], bytes) else ex["id"]
            ex["occluder"] = ex["occluder"].decode() if isinstance(ex["occluder"], bytes) else ex["occluder"]
        out[split] = sorted(examples, key=lambda e: e["id"])
    return out
