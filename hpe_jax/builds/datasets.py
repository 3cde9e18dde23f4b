"""Datasets by name (:class:`~hpe_jax.data.refs.DatasetRef`): the registry (``data_builders.<builder>``)
and build-on-first-use. :func:`open_source` opens a split as a random-access source, building it first
when needed (the synthetic builders always can; the real ones need their manual download).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib
import json
import logging
import os
import shutil
import sys
from pathlib import Path

import tensorflow_datasets as tfds
from tensorflow_datasets.core import hashing

from hpe_jax.core.fsutil import is_disk_full, read_json, remove_matching, write_json_atomic
from hpe_jax.core.locks import locked
from hpe_jax.core.paths import default_data_dir, manual_dir_for
from hpe_jax.data.errors import DataError
from hpe_jax.data.occluder_source import library_dir, library_identity, pastes_on_real_faces
from hpe_jax.data.pipeline import Source, SubsetSource
from hpe_jax.data.refs import SYNTHETIC_BUILDERS, DatasetRef, as_ref


class _QuietTfdsChecks(logging.Filter):
    """Drops TFDS's warning about a version folder without ``dataset_info.json``: TFDS checks for prepared
    variants while a build is writing one (and before the first build), so it is noise, printed twice per
    build; everything else TFDS logs passes."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not (
            record.msg == "Variant folder %s has no %s" and record.args and str(record.args[-1]) == "dataset_info.json"
        )


logging.getLogger("absl").addFilter(_QuietTfdsChecks())
# ---------------------------------------------------------------------------------------------------
# The registry and build-on-first-use.


@dataclasses.dataclass
class TfdsSource:
    """A split of a built TFDS dataset, read through ``tfds.data_source`` (array_record, no TF).

    ``shards``: ``(file, examples)`` of the split in order, so that a damaged record is one
    :class:`DataError` naming its file (array_record's own error names only a byte offset)."""

    data_source: object
    name: str
    builder_info: dict
    shards: tuple[tuple[str, int], ...] = ()

    def __len__(self):
        return len(self.data_source)

    def __getitem__(self, index):
        try:
            return self.data_source[int(index)]
        except (RuntimeError, OSError, ValueError) as e:  # array_record's damaged-file errors
            raise DataError(
                f"{self.shard_of(int(index))}: damaged record of {self.name} example {int(index)} "
                f"({str(e).splitlines()[0][:200]}); delete {Path(self.shard_of(int(index))).parent} "
                "to rebuild the dataset"
            ) from None

    def shard_of(self, index: int) -> str:
        """The file that holds example ``index`` (the split's folder if the shards are unknown)."""
        start = 0
        for f, n in self.shards:
            if index < start + n:
                return f
            start += n
        return self.shards[-1][0] if self.shards else self.name


@dataclasses.dataclass
class RenderedSource:
    """The first ``n`` examples of an unbuilt synthetic split, rendered one at a time when read: the same
    examples, in the same order, as the first ``n`` of the built split (TFDS writes a split in the order of
    its keys' salted hashes, :class:`tensorflow_datasets.core.hashing.Hasher`), without building the rest."""

    builder: object
    ref: DatasetRef
    n: int

    def __post_init__(self):
        size = self.builder._split_sizes()[self.ref.split]
        hasher = hashing.Hasher(self.ref.split)
        self.indices = sorted(range(size), key=hasher.hash_key)[: self.n]
        self.library = self.builder._library() if self.builder.builder_config.occluded else None
        self.name = f"{self.ref}[:{len(self.indices)}]"

    def __len__(self):
        return len(self.indices)

    def __getitem__(self, index):
        example = self.builder.example(self.ref.split, self.indices[int(index)], self.library)
        features = self.builder.info.features
        return features.deserialize_example_np(features.serialize_example(example))


def builder_module(builder: str):
    try:
        return importlib.import_module(f"data_builders.{builder}.{builder}_dataset_builder")
    except ModuleNotFoundError as e:
        if e.name and e.name.startswith("data_builders"):
            raise DataError(f"unknown dataset builder {builder!r}: no module data_builders.{builder}") from None
        raise


SOURCE_RECORD = "hpe_source.json"  # beside a built real dataset: what its manual directory held


HASH_CACHE = ".hpe_file_hashes.json"  # in a data dir: file sha256s by (path, size, mtime, inode, ctime)


def stat_key(stat: os.stat_result) -> list[int]:
    """What a cached hash of a file is valid for: its size, mtime, device, inode and ctime. ``mv`` of two files
    of one size and mtime (as an archive unpacks them) keeps the first two but changes the inode, and any
    write, rename or ``touch -r`` changes the ctime, which no tool sets back."""
    return [stat.st_size, stat.st_mtime_ns, stat.st_dev, stat.st_ino, stat.st_ctime_ns]


def file_digest(path: Path, stat: os.stat_result, cache: dict) -> str:
    """sha256 of a file's bytes, from ``cache`` while its :func:`stat_key` is the same (else read again)."""
    key = f"{path.absolute()}"
    hit = cache.get(key)
    if isinstance(hit, list) and len(hit) == 2 and hit[0] == stat_key(stat):
        return hit[1]
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    cache[key] = [stat_key(stat), h.hexdigest()]
    return cache[key][1]


def _walk_files(root: Path):
    """``(relative name, path, stat)`` of every file under ``root``, symlinks followed, sorted; a folder seen
    twice (a symlink loop) is walked once. A name that is not UTF-8, or a link that cannot be followed, is one
    :class:`DataError` naming the path."""
    seen = set()
    for dirpath, dirnames, filenames in os.walk(root, followlinks=True):
        real = os.path.realpath(dirpath)
        if real in seen:
            dirnames[:] = []
            continue
        seen.add(real)
        dirnames.sort()
        for name in sorted(filenames):
            f = Path(dirpath) / name
            rel = f.relative_to(root).as_posix()
            try:
                rel.encode("utf-8")
            except UnicodeEncodeError:
                raise DataError(
                    f"{os.fsencode(f)!r}: the file name is not valid UTF-8; rename it (or move it out of {root})"
                ) from None
            try:
                st = f.stat()
            except OSError as e:  # ELOOP (a link to itself), a dangling link
                raise DataError(f"{f}: cannot be read ({e.strerror}); remove it or fix the link") from None
            yield rel, f, st


def source_fingerprint(manual_dir, cache_file=None) -> dict:
    """What a manual directory holds: the number of files, their total size and a sha256 over (relative path,
    size, sha256 of the bytes) of each, so that a file replaced by another of the same size counts as a
    change. The files' hashes are cached in ``cache_file`` by path and :func:`stat_key`: a check of an
    unchanged directory reads no file, a file moved or rewritten is read again. A build records the
    fingerprint; a later use compares (:func:`ensure_built`)."""
    root = Path(manual_dir)
    cache = (read_json(cache_file) or {}) if cache_file else {}
    cache = cache if isinstance(cache, dict) else {}
    before = len(cache), dict(cache)
    h, n, total = hashlib.sha256(), 0, 0
    for rel, f, st in _walk_files(root):
        h.update(f"{rel}\0{st.st_size}\0{file_digest(f, st, cache)}\n".encode())
        n, total = n + 1, total + st.st_size
    if cache_file and (len(cache), cache) != before:
        try:
            write_json_atomic(cache_file, cache)
        except OSError:  # a read-only data dir: hashing again next time is all it costs
            pass
    return {
        "manual_dir": str(root.absolute()),
        "files": n,
        "bytes": total,
        "sha256": h.hexdigest(),
        "content": True,
    }


def _describe_source(fp: dict) -> str:
    return f"{fp['files']} files, {fp['bytes'] / 1e6:.1f} MB"


def build_record(manual_dir, pasted: bool, library: str | None, cache_file=None) -> dict:
    """What a real dataset is built from: its manual directory and, where occluders are pasted at build
    time, the occluder library (a dir or None, the synthetic one: :func:`library_identity`)."""
    return {**source_fingerprint(manual_dir, cache_file), **(library_identity(library) if pasted else {})}


def source_changed(builder, manual_dir, pasted: bool, library: str | None, cache_file=None) -> str | None:
    """Why a prepared real dataset no longer matches its manual directory (or, ``pasted``, its occluder
    library), or None when it does (or when nothing can be compared: no record, e.g. a ``tfds build``
    from the command line, or no manual dir)."""
    record = Path(builder.data_dir) / SOURCE_RECORD
    if manual_dir is None or not record.is_file():
        return None
    try:
        built = json.loads(record.read_text())
    except (OSError, ValueError):
        return f"{record} is damaged"
    now = build_record(manual_dir, pasted, library, cache_file)
    if pasted and "occluder_library" in built and built["occluder_library"] != now["occluder_library"]:
        return (
            f"its occluders were pasted from {built['occluder_library']}; this run pastes from "
            f"{now['occluder_library']}"
        )
    if built.get("sha256") == now["sha256"]:
        return None
    if not built.get("content"):
        return "it was recorded by an older hpe_jax without the files' content hashes, so it is checked by a rebuild"
    return (
        f"its manual directory changed since it was built ({_describe_source(built)} in "
        f"{built.get('manual_dir')} then; {_describe_source(now)} in {now['manual_dir']} now)"
    )


def ensure_built(ref: DatasetRef, data_dir, *, build: bool = True, manual_dir=None, out=None, occluder_library=None):
    """The TFDS builder of ``ref``, built into ``data_dir`` if it is not yet (synthetic: always possible).

    A real dataset records what its manual directory held when it was built; if that has changed (the
    120-image sample replaced by the full release, say), it is rebuilt, with one line saying why.
    ``occluder_library``: where a set that pastes occluders takes them (a dir, or ``"synthetic"`` / None: the
    synthetic default library; a command resolves it: :func:`~hpe_jax.data.occluder_source.resolve_library`),
    given to the builder's constructor and recorded with the build (another library rebuilds the set)."""
    say = out or (lambda msg: print(msg, file=sys.stderr, flush=True))
    mod = builder_module(ref.builder)
    check_file_format(mod.Builder, ref, data_dir)
    pasted = pastes_on_real_faces(ref)
    library = library_dir(occluder_library) if pasted else None
    make = functools.partial(
        mod.Builder,
        data_dir=str(data_dir),
        config=ref.config,
        file_format="array_record",
        **({"occluder_library": library} if pasted else {}),  # the builders that paste take it (QuietBuild)
    )
    try:
        builder = make()
    except ValueError as e:
        raise DataError(f"{ref}: {e}") from None
    real = ref.builder not in SYNTHETIC_BUILDERS
    if real:
        manual_dir = Path(manual_dir) if manual_dir else manual_dir_for(ref.builder)
    prepared = (
        builder.is_prepared()
        if hasattr(builder, "is_prepared")
        else Path(builder.data_dir).joinpath("dataset_info.json").exists()
    )
    hashes = Path(data_dir) / HASH_CACHE
    stale = source_changed(builder, manual_dir, pasted, library, hashes) if prepared and real else None
    if prepared and stale is None:
        return builder
    if not build:
        raise DataError(f"{ref}: not built in {data_dir}" if not prepared else f"{ref}: {stale}; rebuild it")
    if real:
        if manual_dir is None:
            instructions = getattr(mod.Builder, "MANUAL_DOWNLOAD_INSTRUCTIONS", "")
            raise DataError(
                f"{ref}: the dataset must be downloaded by hand and is not built in {data_dir}. "
                f"Put the files in $HPE_MANUAL_DIR/{ref.builder}/ (or ~/tensorflow_datasets/downloads/manual/"
                f"{ref.builder}/).\n{instructions.strip()}"
            )
        cfg = tfds.download.DownloadConfig(manual_dir=str(manual_dir))
    else:
        cfg = None
    # One build per dataset at a time: a second job waits, then reuses what the first one built.
    with locked(Path(data_dir) / f".{ref.builder}-{ref.config}.build.lock", f"the build of {ref.tfds_name}"):
        builder = make()
        stale = source_changed(builder, manual_dir, pasted, library, hashes) if real and builder.is_prepared() else None
        if stale is not None:  # a derived copy of a source that is gone: rebuilt from the new one
            say(f"rebuilding {ref.tfds_name}: {stale}")
            shutil.rmtree(builder.data_dir)
            builder = make()
        if not builder.is_prepared():
            remove_matching(Path(builder.data_dir).parent, "incomplete.*")  # left by killed builds
            fingerprint = build_record(manual_dir, pasted, library, hashes) if real else None
            try:
                builder.download_and_prepare(download_config=cfg)
            except Exception as e:
                if not is_disk_full(e):
                    raise
                remove_matching(Path(builder.data_dir).parent, "incomplete.*")  # nothing half-built stays
                free = shutil.disk_usage(data_dir).free / 1e6
                raise DataError(
                    f"{data_dir}: disk full while building {ref.tfds_name} ({free:.0f} MB free); free some space "
                    "(or give another --data-dir) and rerun"
                ) from None
            if fingerprint is not None:
                (Path(builder.data_dir) / SOURCE_RECORD).write_text(json.dumps(fingerprint, indent=1))
            say(f"built {ref.tfds_name} in {builder.data_dir}")
    return builder


def check_raw_present(specs, data_dir) -> None:
    """Every raw real dataset among ``specs`` (not synthetic, not an official pre-cropped set) is built in
    ``data_dir`` or has its download in its manual directory; else one :class:`DataError` naming every missing
    one and where it goes (not the first set's build instructions alone)."""
    missing = []
    for spec in dict.fromkeys(str(s) for s in specs):
        ref = DatasetRef.parse(spec)
        if ref.builder in SYNTHETIC_BUILDERS or (ref.config or "").startswith("official"):
            continue
        if manual_dir_for(ref.builder) is not None:
            continue
        builder = builder_module(ref.builder).Builder(data_dir=str(data_dir), config=ref.config)
        if not Path(builder.data_dir).joinpath("dataset_info.json").exists():
            release = getattr(builder, "FOLDER", "") or ref.builder
            missing.append(f"{ref} ({release}/ or its archive in $HPE_MANUAL_DIR/{ref.builder}/)")
    if missing:
        raise DataError(
            f"{len(missing)} dataset(s) must be downloaded by hand and are not built in {data_dir}: "
            + "; ".join(missing)
            + " (docs/datasets.md says where each comes from)"
        )


def rendered_source(ref: DatasetRef, data_dir, n: int) -> RenderedSource | None:
    """A :class:`RenderedSource` of ``ref``'s first ``n``, or None where the set is built (or ``n`` covers
    it): reading the build is faster then."""
    mod = builder_module(ref.builder)
    try:
        builder = mod.Builder(data_dir=str(data_dir), config=ref.config, file_format="array_record")
    except ValueError as e:
        raise DataError(f"{ref}: {e}") from None
    sizes = builder._split_sizes()
    if ref.split not in sizes:
        raise DataError(f"{ref}: no split {ref.split!r} (has {sorted(sizes)})")
    if builder.is_prepared() or n >= sizes[ref.split]:
        return None
    return RenderedSource(builder, ref, n)


def show_build_progress(enabled: bool) -> None:
    """TFDS's own progress bars (those of dataset builds) on or off; TFDS keeps this switch per process."""
    tfds.display_progress_bar(enabled)


def check_file_format(builder_cls, ref: DatasetRef, data_dir) -> None:
    """A DataError if ``ref`` is prepared in ``data_dir`` in another format than array_record.

    ``tfds build`` writes tfrecord by default, which ``tfds.data_source`` cannot read (and TFDS refuses to
    open it as array_record: "File format is already set to ...").
    """
    folder = Path(data_dir) / ref.builder / ref.config / str(builder_cls.VERSION)
    info = folder / "dataset_info.json"
    fmt = json.loads(info.read_text()).get("fileFormat", "array_record") if info.exists() else "array_record"
    if fmt.lower().replace("_", "") != "arrayrecord":
        raise DataError(
            f"{ref}: {folder} was built as {fmt}; rebuild with --file_format array_record (after deleting that folder)"
        )


def open_source(
    spec: str | DatasetRef,
    data_dir=None,
    *,
    build: bool = True,
    max_examples: int | None = None,
    occluder_library: str | None = None,
    manual_dir=None,
    build_all: bool = True,
) -> Source:
    """Open ``builder/config:split`` as a random-access source (building it first if needed, from
    ``manual_dir`` or the default one, pasting from ``occluder_library``: :func:`ensure_built`).

    ``build_all=False`` with ``max_examples``: an unbuilt synthetic set is not built; its first
    ``max_examples`` are rendered when read (:class:`RenderedSource`, the same examples)."""
    ref = as_ref(spec)
    data_dir = Path(data_dir) if data_dir else default_data_dir()
    if not build_all and max_examples is not None and ref.builder in SYNTHETIC_BUILDERS:
        rendered = rendered_source(ref, data_dir, int(max_examples))
        if rendered is not None:
            return rendered
    builder = ensure_built(ref, data_dir, build=build, manual_dir=manual_dir, occluder_library=occluder_library)
    splits = builder.info.splits
    if ref.split not in splits:
        raise DataError(f"{ref}: no split {ref.split!r} (has {sorted(splits.keys())})")
    ds = tfds.data_source(ref.tfds_name, split=ref.split, data_dir=str(data_dir))
    info = {"name": builder.info.name, "config": ref.config, "version": str(builder.info.version), "split": ref.split}
    split = splits[ref.split]
    shards = tuple(zip((str(f) for f in split.filepaths), (int(n) for n in split.shard_lengths)))
    src: Source = TfdsSource(ds, str(ref), info, shards)
    if max_examples is not None:
        src = SubsetSource(src, int(max_examples))
    return src
