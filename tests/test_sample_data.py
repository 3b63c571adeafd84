"""The sample-scene download path, exercised against a local file:// copy (never the network)."""

import pytest

from clipfields import sample_data
from clipfields.errors import ClipFieldsError
from clipfields.io import open_capture


@pytest.fixture
def empty_places(tmp_path, monkeypatch):
    """No local copy anywhere: data root and cache both point at empty folders."""
    monkeypatch.setenv("CLIPFIELDS_DATA", str(tmp_path / "nodata"))
    monkeypatch.setenv("CLIPFIELDS_CACHE", str(tmp_path / "cache"))
    monkeypatch.setattr("clipfields.paths.REPO_ROOT", tmp_path / "repo" / "x")
    return tmp_path


def _file_url(apc_path):
    # Files in the manifest keep their upstream path; map them back onto the local copy.
    return apc_path.as_uri() + "/{rel}"


def test_manifest_matches_the_real_scene(apc_path):
    m = sample_data.manifest("apc-shelf-scene-0000")
    assert len(m["commit"]) == 40 and m["files"]["cam.info.txt"]["bytes"] > 0
    local = {p.relative_to(apc_path).as_posix() for p in apc_path.rglob("*") if p.is_file()}
    assert set(m["files"]) == local - {"README.md"}


def test_download_verifies_and_lands_in_the_cache(apc_path, empty_places, monkeypatch):
    m = sample_data.manifest("apc-shelf-scene-0000")
    monkeypatch.setattr(sample_data, "manifest", lambda name: m)
    monkeypatch.setenv("CLIPFIELDS_SAMPLE_URL", _file_url(apc_path))
    logs = []
    path = sample_data.get_sample_scene("apc-shelf-scene-0000", log=logs.append)
    assert path == empty_places / "cache" / "data" / "apc-shelf-scene-0000"
    assert "downloading" in logs[0] and "not found" in logs[0]
    assert len(open_capture(path)) == 15
    # Found in the cache the second time: no download.
    logs.clear()
    assert sample_data.get_sample_scene("apc-shelf-scene-0000", log=logs.append) == path
    assert logs == []


def test_checksum_mismatch_keeps_nothing(apc_path, empty_places, monkeypatch):
    m = sample_data.manifest("apc-shelf-scene-0000")
    m["files"]["cam.info.txt"]["sha256"] = "0" * 64
    monkeypatch.setattr(sample_data, "manifest", lambda name: m)
    monkeypatch.setenv("CLIPFIELDS_SAMPLE_URL", _file_url(apc_path))
    with pytest.raises(ClipFieldsError, match="checksum mismatch"):
        sample_data.get_sample_scene("apc-shelf-scene-0000", log=lambda s: None)
    assert not any((empty_places / "cache" / "data").iterdir())


def test_no_download_gives_where_it_looked(empty_places):
    with pytest.raises(ClipFieldsError, match="not found"):
        sample_data.get_sample_scene("apc-shelf-scene-0000", download=False)
