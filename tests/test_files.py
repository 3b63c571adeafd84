"""Atomic writes (``clipfields.files``): whole files or nothing, and no temp file left when a
signal lands at any point of the write, including while the temp file is being created."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest
from safetensors.numpy import load_file

from clipfields import files


class Signal(KeyboardInterrupt):
    """What ``clipfields.commands.stopping`` raises on SIGTERM."""


def _leftovers(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".tmp"))


def _interrupt_as(monkeypatch, name: str):
    """Make ``os.<name>`` do its work, then raise as a signal handler would when the signal
    arrived during the system call (Python runs the handler as the call returns)."""
    real = getattr(os, name)
    calls = []

    def landed(*a, **kw):
        real(*a, **kw)
        calls.append(a[0])
        raise Signal

    monkeypatch.setattr(os, name, landed)
    return calls


WRITERS = {
    "bytes": lambda p: files.atomic_write_bytes(p, b"abc"),
    "json": lambda p: files.atomic_write_json(p, {"a": 1}),
    "safetensors": lambda p: files.atomic_save_safetensors(p, {"x": np.arange(6.0)}),
}


@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_a_signal_as_the_temp_file_is_created_leaves_nothing(tmp_path, monkeypatch, kind):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")
    calls = _interrupt_as(monkeypatch, "open")
    with pytest.raises(Signal):
        WRITERS[kind](target)
    assert calls, "the writer did not create its temp file with os.open"
    assert _leftovers(tmp_path) == []
    assert target.read_bytes() == b"old"  # the file it replaces is untouched


def test_a_signal_as_the_temp_folder_is_made_leaves_nothing(tmp_path, monkeypatch):
    calls = _interrupt_as(monkeypatch, "mkdir")
    with pytest.raises(Signal):
        files.temp_dir_beside(tmp_path / "memory")
    assert calls
    assert _leftovers(tmp_path) == []


@pytest.mark.parametrize("kind", sorted(WRITERS))
def test_a_signal_while_writing_leaves_the_old_file(tmp_path, monkeypatch, kind):
    target = tmp_path / "out.bin"
    target.write_bytes(b"old")

    def landed(*a):  # just before the rename, the last step
        raise Signal

    monkeypatch.setattr(os, "replace", landed)
    with pytest.raises(Signal):
        WRITERS[kind](target)
    assert _leftovers(tmp_path) == []
    assert target.read_bytes() == b"old"


def test_written_files_have_the_mode_plain_open_gives(tmp_path):
    mask = os.umask(0o027)
    try:
        files.atomic_write_bytes(tmp_path / "a", b"x")
        files.atomic_save_safetensors(tmp_path / "b", {"x": np.zeros(2)})
        d = files.temp_dir_beside(tmp_path / "c")
    finally:
        os.umask(mask)
    for p, want in ((tmp_path / "a", 0o640), (tmp_path / "b", 0o640), (d, 0o750)):
        assert stat.S_IMODE(p.stat().st_mode) == want, p
    assert d.name.startswith(".c.") and d.name.endswith(".tmp")
    np.testing.assert_array_equal(load_file(str(tmp_path / "b"))["x"], np.zeros(2))


def test_temp_names_never_take_an_existing_file(tmp_path, monkeypatch):
    names = iter(["taken", "taken", "free"])
    monkeypatch.setattr(files, "_temp_name", lambda p: p.parent / f".{p.name}.{next(names)}.tmp")
    (tmp_path / ".x.taken.tmp").write_bytes(b"someone else's")
    got = files.temp_file_beside(tmp_path / "x")
    assert got.endswith(".x.free.tmp")
    assert (tmp_path / ".x.taken.tmp").read_bytes() == b"someone else's"


@pytest.mark.parametrize("fallocate", ["native", "unsupported"])
def test_preallocate_reserves_the_bytes_or_raises_enospc(tmp_path, monkeypatch, fallocate):
    """``preallocate`` gives the file its full length (natively or, where the filesystem
    cannot, by writing zeros) and lets a full disk's ENOSPC through as OSError."""
    import errno

    from clipfields.files import preallocate

    if fallocate == "unsupported":

        def no(fd, offset, length):
            raise OSError(errno.EOPNOTSUPP, "not supported")

        monkeypatch.setattr(os, "posix_fallocate", no)
    p = tmp_path / "f"
    with open(p, "wb") as f:
        f.write(b"head")
        f.flush()
        preallocate(f.fileno(), 4, 9 << 20)  # more than one 8 MiB piece
    assert p.stat().st_size == 4 + (9 << 20) and p.read_bytes()[:4] == b"head"
    assert os.stat(p).st_blocks * 512 >= 9 << 20  # allocated, not a sparse hole

    def full(fd, offset, length):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "posix_fallocate", full)
    with open(tmp_path / "g", "wb") as f, pytest.raises(OSError) as e:
        preallocate(f.fileno(), 0, 100)
    assert e.value.errno == errno.ENOSPC
