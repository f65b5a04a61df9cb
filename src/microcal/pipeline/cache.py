"""The on-disk cache of marker detections and correspondences, keyed by the
image bytes, so a later command (a new process: ``microcal evaluate`` after
``microcal calibrate``, a second ``evaluate``) does not detect or assign the
same image again.

A detection entry is the image's :class:`~microcal.detect.markerset.MarkerSet`
in the markers JSON of ``microcal detect``; its key is the SHA-256 of the
image file's bytes, of the target (its full description) and of the source
code of the detector (``microcal/detect`` and ``microcal/targets``), so an
edited image, another target or another detector never reads a stale entry.
A correspondence entry (the image's
:class:`~microcal.camera.observations.Correspondences` and pre-correction, as
in the ``microcal correspond`` file) adds the source of
``microcal/correspond`` to that key; only an image assigned on its own is
kept (one that borrows the field's orientation from the others is not).  The
cache lives in ``$MICROCAL_CACHE_DIR`` (default
``$XDG_CACHE_HOME/microcal/markers``, else ``~/.cache/microcal/markers``);
``MICROCAL_CACHE_DIR=off`` turns it off.  Nothing in the dataset folder is
written.  A cache that cannot be written (read-only disk) costs only time: the
image is detected as without it.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import replace
from pathlib import Path

from microcal import __version__
from microcal.camera.observations import Correspondences
from microcal.detect.markerset import MarkerSet
from microcal.errors import MicrocalError
from microcal.io import write_json

__all__ = ["CACHE_ENV", "cache_dir", "marker_key", "load_markers", "store_markers", "correspondence_key",
           "load_correspondences", "store_correspondences"]

#: Environment variable naming the cache folder (``off`` disables the cache).
CACHE_ENV = "MICROCAL_CACHE_DIR"
#: Bumped when the entry format changes.
_FORMAT = 1
_CODE_KEYS: dict[tuple, str] = {}
_TARGET_KEYS: dict[int, tuple[object, str]] = {}


def cache_dir() -> Path | None:
    """The cache folder, or None when ``MICROCAL_CACHE_DIR`` is ``off`` (or empty)."""
    v = os.environ.get(CACHE_ENV)
    if v is not None:
        return None if v.strip().lower() in ("", "off", "0", "none", "false") else Path(v)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "microcal" / "markers"


def _code_key(subs=("detect", "targets")) -> str:
    """SHA-256 of the source of the packages ``subs``, once per process."""
    if subs not in _CODE_KEYS:
        h = hashlib.sha256(f"microcal {__version__} format {_FORMAT}".encode())
        root = Path(__file__).resolve().parents[1]
        for sub in subs:
            for f in sorted((root / sub).glob("*.py")):
                h.update(f"{sub}/{f.name}".encode())
                h.update(f.read_bytes())
        _CODE_KEYS[subs] = h.hexdigest()
    return _CODE_KEYS[subs]


def _target_key(target) -> str:
    """SHA-256 of the target's full description (kept per target object)."""
    hit = _TARGET_KEYS.get(id(target))
    if hit is not None and hit[0] is target:
        return hit[1]
    if hasattr(target, "to_dict"):
        d = target.to_dict()
    else:
        d = {"repr": repr(target)}
    text = json.dumps(d, sort_keys=True, default=str)
    key = hashlib.sha256(f"{type(target).__name__}\n{text}".encode()).hexdigest()
    if len(_TARGET_KEYS) > 64:
        _TARGET_KEYS.clear()
    _TARGET_KEYS[id(target)] = (target, key)
    return key


def marker_key(image_path, target) -> str | None:
    """The cache key of an image file and a target, or None when the cache is
    off or the file cannot be read (its reader then reports why)."""
    if cache_dir() is None:
        return None
    h = hashlib.sha256()
    try:
        with open(image_path, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    except OSError:
        return None
    h.update(_target_key(target).encode())
    h.update(_code_key().encode())
    return h.hexdigest()


def _entry(key: str) -> Path:
    return cache_dir() / key[:2] / f"{key}.json"


def _load(key: str | None) -> dict | None:
    """The entry of ``key``, or None (no entry, cache off, unreadable entry)."""
    if key is None:
        return None
    try:
        with open(_entry(key), encoding="utf-8") as fh:
            d = json.load(fh)
    except (OSError, ValueError):
        return None
    return d if isinstance(d, dict) and d.get("format") == _FORMAT and d.get("key") == key else None


def _store(key: str | None, entry: dict) -> bool:
    """Write one entry atomically; False if it could not be written."""
    if key is None:
        return False
    try:
        write_json(_entry(key), {"format": _FORMAT, "key": key, **entry}, indent=None)
    except (OSError, ValueError):
        return False
    return True


def load_markers(key: str | None, name: str):
    """``(MarkerSet, image_size)`` of a cached detection, or None (no entry,
    cache off, or an unreadable entry, which is then detected again)."""
    d = _load(key)
    if d is None:
        return None
    try:
        ms = MarkerSet.from_dict(d["markers"])
        size = tuple(int(v) for v in d["image_size"])
    except (ValueError, KeyError, TypeError):
        return None
    return replace(ms, path=name), size


def store_markers(key: str | None, markers: MarkerSet, image_size) -> bool:
    """Write one detection to the cache; False if it could not be written."""
    return _store(key, {"image_size": [int(v) for v in image_size], "markers": markers.to_dict()})


def correspondence_key(marker_key_: str | None) -> str | None:
    """The key of the correspondences made from a cached detection's image."""
    if marker_key_ is None:
        return None
    return hashlib.sha256((marker_key_ + _code_key(("correspond", "camera"))).encode()).hexdigest()


def load_correspondences(key: str | None):
    """``(Correspondences, pre-correction dict or None)`` of a cached
    assignment, or None."""
    d = _load(key)
    if d is None:
        return None
    try:
        return Correspondences.from_dict(d["correspondences"]), d.get("precorrection")
    except (KeyError, MicrocalError):
        return None


def store_correspondences(key: str | None, corr: Correspondences, precorrection) -> bool:
    """Write one image's correspondences (and its pre-correction) to the cache."""
    pc = precorrection.to_dict() if precorrection is not None else None
    return _store(key, {"correspondences": corr.to_dict(), "precorrection": pc})
