"""The resume ledger of :func:`~clipfields.dataset.build_dataset`: ``progress.json``.

While building, the folder also holds ``progress.json`` (the settings fingerprint, the
vocabulary so far and, per finished chunk of frames, its files with their sha256) and
``parts/`` (per-chunk view embeddings and scene voxels). Chunks are fixed runs of
``frames_per_shard`` frames of the capture, so a resumed build cuts the same chunks as an
uninterrupted one, and every random choice is seeded per frame (``seed``, frame index):
resuming gives the same dataset, bit for bit. ``meta.json`` with ``complete: true`` is
written last; ``parts/`` is removed after it. This module holds the output folder's checks,
the settings fingerprint, and reading, verifying and writing the ledger.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from dataclasses import dataclass
from pathlib import Path

from clipfields.dataset._config import BuildResult
from clipfields.errors import DatasetError, RunError
from clipfields.files import atomic_write_json, sha256_file
from clipfields.runs import LOCK_FILE, DatasetFolder, read_json

PROGRESS_VERSION = 2  # 2: scene parts hold voxel keys and sums (1: voxel means)


def _fingerprint(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _prepare_out(out: Path, overwrite: bool) -> None:
    """Clear ``out`` for ``overwrite`` (only a clipfields build or an empty folder), and refuse
    an ``out`` that is a file."""
    if overwrite and out.exists():
        if out.is_dir() and (DatasetFolder(out).is_dataset() or not any(out.iterdir())):
            shutil.rmtree(out)
        else:
            raise DatasetError(f"{out}: exists and is not a clipfields dataset; not overwriting")
    if out.exists() and not out.is_dir():
        raise DatasetError(f"{out}: exists and is not a folder")


def _finished(out: Path, fp: str) -> BuildResult | None:
    """The finished build in ``out`` with fingerprint ``fp``, or None when ``out`` holds no
    finished build; a finished build with other settings is refused."""
    meta_path = DatasetFolder(out).meta
    if meta_path.is_file():
        try:
            old = read_json(meta_path)  # depth-limited: a hostile file is refused, not recursed
        except RunError:  # corrupt JSON, not UTF-8, not a regular file
            old = {}
        if not isinstance(old, dict):
            old = {}
        if old.get("complete") and old.get("fingerprint") == fp:
            return BuildResult(out, old.get("summary", {}))
        raise DatasetError(
            f"{out}: holds a finished dataset built with other settings; choose a new "
            "output folder or pass overwrite=True"
        )
    return None


@dataclass
class _Ledger:
    """The state a build starts from: its chunks of frames and the verified finished ones.

    Attributes:
        path: ``progress.json``.
        prog: the progress record found (None: a fresh build).
        chunks: capture frame indices of each chunk (runs of ``frames_per_shard``).
        done: the records of the finished chunks whose files verify (a prefix of ``chunks``).
        vocab: the vocabulary after the last finished chunk (the user's, on a fresh build).
    """

    path: Path
    prog: dict | None
    chunks: list[list[int]]
    done: list[dict]
    vocab: list[str]


def _open_ledger(
    out: Path, fp: str, settings: dict, frame_ids: list[int], frames_per_shard: int,
    vocabulary: list[str] | None,
) -> _Ledger:  # fmt: skip
    """Read ``out``'s ledger (an unfinished build with these settings, fingerprint ``fp``),
    keep the longest prefix of finished chunks whose files verify, and record that prefix."""
    prog_path = DatasetFolder(out).progress
    prog = None
    if prog_path.is_file():
        try:
            prog = read_json(prog_path)
        except RunError:  # corrupt (or hostile) JSON, not UTF-8: start afresh
            prog = None
        if not isinstance(prog, dict):
            prog = None
        if prog is not None and prog.get("fingerprint") != fp:
            raise DatasetError(
                f"{out}: holds an unfinished build with other settings; rerun it with the same "
                "options to resume, or pass overwrite=True"
            )
    elif out.is_dir() and any(
        p.name not in (DatasetFolder.POINTS, DatasetFolder.PARTS, LOCK_FILE) for p in out.iterdir()
    ):
        raise DatasetError(f"{out}: folder is not empty and holds no clipfields build")

    # Verify finished chunks; keep the longest verified prefix.
    F = frames_per_shard
    chunks = [frame_ids[s : s + F] for s in range(0, len(frame_ids), F)]
    done: list[dict] = []
    vocab: list[str] = list(vocabulary or [])
    if prog is not None and prog.get("version") != PROGRESS_VERSION:
        prog = {**prog, "chunks": []}  # parts of another layout: redo them
    if prog is not None:
        for c in prog.get("chunks", []):
            ok = all(
                (out / f).is_file() and sha256_file(out / f) == d for f, d in c["files"].items()
            )
            if not ok:
                break
            done.append(c)
        if done:
            vocab = list(done[-1]["vocabulary"])
    if prog is None or len(done) != len(prog.get("chunks", [])):
        _write_progress(prog_path, fp, settings, done)
    return _Ledger(prog_path, prog, chunks, done, vocab)


def _write_progress(path: Path, fingerprint: str, settings: dict, chunks: list) -> None:
    """Record the finished chunks of a build (atomically), for resuming it."""
    atomic_write_json(
        path,
        {"version": PROGRESS_VERSION, "fingerprint": fingerprint, "settings": settings,
         "chunks": chunks},
    )  # fmt: skip
