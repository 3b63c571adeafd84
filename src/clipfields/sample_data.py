"""The sample scene for the demo: found locally, else downloaded once into the user cache.

Where it is looked for, in order: ``$CLIPFIELDS_DATA``, ``../shared/data`` beside the repository,
the user cache (``~/.cache/clipfields/data``). When it is in none of them, it is downloaded from
its public source, pinned to one commit, and every file is checked against the sha256 recorded
in ``clipfields/data/<name>.json``; nothing is kept unless every file matches. The download
says what it is doing, and where the files go. Tests never download: they point
``$CLIPFIELDS_SAMPLE_URL`` at a local ``file://`` copy.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import urllib.request
from importlib import resources
from pathlib import Path

from clipfields.errors import ClipFieldsError
from clipfields.files import temp_dir_beside
from clipfields.paths import cache_dir, sample_scene


def manifest(name: str) -> dict:
    """The pinned source and checksums of a sample scene."""
    try:
        text = resources.files("clipfields.data").joinpath(f"{name}.json").read_text()
    except FileNotFoundError:
        raise ClipFieldsError(f"no sample scene called {name!r}") from None
    return json.loads(text)


def get_sample_scene(name: str, download: bool = True, log=print) -> Path:
    """Path of sample scene ``name``; downloads it into the cache if it is nowhere local.

    Raises:
        ClipFieldsError: not found and ``download`` is False, or the download failed or did not
            match the checksums (the message says where it looked and what failed).
    """
    try:
        return sample_scene(name)
    except ClipFieldsError as e:
        if not download:
            raise
        where = str(e)
    m = manifest(name)
    dest = cache_dir() / "data" / name
    template = os.environ.get("CLIPFIELDS_SAMPLE_URL", m["url"])
    log(
        f"{where}\ndownloading {name} ({sum(f['bytes'] for f in m['files'].values()) / 1e6:.0f} "
        f"MB, {len(m['files'])} files) from {m['repository']} at commit {m['commit'][:12]} "
        f"into {dest} ..."
    )
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = None
    try:
        tmp = temp_dir_beside(dest)
        for rel, f in m["files"].items():
            url = template.format(repository=m["repository"], commit=m["commit"], rel=rel, **f)
            try:
                with urllib.request.urlopen(url, timeout=60) as r:
                    data = r.read()
            except OSError as err:
                raise ClipFieldsError(f"{where}; and downloading {url} failed ({err})") from None
            digest = hashlib.sha256(data).hexdigest()
            if digest != f["sha256"]:
                raise ClipFieldsError(
                    f"{url}: checksum mismatch (got {digest[:12]}, expected {f['sha256'][:12]}); "
                    "nothing was kept"
                )
            out = tmp / rel
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_bytes(data)
        if dest.exists():  # another process finished first
            shutil.rmtree(tmp)
        else:
            os.replace(tmp, dest)
    except BaseException:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    log(f"sample scene ready in {dest} (license: {m['license']})")
    return dest
