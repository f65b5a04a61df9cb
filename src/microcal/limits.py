"""The resource limits every reader of user input obeys, with their defaults in one place.

A limit protects the machine from a file that asks for too much (an image
whose header claims 100 000 x 100 000 pixels, a JSON nested 100 000 deep, a
target with billions of markers).  Hitting one is an :class:`~microcal.errors.LimitError`
(exit 2) that names the limit and how to raise it: the environment variable
``MICROCAL_LIMIT_<NAME>`` (upper case) or the CLI's ``--limit name=value``.

Examples
--------
>>> from microcal import limits
>>> limits.get("max_image_pixels")
268435456
>>> with limits.raised(max_image_pixels=10):
...     limits.get("max_image_pixels")
10
>>> limits.check("max_markers", 10**9, what="target.json: markers")
Traceback (most recent call last):
...
microcal.errors.LimitError: target.json: markers: 1000000000 exceeds the limit max_markers = 2000000 (raise it with --limit max_markers=N or MICROCAL_LIMIT_MAX_MARKERS)
"""

from __future__ import annotations

import contextlib
import os
import threading

from microcal.errors import InputError, LimitError

__all__ = ["DEFAULTS", "get", "set_limits", "raised", "check", "parse_assignment", "within_time"]

#: Default limits (name -> value).  Sizes in bytes, counts in items.
DEFAULTS: dict[str, float] = {
    # pixels (width x height) an image header may claim before it is decoded
    "max_image_pixels": 16384 * 16384,
    # width or height of one image, in pixels
    "max_image_side": 65536,
    # bytes of one image file
    "max_image_bytes": 1 << 30,
    # bytes of one JSON / YAML file (manifest, target, camera, ...)
    "max_json_bytes": 256 << 20,
    # nesting depth of a JSON / YAML document
    "max_json_depth": 64,
    # markers of one target (built from a generator's ranges or listed)
    "max_markers": 2_000_000,
    # images listed in one manifest
    "max_images": 100_000,
    # images a simulation may write (e.g. --zhang-views)
    "max_simulated_images": 1000,
    # seconds to connect to a dask scheduler
    "scheduler_timeout_s": 10.0,
    # seconds one cv2.findChessboardCorners search may take (a dot texture can keep it busy for minutes)
    "chessboard_timeout_s": 30.0,
}

_OVERRIDES: dict[str, float] = {}


def _check_name(name: str) -> None:
    if name not in DEFAULTS:
        raise InputError(f"limit {name!r}: unknown; known limits: {', '.join(sorted(DEFAULTS))}")


def _coerce(name: str, value) -> float:
    kind = type(DEFAULTS[name])
    try:
        v = kind(value)
    except (TypeError, ValueError):
        raise InputError(f"limit {name}: expected a {kind.__name__}, got {value!r}") from None
    if not v > 0:
        raise InputError(f"limit {name}: expected a value > 0, got {value!r}")
    return v


def get(name: str):
    """The limit in force: an override, else ``MICROCAL_LIMIT_<NAME>``, else the default."""
    _check_name(name)
    if name in _OVERRIDES:
        return _OVERRIDES[name]
    env = os.environ.get(f"MICROCAL_LIMIT_{name.upper()}")
    if env is not None:
        return _coerce(name, env)
    return DEFAULTS[name]


def set_limits(**values) -> None:
    """Override limits for this process (the CLI's ``--limit name=value``)."""
    for name, value in values.items():
        _check_name(name)
        _OVERRIDES[name] = _coerce(name, value)


@contextlib.contextmanager
def raised(**values):
    """Override limits inside a ``with`` block (tests, library callers)."""
    saved = dict(_OVERRIDES)
    try:
        set_limits(**values)
        yield
    finally:
        _OVERRIDES.clear()
        _OVERRIDES.update(saved)


def check(name: str, value, *, what: str) -> None:
    """Raise LimitError when ``value`` exceeds the limit ``name``."""
    lim = get(name)
    if value > lim:
        raise LimitError(
            f"{what}: {value} exceeds the limit {name} = {lim} "
            f"(raise it with --limit {name}=N or MICROCAL_LIMIT_{name.upper()})"
        )


def parse_assignment(text: str) -> tuple[str, float]:
    """``"max_markers=5e6"`` -> ``("max_markers", 5000000)``; InputError otherwise."""
    name, sep, value = str(text).partition("=")
    name = name.strip()
    if not sep:
        raise InputError(f"--limit: expected NAME=VALUE, got {text!r}")
    _check_name(name)
    try:
        num = float(value)
    except ValueError:
        raise InputError(f"--limit {name}: expected a number, got {value!r}") from None
    if isinstance(DEFAULTS[name], int) and num.is_integer():
        num = int(num)
    return name, _coerce(name, num)


def within_time(name: str, fn, *args, what: str):
    """``fn(*args)``, or a LimitError once it has run for the limit ``name`` (seconds).

    For a library call that cannot be interrupted and releases the GIL (an
    OpenCV search): it runs in a daemon thread, which is left to finish on
    its own when the limit is hit (the command then ends with exit 2, and
    the thread with the process).
    """
    seconds = float(get(name))
    box: dict = {}

    def run():
        try:
            box["value"] = fn(*args)
        except BaseException as exc:  # noqa: BLE001 - re-raised in the caller's thread
            box["error"] = exc

    t = threading.Thread(target=run, name=f"microcal-{name}", daemon=True)
    t.start()
    t.join(seconds)
    if t.is_alive():
        raise LimitError(f"{what}: gave up after {seconds:g} s (limit {name}; raise it with --limit {name}=S or "
                         f"MICROCAL_LIMIT_{name.upper()})")
    if "error" in box:
        raise box["error"]
    return box["value"]
