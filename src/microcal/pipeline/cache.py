"""The on-disk cache of marker detections, keyed by the image bytes, so a
later command (a new process: ``microcal evaluate`` after ``microcal
calibrate``, a second ``evaluate``) does not detect the same image again.

An entry is the image's :class:`~microcal.detect.markerset.MarkerSet` in the
markers JSON of ``microcal detect``.  Its key is the SHA-256 of the image
file's bytes, of the target (its full description) and of the source code of
the detector (``microcal/detect`` and ``microcal/targets``), so an edited
image, another target or another detector never reads a stale entry.  The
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
from microcal.detect.markerset import MarkerSet
from microcal.io import write_json

__all__ = ["CACHE_ENV", "cache_dir", "marker_key", "load_markers", "store_markers"]

#: Environment variable naming the cache folder (``off`` disables the cache).
CACHE_ENV = "MICROCAL_CACHE_DIR"
#: Bumped when the entry format changes.
_FORMAT = 1
_CODE_KEY: list[str] = []
_TARGET_KEYS: dict[int, tuple[object, str]] = {}


def cache_dir() -> Path | None:
    """The cache folder, or None when ``MICROCAL_CACHE_DIR`` is ``off`` (or empty)."""
    v = os.environ.get(CACHE_ENV)
    if v is not None:
        return None if v.strip().lower() in ("", "off", "0", "none", "false") else Path(v)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "microcal" / "markers"


def _code_key() -> str:
    """SHA-256 of the detector's source (detect/ and targets/), once per process."""
    if not _CODE_KEY:
        h = hashlib.sha256(f"microcal {__version__} format {_FORMAT}".encode())
        root = Path(__file__).resolve().parents[1]
        for sub in ("detect", "targets"):
            for f in sorted((root / sub).glob("*.py")):
                h.update(f.name.encode())
                h.update(f.read_bytes())
        _CODE_KEY.append(h.hexdigest())
    return _CODE_KEY[0]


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


def load_markers(key: str | None, name: str):
    """``(MarkerSet, image_size)`` of a cached detection, or None (no entry,
    cache off, or an unreadable entry, which is then detected again)."""
    if key is None:
        return None
    try:
        with open(_entry(key), encoding="utf-8") as fh:
            d = json.load(fh)
        if d.get("format") != _FORMAT or d.get("key") != key:
            return None
        ms = MarkerSet.from_dict(d["markers"])
        size = tuple(int(v) for v in d["image_size"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return replace(ms, path=name), size


def store_markers(key: str | None, markers: MarkerSet, image_size) -> bool:
    """Write one detection to the cache (atomically); False if it could not be written."""
    if key is None:
        return False
    entry = {"format": _FORMAT, "key": key, "image_size": [int(v) for v in image_size],
             "markers": markers.to_dict()}
    try:
        write_json(_entry(key), entry, indent=None)
    except (OSError, ValueError):
        return False
    return True
