"""The feature store's settings and file format: :class:`StoreConfig`, the constants, and the
safetensors I/O the store is written and read with (:class:`StreamedSafetensors`, a single
streamed pass whose header is known up front; :func:`mmap_safetensors`, read back
memory-mapped). The layout is in the :mod:`clipfields.store` docstring.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from clipfields.errors import DiskFullError, RunError, bad_option
from clipfields.files import preallocate, temp_file_beside

STORE_VERSION = 1
CACHE_VERSION = 2  # 2: compact feature stores (this module); 1: float16 [M, D] arrays
HEADS = ("semantic", "visual")
FIELD_CHUNK = 16384  # points per field pass while writing (bounds the heads' activations)
#: In-memory full features (:meth:`FeatureStore.from_arrays`) are float32 up to this many bytes a
#: head, float16 above (a search reads them all: memory traffic sets its time).
FLOAT32_LIMIT_BYTES = 1 << 30
DTYPES = {"int8": np.int8, "float16": np.float16, "float32": np.float32}
#: numpy dtype -> safetensors dtype name, and back.
ST_DTYPES = {
    np.dtype(np.float32): "F32", np.dtype(np.float16): "F16", np.dtype(np.int8): "I8",
    np.dtype(np.int32): "I32", np.dtype(np.uint8): "U8", np.dtype(np.int64): "I64",
    np.dtype(np.float64): "F64", np.dtype(np.int16): "I16",
}  # fmt: skip
NP_DTYPES = {v: k for k, v in ST_DTYPES.items()}


@dataclass
class StoreConfig:
    """How the field's outputs are stored (see the module docstring).

    Attributes:
        dtype: ``"int8"`` (default; one scale per row), ``"float16"`` or ``"float32"``.
        dims: projected dimensions per head; None (default) picks the fewest multiple of 16
            keeping ``energy``; a value >= the head's dim stores it unprojected.
        energy: the share of the features' mean squared norm the projection keeps (default
            0.995). Chosen on the room benchmark's apartment (its 25 class names and the query
            bench's phrases, scored against the field's exact float32 outputs; not the
            held-out query table): 32 of 768 dims (99.74% kept) lose none of the 25 classes
            and give up at most 0.006 of a best score, as 48 and 64 do; 16 dims (96.3%) lose
            five classes. The earlier 0.999 picked 48 or 64 dims by training noise alone.
        fit_points: scene points (drawn at random with ``seed``) the projection is fitted on.
        chunk: rows per chunk when searching the store (the field runs on chunks of at most
            :data:`FIELD_CHUNK` points).
        seed: seeds the draw of ``fit_points``.
    """

    dtype: str = "int8"
    dims: int | None = None
    energy: float = 0.995
    fit_points: int = 65536
    chunk: int = 65536
    seed: int = 0

    def check(self) -> None:
        if self.dtype not in DTYPES:
            bad_option("StoreConfig.dtype", self.dtype, f"one of {', '.join(DTYPES)}")
        if self.dims is not None and (isinstance(self.dims, bool) or int(self.dims) < 1):
            bad_option("StoreConfig.dims", self.dims, "a positive number of dimensions")
        if not (isinstance(self.energy, int | float) and 0.0 < self.energy <= 1.0):
            bad_option("StoreConfig.energy", self.energy, "a number in (0, 1]")
        for name in ("fit_points", "chunk"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                bad_option(f"StoreConfig.{name}", v, "a positive integer")

    def key(self) -> str:
        """Short hash of the settings that change the stored values (not ``chunk``)."""
        d = {k: v for k, v in asdict(self).items() if k != "chunk"}
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:8]


# ------------------------------------------------------------------------ safetensors I/O


def _header_bytes(specs: list[tuple[str, np.dtype, tuple]], metadata: dict | None):
    """The safetensors header for tensors laid out in ``specs`` order: ``(bytes, offsets)``."""
    header: dict = {}
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    offsets, pos = {}, 0
    for name, dtype, shape in specs:
        n = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
        header[name] = {"dtype": ST_DTYPES[np.dtype(dtype)], "shape": [int(s) for s in shape],
                        "data_offsets": [pos, pos + n]}  # fmt: skip
        offsets[name] = (pos, pos + n)
        pos += n
    raw = json.dumps(header, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)  # the data start stays 8-byte aligned (as safetensors pads)
    return len(raw).to_bytes(8, "little") + raw, offsets, pos


class StreamedSafetensors:
    """Write a safetensors file whose tensors are filled in pieces (too large to hold at once).

    ``specs`` fixes names, dtypes and shapes up front (the header); :meth:`array` gives a
    writable memory-mapped view of one tensor's bytes; :meth:`commit` flushes, fsyncs and
    renames the temp file onto ``path`` (atomic). The result is an ordinary safetensors file
    (``safetensors.safe_open`` reads it). Tensors are laid out in ``specs`` order: list wider
    dtypes first so every tensor starts aligned to its element size.
    """

    def __init__(self, path, specs: list[tuple[str, object, tuple]], metadata=None):
        self.path = Path(path)
        head, self._offsets, total = _header_bytes(
            [(n, np.dtype(d), tuple(s)) for n, d, s in specs], metadata
        )
        self._specs = {n: (np.dtype(d), tuple(s)) for n, d, s in specs}
        self._tmp = None
        try:
            self._tmp = temp_file_beside(self.path)
            with open(self._tmp, "wb") as f:
                f.write(head)
                f.flush()
                preallocate(f.fileno(), len(head), total)  # a full disk: ENOSPC, not SIGBUS
            self._data = (
                np.memmap(self._tmp, np.uint8, "r+", offset=len(head), shape=(total,))
                if total
                else np.zeros(0, np.uint8)
            )
        except BaseException as e:  # a full disk or a signal: no temp file left behind
            if self._tmp is not None:
                Path(self._tmp).unlink(missing_ok=True)
            if isinstance(e, OSError) and e.errno in (errno.ENOSPC, errno.EDQUOT):
                raise DiskFullError(
                    f"{self.path}: no space left on device for its {(len(head) + total) / 1e6:.1f}"
                    " MB (nothing was written)"
                ) from None
            raise

    def array(self, name: str) -> np.ndarray:
        dtype, shape = self._specs[name]
        a, b = self._offsets[name]
        return self._data[a:b].view(dtype).reshape(shape)

    def commit(self) -> None:
        if isinstance(self._data, np.memmap):
            self._data.flush()
        del self._data
        with open(self._tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        self._data = None
        Path(self._tmp).unlink(missing_ok=True)


def mmap_safetensors(path) -> tuple[dict[str, np.ndarray], dict]:
    """Memory-map every tensor of a safetensors file: ``({name: array}, metadata)``.

    The file is first opened with ``safetensors.safe_open`` (which validates it); the arrays are
    copy-on-write maps of its pages (``np.memmap`` mode ``"c"``: writable for torch, never
    written back, no copy until written). Raises :class:`RunError` naming the file when it is
    missing or not a valid safetensors file.
    """
    from safetensors import safe_open

    path = Path(path)
    try:
        with safe_open(str(path), framework="np") as f:
            meta = f.metadata() or {}
            names = list(f.keys())
        with open(path, "rb") as f:
            n = int.from_bytes(f.read(8), "little")
            header = json.loads(f.read(n))
    except FileNotFoundError:
        raise RunError(f"{path}: missing") from None
    except Exception as e:  # safetensors raises several types for corrupt files
        raise RunError(f"{path}: unreadable, truncated or corrupt ({e})") from None
    start = 8 + n
    out: dict[str, np.ndarray] = {}
    for name in names:
        h = header[name]
        dtype = NP_DTYPES.get(h["dtype"])
        if dtype is None:
            raise RunError(f"{path}: tensor {name!r} has unsupported dtype {h['dtype']}")
        a, b = h["data_offsets"]
        shape = tuple(h["shape"])
        if b == a:
            out[name] = np.zeros(shape, dtype)
            continue
        out[name] = np.memmap(path, dtype, "c", offset=start + a, shape=shape)
    return out, meta
