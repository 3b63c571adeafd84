"""Where the project finds real data and caches things."""

from __future__ import annotations

import os
from pathlib import Path

from clipfields.errors import ClipFieldsError

REPO_ROOT = Path(__file__).resolve().parents[2]


def data_root() -> Path | None:
    """The folder holding the sample captures, or None.

    ``$CLIPFIELDS_DATA`` if set, else ``../shared/data`` relative to the repository root, else
    the user cache (``~/.cache/clipfields/data``) when it exists.
    """
    env = os.environ.get("CLIPFIELDS_DATA")
    candidates = [Path(env)] if env else []
    candidates += [REPO_ROOT.parent / "shared" / "data", cache_dir() / "data"]
    for c in candidates:
        if c.is_dir():
            return c
    return None


def sample_scene(name: str) -> Path:
    """Path of a sample capture by folder name, e.g. ``"apc-shelf-scene-0000"``.

    Raises:
        ClipFieldsError: if the scene cannot be found, saying where it was looked for.
    """
    root = data_root()
    if root is not None and (root / name).is_dir():
        return root / name
    raise ClipFieldsError(
        f"sample scene {name!r} not found: set CLIPFIELDS_DATA to the folder that holds it, "
        f"or place it in {REPO_ROOT.parent / 'shared' / 'data'} or {cache_dir() / 'data'}"
    )


def cache_dir() -> Path:
    """The user cache for clipfields (``$CLIPFIELDS_CACHE`` or ``~/.cache/clipfields``)."""
    env = os.environ.get("CLIPFIELDS_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "clipfields"
