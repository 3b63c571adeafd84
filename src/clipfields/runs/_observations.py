"""When a memory's scene points were seen, and what later views carved away
(:mod:`clipfields.update`): :class:`Observations`, kept in an update's dataset folder
(:attr:`~clipfields.runs.DatasetFolder.observations`) and read back with it by
:func:`read_observations` (the one reader: the update and the memory both call it).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from clipfields.errors import RunError
from clipfields.files import atomic_save_safetensors
from clipfields.runs._folders import DatasetFolder


@dataclass
class Observations:
    """The capture history of a scene cloud of ``M`` points.

    Captures are numbered: 0 is the capture the run was built from, ``k`` the one its ``k``-th
    update added.

    Attributes:
        first_seen, last_seen: ``[M] int32``, the capture each scene point was first and last
            seen in (seen: in view, its depth agreeing; :func:`clipfields.geometry.observe_points`).
        gone_xyz: ``[G,3] float32`` metres, world frame: points a later capture saw through
            (carved: the space where they were is empty now).
        gone_label: ``[G] int32`` each one's label (vocabulary index; -1 unknown).
        gone_last_seen: ``[G] int32`` the capture each was last seen in.
        gone_in: ``[G] int32`` the capture that carved it.
        captures: one dict per capture (``{"capture": path, "time": ISO 8601 UTC}``).
    """

    first_seen: np.ndarray
    last_seen: np.ndarray
    gone_xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.float32))
    gone_label: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    gone_last_seen: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    gone_in: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    captures: list = field(default_factory=list)

    @classmethod
    def first(cls, m: int, capture=None, time: str | None = None) -> Observations:
        """A scene of ``m`` points all seen in capture 0 (a run before any update)."""
        z = np.zeros(m, np.int32)
        return cls(z, z.copy(), captures=[{"capture": capture, "time": time}])

    def save(self, path: str | Path) -> None:
        """Write atomically (safetensors; the captures in its metadata)."""
        arrays = {k: getattr(self, k) for k in _ARRAYS}
        atomic_save_safetensors(Path(path), arrays, {"captures": json.dumps(self.captures)})

    @classmethod
    def load(cls, path: str | Path) -> Observations:
        """Read :meth:`save`'s file (:class:`RunError` naming it when it is damaged)."""
        from safetensors import safe_open

        try:
            with safe_open(str(path), framework="np") as f:
                arrays = {k: f.get_tensor(k) for k in _ARRAYS}
                captures = json.loads((f.metadata() or {}).get("captures", "[]"))
        except Exception as e:  # missing tensor, truncated or corrupt file
            raise RunError(f"{path}: unreadable observations ({e})") from None
        obs = cls(**arrays, captures=captures)
        m, g = len(obs.first_seen), len(obs.gone_xyz)
        if (len(obs.last_seen) != m or obs.gone_xyz.shape[1:] != (3,)
                or {len(obs.gone_label), len(obs.gone_last_seen), len(obs.gone_in)} != {g}):  # fmt: skip
            raise RunError(f"{path}: observations of inconsistent lengths")
        return obs


def read_observations(dataset_dir: str | Path, scene_points: int) -> Observations | None:
    """The :class:`Observations` a dataset folder keeps (an update's merged dataset), checked
    against the scene cloud of ``scene_points`` points they describe; None for a dataset
    without (a first capture's: every point seen in capture 0, :meth:`Observations.first`).

    Raises:
        RunError: naming the file, when it is damaged or describes another number of points.
    """
    path = DatasetFolder(dataset_dir).observations
    if not path.is_file():
        return None
    obs = Observations.load(path)
    if len(obs.first_seen) != scene_points:
        raise RunError(f"{path}: {len(obs.first_seen)} points for a scene of {scene_points}")
    return obs


_ARRAYS = ("first_seen", "last_seen", "gone_xyz", "gone_label", "gone_last_seen", "gone_in")
