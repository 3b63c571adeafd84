"""Property-based corruption (issue 9): random byte damage to the PNG/JPEG/safetensors/JSON files
a capture, dataset or run is made of, and random values in their JSON, must give a clean
``ClipFieldsError`` (one line) or a correct result: never another exception (a crash).

``CLIPFIELDS_FUZZ_EXAMPLES`` scales the examples per property (default 25; derandomised, so a
run is reproducible and the counts in the summary are exact).
"""

from __future__ import annotations

import json
import os
import shutil

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from relhelp import build_base

import clipfields
from clipfields.dataset import load_dataset
from clipfields.errors import ClipFieldsError
from clipfields.io import open_capture
from clipfields.train import load_field
from conftest import count

N = int(os.environ.get("CLIPFIELDS_FUZZ_EXAMPLES", "25"))
FUZZ = settings(
    max_examples=N,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    return build_base(tmp_path_factory.mktemp("fuzzbase"))


@st.composite
def damage(draw, size: int):
    """A list of edits to a file of ``size`` bytes: bit flips, overwrites, a truncation, an
    insertion; at least one edit."""
    ops = draw(
        st.lists(
            st.one_of(
                st.tuples(st.just("flip"), st.integers(0, size - 1), st.integers(1, 255)),
                st.tuples(st.just("zero"), st.integers(0, size - 1), st.integers(1, 64)),
                st.tuples(st.just("cut"), st.integers(0, size - 1), st.just(0)),
                st.tuples(
                    st.just("insert"), st.integers(0, size), st.binary(min_size=1, max_size=16)
                ),
            ),
            min_size=1,
            max_size=4,
        )
    )
    return ops


def apply(data: bytes, ops) -> bytes:
    b = bytearray(data)
    for op, pos, arg in ops:
        pos = min(pos, len(b))
        if op == "flip" and pos < len(b):
            b[pos] ^= arg
        elif op == "zero":
            b[pos : pos + arg] = bytes(len(b[pos : pos + arg]))
        elif op == "cut":
            del b[pos:]
        elif op == "insert":
            b[pos:pos] = arg
    return bytes(b)


def clean(fn, kind):
    """Run ``fn``; a ClipFieldsError must be one line. Returns True if it raised one."""
    count(kind)
    try:
        fn()
    except ClipFieldsError as e:
        assert "\n" not in str(e), str(e)
        return True
    return False


def fresh(src, dst):
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst)
    return dst


SIZES = {}


def _size(p):
    return SIZES.setdefault(str(p), p.stat().st_size)


# --- images in a capture -------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["frame-000002.color.png", "frame-000002.depth.png"])
def test_corrupt_png_in_a_capture(base, tmp_path, name):
    src = base["cap"] / name
    orig = src.read_bytes()

    @FUZZ
    @given(ops=damage(len(orig)))
    def prop(ops):
        cap = fresh(base["cap"], tmp_path / "cap")
        (cap / name).write_bytes(apply(orig, ops))
        raised = clean(lambda: open_capture(cap).read(2), "fuzzed PNG files")
        if raised:
            return
        # decoded: it is a valid frame (the reader validated it)

    prop()


def test_corrupt_jpeg_in_a_capture(tmp_path):
    from iosynth import write_scannet

    root = tmp_path / "scan"
    write_scannet(root, n=2, labels=False)
    orig = (root / "color" / "1.jpg").read_bytes()

    @FUZZ
    @given(ops=damage(len(orig)))
    def prop(ops):
        (root / "color" / "1.jpg").write_bytes(apply(orig, ops))
        clean(lambda: open_capture(root).read(1), "fuzzed JPEG files")

    prop()


# --- safetensors -----------------------------------------------------------------------------


def test_corrupt_weights_never_load(base, tmp_path):
    """``load_field`` parses any damage cleanly; ``clipfields.load`` (what query/segment/serve
    use) refuses every damaged file, because the checksum in state.json no longer matches."""
    orig = (base["run"] / "model.safetensors").read_bytes()
    run = fresh(base["run"], tmp_path / "run")

    @FUZZ
    @given(ops=damage(len(orig)))
    def prop(ops):
        bad = apply(orig, ops)
        (run / "model.safetensors").write_bytes(bad)
        clean(lambda: load_field(run, backend="torch"), "fuzzed safetensors files")
        if bad != orig:
            assert clean(lambda: clipfields.load(run, progress=False), "fuzzed safetensors files")

    prop()


def test_corrupt_dataset_shard(base, tmp_path):
    shard = sorted((base["ds"] / "points").glob("*.safetensors"))[0]
    rel = shard.relative_to(base["ds"])
    orig = shard.read_bytes()
    ds = fresh(base["ds"], tmp_path / "ds")

    @FUZZ
    @given(ops=damage(len(orig)))
    def prop(ops):
        bad = apply(orig, ops)
        (ds / rel).write_bytes(bad)
        clean(lambda: load_dataset(ds, verify=False), "fuzzed safetensors files")
        if bad != orig:  # with verification (the default) every change is refused
            assert clean(lambda: load_dataset(ds), "fuzzed safetensors files")

    prop()


# --- JSON: bytes, then values ------------------------------------------------------------------

json_values = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**40), 2**40) | st.floats() | st.text(max_size=8),
    lambda kids: (
        st.lists(kids, max_size=3) | st.dictionaries(st.text(max_size=5), kids, max_size=3)
    ),
    max_leaves=6,
)


def _paths(obj, prefix=()):
    """Every key path in a JSON object (dicts and lists)."""
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:4]):
            yield from _paths(v, (*prefix, i))


def _set(obj, path, value):
    if not path:
        return value
    cur = obj
    for k in path[:-1]:
        cur = cur[k]
    cur[path[-1]] = value
    return obj


def _json_fuzz(orig_text: str, skip=()):
    obj = json.loads(orig_text)
    paths = [p for p in _paths(obj) if not (p and p[0] in skip)]
    byte_ops = damage(len(orig_text.encode()))
    value_edit = st.tuples(st.sampled_from(paths), json_values)

    @st.composite
    def strategy(draw):
        if draw(st.booleans()):
            return apply(orig_text.encode(), draw(byte_ops))
        path, value = draw(value_edit)
        o = _set(json.loads(orig_text), path, value)
        return json.dumps(o).encode()

    return strategy()


def test_run_config_json_values(base, tmp_path):
    """Values of config.json other than the field shape (a huge ``field.hidden`` or table size
    makes ``load_field`` allocate the model before checking it: see the subprocess test
    below), and random bytes anywhere in it."""
    orig = (base["run"] / "config.json").read_text()
    run = fresh(base["run"], tmp_path / "run")

    @FUZZ
    @given(data=_json_fuzz(orig, skip=("field",)))
    def prop(data):
        (run / "config.json").write_bytes(data)
        clean(lambda: load_field(run, backend="torch"), "fuzzed JSON files")

    prop()


def test_dataset_meta_json_values(base, tmp_path):
    orig = (base["ds"] / "meta.json").read_text()
    ds = fresh(base["ds"], tmp_path / "ds")

    @FUZZ
    @given(data=_json_fuzz(orig))
    def prop(data):
        (ds / "meta.json").write_bytes(data)
        clean(lambda: load_dataset(ds), "fuzzed JSON files")

    prop()


def test_labelme_json_values(base, tmp_path):
    from clipfields.labels.labelme import LabelMeSource
    from labels.synth import make_frame

    orig = (base["lm"] / "frame-000001.json").read_text()
    lm = fresh(base["lm"], tmp_path / "lm")
    frame = make_frame(1)

    @FUZZ
    @given(data=_json_fuzz(orig))
    def prop(data):
        (lm / "frame-000001.json").write_bytes(data)

        def go():
            src = LabelMeSource(lm)
            if 1 in src.files:
                src(frame)

        clean(go, "fuzzed JSON files")

    prop()


def test_manifest_json_values(tmp_path):
    from iosynth import write_frames_folder

    root = tmp_path / "m"
    write_frames_folder(root, n=2)
    orig = json.dumps({"rgb": "img/*.png", "depth": "dep/*.png", "depth_scale": 4000,
                       "poses": "cam/*.txt", "intrinsics": "K.txt"})  # fmt: skip

    @FUZZ
    @given(data=_json_fuzz(orig))
    def prop(data):
        (root / "clipfields.json").write_bytes(data)
        clean(lambda: open_capture(root, format="manifest").read(0), "fuzzed JSON files")

    prop()
