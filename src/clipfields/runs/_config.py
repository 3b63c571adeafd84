"""A run's ``config.json`` as a typed record (:class:`RunConfig`)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path

from clipfields.errors import RunError
from clipfields.runs._folders import CONFIG_FILE, RUN_VERSION, check_version
from clipfields.runs._json import read_json


@dataclass
class RunConfig:
    """``config.json`` of a run folder (written by :func:`clipfields.train.train`).

    The keys every run writes are typed attributes; every other key (``summary``,
    ``background``, ``text_prompts``, ``heldout_frames``, ``rescued_from``, keys of a later
    clipfields...) is **kept**, as it was, in :attr:`extra`, so ``from_dict(d).to_dict() == d``
    and a rewrite loses nothing. ``run_version`` must be :data:`RUN_VERSION`.

    Attributes:
        field: the :class:`~clipfields.field.FieldConfig` as a dict.
        train: the :class:`~clipfields.train.TrainConfig` as a dict.
        vocabulary: the label names (row ``i`` of the label embeddings is label ``i``).
        encoders: ``{"text": info, "clip": info | None}`` as the dataset recorded them.
        dataset: the dataset folder (absolute), None when trained from memory.
        precision: the heads' precision (``"bf16"``/``"fp32"``).
        step: the step of the last checkpoint; finished: whether training ended normally.
    """

    field: dict
    train: dict
    vocabulary: list[str]
    encoders: dict
    dataset: str | None = None
    precision: str = "fp32"
    step: int = 0
    finished: bool = False
    clipfields_version: str = ""
    run_version: int = RUN_VERSION
    extra: dict = field(default_factory=dict)

    _TYPES = {"field": dict, "train": dict, "vocabulary": list, "encoders": dict,
              "dataset": (str, type(None)), "precision": str, "step": int, "finished": bool,
              "clipfields_version": str, "run_version": int}  # fmt: skip

    @classmethod
    def from_dict(cls, d: dict, where: str | Path = CONFIG_FILE) -> RunConfig:
        """The record of a parsed ``config.json`` (``where`` names it in errors).

        Raises:
            RunError: another run format version, a missing key or one of the wrong type.
        """
        check_version(d, where)
        for k, t in cls._TYPES.items():
            if k not in d:
                raise RunError(f"{where}: malformed (no {k!r})")
            if not isinstance(d[k], t) or (t is int and isinstance(d[k], bool)):
                raise RunError(f"{where}: malformed ({k!r} is {type(d[k]).__name__})")
        if not all(isinstance(v, str) for v in d["vocabulary"]):
            raise RunError(f"{where}: malformed (the vocabulary is not a list of label names)")
        known = {f.name for f in fields(cls)} - {"extra"}
        return cls(**{k: d[k] for k in known}, extra={k: v for k, v in d.items() if k not in known})

    def to_dict(self) -> dict:
        """The ``config.json`` object (the typed keys, then :attr:`extra`)."""
        out = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "extra"}
        return out | self.extra

    @classmethod
    def read(cls, run_dir: str | Path) -> RunConfig:
        """``config.json`` of run folder ``run_dir`` (:func:`read_json`, version-checked)."""
        path = Path(run_dir) / CONFIG_FILE
        return cls.from_dict(read_json(path), path)
