"""The memory adapter: what the server reads from a :class:`~clipfields.memory.Memory` once at
start-up (:class:`_RunView`: the viewer's encoded cloud and the ``/info`` payload), and
:func:`prepare_memory`, which serialises its encoders (:class:`SerialEncoder`) and warms them."""

from __future__ import annotations

import os
import threading
from pathlib import Path

import numpy as np

from clipfields._version import __version__
from clipfields.errors import ClipFieldsError
from clipfields.runs import RunFolder
from clipfields.server._encode import plain
from clipfields.server._limits import MODES
from clipfields.viewer import encode_points, subsample_indices


class _RunView:
    """What the server needs from a :class:`~clipfields.memory.Memory`, read once at start-up:
    the viewer's downsampled cloud (already encoded) and the ``/info`` payload."""

    def __init__(self, memory, max_viewer_points: int, run_name: str | None):
        self.memory = memory
        xyz = np.asarray(memory.xyz, dtype=np.float32).reshape(-1, 3)
        rgb = np.asarray(memory.rgb, dtype=np.uint8).reshape(-1, 3)
        self.point_count = len(xyz)
        self.viewer_index = subsample_indices(len(xyz), max_viewer_points)
        self.viewer_payload = encode_points(xyz[self.viewer_index], rgb[self.viewer_index])
        self.visual = bool(memory.has_visual)
        self.info = self._info(memory, xyz, run_name)

    def _info(self, memory, xyz, run_name) -> dict:
        base = dict(memory.info())
        run_dir = base.pop("run_dir", None)  # a server never reveals its file system layout
        field = getattr(memory, "field", None)
        lo, hi = getattr(field, "bounds_min", None), getattr(field, "bounds_max", None)
        if lo is not None and hi is not None:
            bounds = [np.asarray(lo, float).reshape(3), np.asarray(hi, float).reshape(3)]
        else:
            bounds = [xyz.min(axis=0), xyz.max(axis=0)]
        try:
            up = memory.floor().up  # the estimated gravity direction, for the viewer's camera
        except ClipFieldsError:
            up = None
        return plain(
            {
                **base,
                "version": __version__,
                "run": run_name or (Path(run_dir).name if run_dir else "run"),
                "vocabulary": list(memory.vocabulary),
                "encoders": base.get("encoders") or {},
                "visual": self.visual,
                "visual_disabled_reason": None if self.visual else memory.clip_reason,
                "modes": list(MODES) if self.visual else ["semantic"],
                "bounds": bounds,
                "up": up,
                "point_count": self.point_count,
                "viewer_point_count": len(self.viewer_index),
            }
        )


class SerialEncoder:
    """Wraps a text/CLIP encoder (or a zero-argument factory of one) so calls are serialised.

    Hugging Face fast tokenizers are not safe to call from several threads at once ("Already
    borrowed"), and a lazily built encoder would otherwise be built once per racing thread.
    Encoding a short query is a small part of a query's cost; the score matrix product after it
    still runs concurrently.
    """

    def __init__(self, encoder_or_factory):
        self._enc = encoder_or_factory
        self._built = hasattr(encoder_or_factory, "encode") or hasattr(
            encoder_or_factory, "encode_text"
        )
        self._lock = threading.Lock()

    def _get(self):
        if not self._built:
            self._enc = self._enc()
            self._built = True
        return self._enc

    def encode(self, texts, *args, **kwargs):
        with self._lock:
            return self._get().encode(texts, *args, **kwargs)

    def encode_text(self, texts, *args, **kwargs):
        with self._lock:
            return self._get().encode_text(texts, *args, **kwargs)

    def encode_images(self, images, *args, **kwargs):
        with self._lock:
            return self._get().encode_images(images, *args, **kwargs)


def prepare_memory(memory, warm: bool = True):
    """Make a loaded memory ready to serve: serialise its encoders (:class:`SerialEncoder`) and,
    with ``warm``, load the text encoder and the KD-tree now rather than on the first request."""
    for attr in ("_text", "_clip"):
        enc = getattr(memory, attr, None)
        if enc is not None and not isinstance(enc, SerialEncoder):
            setattr(memory, attr, SerialEncoder(enc))
    if warm:
        memory.embed_text([memory.vocabulary[0] if memory.vocabulary else "object"], "text")
        _ = memory.tree
    return memory


def folder_stamp(*folders) -> tuple:
    """What says a served memory's files are the ones it was loaded from: for each folder, its
    inode (an export with ``overwrite=True`` swaps in a new folder) and each file's name, inode,
    size and modification time (``cp new/* mem/`` rewrites files in place), for the files
    directly in it and in its ``cache/`` (names starting with ``.``, locks and temp files,
    left out). About 20 ``stat`` calls: cheap enough for every request. A folder that cannot be
    read stamps as ``None``."""
    out = []
    for folder in folders:
        folder = Path(folder)
        try:
            st = folder.stat()
            files = []
            for sub in (folder, RunFolder(folder).cache_dir):
                if sub is not folder and not sub.is_dir():
                    continue
                with os.scandir(sub) as it:
                    for e in it:
                        if e.name.startswith(".") or not e.is_file(follow_symlinks=False):
                            continue
                        s = e.stat(follow_symlinks=False)
                        files.append((sub.name if sub is not folder else "", e.name, s.st_ino,
                                      s.st_size, s.st_mtime_ns))  # fmt: skip
            out.append((str(folder), st.st_ino, tuple(sorted(files))))
        except OSError:
            out.append((str(folder), None))
    return tuple(out)


class MemoryWatch:
    """The folder a server's memory was loaded from, and whether its files are still those:
    :meth:`check` (on each request, before the memory is touched) raises 503 once they
    changed, and starts :meth:`reload`'s job (``start_reload``) to load the folder again,
    whole; until the new memory is served, every request gets 503. A memory is never answered
    from two sets of files: a request either sees the old memory's files unchanged or is
    refused.

    The remaining risk: a file rewritten in place *while* a request reads its mapped pages
    (after :meth:`check` passed) can still give that request mixed data or the process
    SIGBUS (a mapped file truncated under it); ``clipfields export`` never rewrites a served
    memory's files (it swaps in a new folder), only an outside ``cp`` into the folder does.
    """

    #: Seconds between two reload attempts of a folder that does not load.
    RETRY_S = 1.0

    def __init__(self, root, memory):
        self.root = Path(root)
        self.folders = self._folders(memory)
        self.stamp = folder_stamp(*self.folders)
        self.reloading = False
        self.problem: str | None = None
        self.last_try = -float("inf")
        self.reloads = 0

    def _folders(self, memory) -> tuple:
        run = getattr(memory, "run_dir", None)
        if run is None or Path(run).resolve() == self.root.resolve():
            return (self.root,)
        return (self.root, Path(run))

    def served_as(self, memory) -> None:
        """``memory`` (loaded from the folder as it is now) is the one served from now on."""
        self.folders = self._folders(memory)
        self.stamp = folder_stamp(*self.folders)
        self.problem = None
        self.reloads += 1

    def check(self, start_reload) -> None:
        """Raise 503 (``Retry-After``) when the folder's files changed since the memory was
        loaded; ``start_reload()`` is called once to load it again."""
        if not self.reloading and folder_stamp(*self.folders) == self.stamp:
            return
        import time

        from fastapi import HTTPException

        if not self.reloading and time.monotonic() - self.last_try >= self.RETRY_S:
            self.reloading, self.last_try = True, time.monotonic()
            start_reload()
        why = f" (the last try: {self.problem})" if self.problem else ""
        raise HTTPException(
            503,
            f"the served memory {self.root.name} changed on disk since it was loaded; it is "
            f"not answered from until it is loaded again, whole{why}; retry in a few seconds",
            headers={"Retry-After": "2"},
        )
