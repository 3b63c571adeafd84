"""A run folder's files, by name, and its ``config.json`` read and version-checked
(:func:`read_run_config`): what anything reading a run or an exported memory needs before it
touches the weights. Imports neither torch nor the field, so a query on an exported memory
opens it without them; :mod:`clipfields.train` re-exports these names and writes the files.
"""

from __future__ import annotations

import json
from pathlib import Path

from clipfields.errors import RunError

RUN_VERSION = 1
MODEL_FILE = "model.safetensors"
OPTIM_FILE = "optimizer.safetensors"
STATE_FILE = "state.json"
CONFIG_FILE = "config.json"
SCENE_FILE = "scene.safetensors"


def read_json(path: Path) -> dict:
    """A run file's JSON (:class:`RunError` naming it when missing or corrupt)."""
    if not path.is_file():
        raise RunError(f"{path}: missing (not a clipfields run folder, or the run never saved)")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise RunError(f"{path}: corrupt JSON ({e})") from None


def check_version(cfg: dict, path: Path) -> None:
    """:class:`RunError` unless ``cfg`` (read from ``path``) is an object of this run format."""
    if not isinstance(cfg, dict):
        raise RunError(f"{path}: corrupt (the top level is not a JSON object)")
    v = cfg.get("run_version")
    if v != RUN_VERSION:
        raise RunError(
            f"{path}: run format version {v!r}, this clipfields reads {RUN_VERSION}; "
            "retrain with `clipfields train`"
        )


def read_run_config(run_dir: str | Path) -> dict:
    """``config.json`` of a run folder, version-checked (raises :class:`RunError`)."""
    path = Path(run_dir) / CONFIG_FILE
    cfg = read_json(path)
    check_version(cfg, path)
    return cfg


__all__ = [
    "CONFIG_FILE", "MODEL_FILE", "OPTIM_FILE", "RUN_VERSION", "SCENE_FILE", "STATE_FILE",
    "check_version", "read_json", "read_run_config",
]  # fmt: skip
