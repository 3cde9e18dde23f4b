"""Occluder library: a directory of RGBA PNG cut-outs plus one JSON manifest.

Layout::

    LIBRARY_DIR/
      manifest.json          {"format": "hpe_jax.occluder_library", "version": 1,
                              "source": {...}, "content_hash": sha256 over the entries,
                              "occluders": [{"name", "file", "kind", "sha256", "width", "height",
                                             "pixel_count", "meta": {...}}, ...]}
      <name>.png             RGBA, alpha 255 on the occluder, 0 elsewhere

``meta`` is free-form per occluder (source recording, frame, box, depth statistics, ...). Libraries
are written atomically: everything goes to a temporary sibling directory that is renamed into place
only when complete, so an interrupted write leaves no library that looks complete.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import cv2
import numpy as np

from hpe_jax.core.fsutil import atomic_directory

FORMAT = "hpe_jax.occluder_library"
VERSION = 1
MANIFEST = "manifest.json"


class LibraryError(ValueError):
    """An occluder library that is missing, incomplete or inconsistent."""


@dataclasses.dataclass
class Occluder:
    """One cut-out occluder: ``rgba`` is HxWx4 uint8 (RGB order), alpha > 0 on the object."""

    name: str
    kind: str
    rgba: np.ndarray
    meta: dict = dataclasses.field(default_factory=dict)

    @property
    def pixel_count(self) -> int:
        return int((self.rgba[..., 3] > 0).sum())


@dataclasses.dataclass
class OccluderLibrary:
    path: Path | None
    occluders: list[Occluder]
    source: dict
    content_hash: str

    def __len__(self) -> int:
        return len(self.occluders)

    def kinds(self) -> list[str]:
        return sorted({o.kind for o in self.occluders})

    def of_kind(self, kind: str) -> list[Occluder]:
        out = [o for o in self.occluders if o.kind == kind]
        if not out:
            raise LibraryError(f"occluder library {self.path}: no occluder of kind {kind!r} (kinds: {self.kinds()})")
        return out


def _png_bytes(rgba: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
    if not ok:
        raise LibraryError("could not encode occluder PNG")
    return buf.tobytes()


def _content_hash(entries: list[dict]) -> str:
    h = hashlib.sha256()
    for e in entries:
        h.update(e["name"].encode())
        h.update(e["sha256"].encode())
    return h.hexdigest()


def write_library(out_dir, occluders: list[Occluder], source: dict | None = None, overwrite: bool = False) -> Path:
    """Write ``occluders`` as a library at ``out_dir`` atomically and return the path."""
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise LibraryError(f"{out_dir} already exists (pass overwrite=True / --overwrite to replace it)")
    names = [o.name for o in occluders]
    if len(set(names)) != len(names):
        raise LibraryError("occluder names must be unique")
    with atomic_directory(out_dir) as tmp:
        entries = []
        for o in occluders:
            rgba = np.asarray(o.rgba)
            if rgba.ndim != 3 or rgba.shape[2] != 4 or rgba.dtype != np.uint8:
                raise LibraryError(f"occluder {o.name!r}: rgba must be HxWx4 uint8, got {rgba.shape} {rgba.dtype}")
            if not (rgba[..., 3] > 0).any():
                raise LibraryError(f"occluder {o.name!r} has no opaque pixel")
            data = _png_bytes(rgba)
            fname = f"{o.name}.png"
            (tmp / fname).write_bytes(data)
            entries.append(
                {
                    "name": o.name,
                    "file": fname,
                    "kind": o.kind,
                    "sha256": hashlib.sha256(data).hexdigest(),
                    "width": int(rgba.shape[1]),
                    "height": int(rgba.shape[0]),
                    "pixel_count": o.pixel_count,
                    "meta": o.meta,
                }
            )
        manifest = {
            "format": FORMAT,
            "version": VERSION,
            "source": source or {},
            "content_hash": _content_hash(entries),
            "occluders": entries,
        }
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True, default=_json_default))
    return out_dir


def _json_default(x):
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def load_library(path, verify: bool = True) -> OccluderLibrary:
    """Read a library written by :func:`write_library`; ``verify`` checks every file's sha256."""
    path = Path(path)
    mpath = path / MANIFEST
    if not mpath.is_file():
        raise LibraryError(f"{path}: not an occluder library (no {MANIFEST})")
    try:
        manifest = json.loads(mpath.read_text())
    except json.JSONDecodeError as e:
        raise LibraryError(f"{mpath}: invalid JSON ({e})") from e
    if manifest.get("format") != FORMAT or manifest.get("version") != VERSION:
        raise LibraryError(
            f"{mpath}: format {manifest.get('format')!r} v{manifest.get('version')!r}, expected {FORMAT!r} v{VERSION}"
        )
    occluders = []
    for e in manifest["occluders"]:
        f = path / e["file"]
        if not f.is_file():
            raise LibraryError(f"{f}: listed in {mpath} but missing")
        data = f.read_bytes()
        if verify and hashlib.sha256(data).hexdigest() != e["sha256"]:
            raise LibraryError(f"{f}: sha256 does not match the manifest (file changed or corrupt)")
        bgra = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if bgra is None or bgra.ndim != 3 or bgra.shape[2] != 4:
            raise LibraryError(f"{f}: not an RGBA PNG")
        occluders.append(Occluder(e["name"], e["kind"], cv2.cvtColor(bgra, cv2.COLOR_BGRA2RGBA), e.get("meta", {})))
    if verify and _content_hash(manifest["occluders"]) != manifest["content_hash"]:
        raise LibraryError(f"{mpath}: content_hash does not match its entries")
    return OccluderLibrary(path, occluders, manifest.get("source", {}), manifest["content_hash"])
