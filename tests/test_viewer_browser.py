"""The web viewer in a real browser: headless Chromium (Debian's ``chromium`` +
``chromium-driver``, driven by selenium) opens the page served for a real run, types a query,
and the test checks (1) the page received one score per point it drew and marks the same best
point as the Python API, and (2) a screenshot of the page shows the cloud in heatmap colours.
On open the camera frames the scene (its bounding box projects inside the canvas, filling a good
part of it) and the page lists the memory's objects; on an updated run (the two-capture room of
``tests/test_update.py``) the list marks the moved chair, the new lamp and the gone plant, and a
click on an object outlines and frames it.

Chromium missing is a failure that says how to install it (``make setup-browser``), never a skip.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from clipfields.server import ServerThread, bind_socket, create_app, prepare_memory

CHROMIUM = os.environ.get("CLIPFIELDS_CHROMIUM", "/usr/bin/chromium")
CHROMEDRIVER = os.environ.get("CLIPFIELDS_CHROMEDRIVER", "/usr/bin/chromedriver")
INSTALL = "run `make setup-browser` (apt-get install -y chromium chromium-driver)"
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
    "--enable-unsafe-swiftshader",  # software WebGL (no GPU in CI)
    "--window-size=1000,750",
]
#: Where the screenshot is also copied for people to look at (pytest's tmp folder otherwise).
SCREENSHOT_COPY = os.environ.get("CLIPFIELDS_SCREENSHOT_COPY")


@pytest.fixture(scope="module")
def demo_run(demo_run_dir):
    return demo_run_dir


@pytest.fixture(scope="module")
def updated_run(tmp_path_factory):
    """The two-capture room of ``tests/test_update.py`` at 64x48: a small field trained 100
    steps on the first capture, then updated 50 steps with the second (the chair moved, the
    plant gone, a lamp new, the bookshelf out of view)."""
    from benchmarks.apartment import write_apartment
    from clipfields.dataset import BuildConfig, build_dataset
    from clipfields.field import FieldConfig, HashGridConfig
    from clipfields.train import TrainConfig, train
    from clipfields.update import UpdateConfig, update_run
    from test_update import AFTER, BEFORE, FIRST_YAWS, SECOND_YAWS, poses, room

    root = tmp_path_factory.mktemp("viewer-update")
    write_apartment(root / "cap1", width=64, height=48, apt=room(BEFORE), poses=poses(FIRST_YAWS))
    write_apartment(root / "cap2", width=64, height=48, apt=room(AFTER), poses=poses(SECOND_YAWS))
    bc = BuildConfig(labels="gt", clip="none", text_encoder="minilm")
    ds = build_dataset(root / "cap1", root / "run" / "dataset", bc, progress=False)
    fc = FieldConfig(grid=HashGridConfig(levels=8, log2_table_size=14), hidden=64)
    tc = TrainConfig(steps=100, stop="steps", batch_size=2048, precision="fp32")
    train(ds.path, root / "run", tc, fc, progress=False)
    update_run(root / "run", root / "cap2", bc, UpdateConfig(steps=50), progress=False)
    return root / "run"


@pytest.fixture()
def browser(tmp_path):
    for path, what in ((CHROMIUM, "Chromium"), (CHROMEDRIVER, "chromedriver")):
        if not Path(path).is_file():
            pytest.fail(f"{what} not found at {path}: {INSTALL}", pytrace=False)
    try:
        from selenium import webdriver
        from selenium.webdriver.chrome.options import Options
        from selenium.webdriver.chrome.service import Service
    except ImportError:
        pytest.fail("selenium is not installed: pip install -e '.[dev]'", pytrace=False)
    os.environ.setdefault("SE_OFFLINE", "true")  # never let Selenium Manager download anything
    opts = Options()
    opts.binary_location = CHROMIUM
    for flag in FLAGS:
        opts.add_argument(flag)
    opts.add_argument(f"--user-data-dir={tmp_path / 'chromium-profile'}")
    driver = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=opts)
    driver.set_page_load_timeout(60)
    try:
        yield driver
    finally:
        driver.quit()


def _wait_status(driver, wanted: str, timeout: float = 90.0):
    from selenium.webdriver.support.ui import WebDriverWait

    def status(d):
        s = d.execute_script("return document.body.dataset.status")
        if s == "error":
            msg = d.execute_script("return window.clipfieldsViewer.error")
            pytest.fail(f"the viewer reported an error: {msg}")
        return s == wanted

    WebDriverWait(driver, timeout, poll_frequency=0.2).until(status)


def _listed(driver) -> list[dict]:
    """The object list as the page shows it: one ``{label, count, change, seen}`` per row."""
    rows = driver.execute_script(
        "return [...document.querySelectorAll('#objects li')].map(li => ({"
        " label: li.querySelector('.label').textContent,"
        " count: li.querySelector('.count').textContent, change: li.dataset.change,"
        " seen: li.querySelector('.seen').textContent}));"
    )
    for r in rows:
        r["count"] = int("".join(c for c in r["count"] if c.isdigit()))
    return rows


def _projected_box(driver, lo, hi) -> np.ndarray:
    """``[8,3]`` the corners of the box ``lo..hi`` (metres) in the page camera's normalised
    device coordinates (x, y in [-1, 1] inside the canvas)."""
    corners = [[(hi if k & b else lo)[i] for i, b in enumerate((1, 2, 4))] for k in range(8)]
    return np.array(
        driver.execute_script(
            "return arguments[0].map(p => window.clipfieldsViewer.project(p));",
            [[float(v) for v in c] for c in corners],
        )
    )


def _assert_framed(ndc: np.ndarray, min_span: float):
    """Every corner inside the canvas and in front of the camera, and the box spanning at
    least ``min_span`` (of 2) of the canvas's width or height."""
    assert (np.abs(ndc) <= 1.0).all(), ndc
    span = ndc[:, :2].max(0) - ndc[:, :2].min(0)
    assert span.max() >= min_span, span


def _heat_pixels(png: Path, stops, mask_box, tol: float = 14.0):
    """Pixels of ``png`` (outside ``mask_box`` = the control panel) whose colour lies within
    ``tol`` of the page's colormap: returns ``(count, positions t in [0,1] of those pixels)``."""
    img = np.asarray(Image.open(png).convert("RGB"), dtype=np.float32)
    h, w, _ = img.shape
    keep = np.ones((h, w), bool)
    x0, y0, x1, y1 = mask_box
    keep[max(0, y0) : y1, max(0, x0) : x1] = False
    ts = np.linspace(0, 1, 256)
    lut = np.stack([np.interp(ts, [s[0] for s in stops], [s[1][k] for s in stops]) for k in range(3)], 1)  # fmt: skip
    px = img[keep]
    d2 = ((px[:, None, :] - lut[None, :, :]) ** 2).sum(-1)  # [P,256]
    near = d2.min(1) <= tol * tol
    return int(near.sum()), ts[d2[near].argmin(1)]


@pytest.mark.slow
def test_viewer_shows_the_heatmap_of_a_typed_query(demo_run, browser, tmp_path):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys

    import clipfields

    mem = prepare_memory(clipfields.load(demo_run, progress=False))
    with ServerThread(create_app(mem, run_name="demo"), bind_socket("127.0.0.1", 0)) as srv:
        browser.get(srv.url + "viewer/")
        _wait_status(browser, "ready")
        n = int(browser.execute_script("return window.clipfieldsViewer.pointCount"))
        assert n == mem.num_points  # below the cap, every point is drawn
        # the camera frames the scene; the list holds the memory's objects, none marked (no
        # update)
        _assert_framed(_projected_box(browser, mem.xyz.min(0), mem.xyz.max(0)), 1.0)
        listed = _listed(browser)
        want_objects = sorted((o.label, o.point_count) for o in mem.objects()[0])
        assert sorted((r["label"], r["count"]) for r in listed) == want_objects
        assert not any(r["change"] for r in listed)
        before = tmp_path / "viewer-before.png"
        assert browser.save_screenshot(str(before))

        box = browser.find_element(By.ID, "query")
        box.send_keys("tissue box", Keys.ENTER)
        _wait_status(browser, "scored")
        after = tmp_path / "viewer-heatmap.png"
        assert browser.save_screenshot(str(after))
        state = browser.execute_script(
            "const s = window.clipfieldsViewer;"
            "return {n: s.scoredCount, q: s.query, best: s.best, range: s.scoreRange,"
            " goal: s.goal, stops: s.stops, scored: document.body.dataset.scored,"
            " markers: s.markerNames, found: s.found, object: s.object,"
            " text: document.getElementById('result').textContent};"
        )
        panel = browser.execute_script(
            "const r = document.getElementById('panel').getBoundingClientRect();"
            "return [r.left, r.top, r.right, r.bottom].map(v => Math.ceil(v * devicePixelRatio));"
        )
    if SCREENSHOT_COPY:
        shutil.copy(after, SCREENSHOT_COPY)
        shutil.copy(before, str(SCREENSHOT_COPY).replace(".png", "-before.png"))

    # the page received one score per drawn point, for this query, and marks the API's answer
    want = mem.query("tissue box", top_k=5)
    assert state["n"] == n and state["scored"] == str(n) and state["q"] == "tissue box"
    np.testing.assert_allclose(state["range"], [want.scores.min(), want.scores.max()], atol=1e-5)
    np.testing.assert_allclose(state["best"], want.best, atol=1e-6)
    assert "best" in state["markers"]
    # the best object: named in the panel, its 3D box outlined
    assert state["found"] is want.found is True
    assert state["object"]["label"] == want.object.label and "object" in state["markers"]
    assert f"object  {want.object.label}" in state["text"]
    if state["goal"] is not None:  # the planner found a standing place: it is drawn too
        assert "goal" in state["markers"]

    # the screenshot: scene colours before, heatmap colours after (panel masked out)
    assert Image.open(after).format == "PNG"
    x0, y0, x1, y1 = panel
    mask = (x0 - 2, y0 - 2, x1 + 2, y1 + 2)
    count_before, _ = _heat_pixels(before, state["stops"], mask)
    count_after, ts = _heat_pixels(after, state["stops"], mask)
    assert count_after >= 2000, (count_before, count_after)
    assert count_after >= 5 * max(count_before, 1), (count_before, count_after)
    # a heatmap, not a flat recolouring: both ends of the colormap are on screen
    assert (ts < 0.35).sum() >= 100 and (ts > 0.65).sum() >= 50, np.histogram(ts, 5)
    diff = np.abs(
        np.asarray(Image.open(after).convert("RGB"), np.int16)
        - np.asarray(Image.open(before).convert("RGB"), np.int16)
    ).sum(-1)
    assert (diff > 30).mean() > 0.02  # the picture changed


@pytest.mark.slow
def test_viewer_lists_the_objects_and_marks_what_the_update_changed(updated_run, browser):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    import clipfields
    from clipfields.viewer import object_list

    mem = prepare_memory(clipfields.load(updated_run, progress=False))
    assert mem.observations is not None and len(mem.observations.captures) == 2
    with ServerThread(create_app(mem, run_name="room"), bind_socket("127.0.0.1", 0)) as srv:
        browser.get(srv.url + "viewer/")
        _wait_status(browser, "ready")
        _assert_framed(_projected_box(browser, mem.xyz.min(0), mem.xyz.max(0)), 1.0)
        listed = _listed(browser)
        update = browser.execute_script("return document.getElementById('update').textContent")

        # click the moved chair: outlined (its old place marked) and framed
        browser.find_element(By.CSS_SELECTOR, '#objects li[data-change="moved"]').click()
        WebDriverWait(browser, 30, poll_frequency=0.2).until(
            lambda d: d.execute_script("return document.body.dataset.selected") is not None
        )
        selected = browser.execute_script("return window.clipfieldsViewer.selected")
        chair_ndc = _projected_box(browser, selected["box"]["min"], selected["box"]["max"])
        scene_ndc = _projected_box(browser, mem.xyz.min(0), mem.xyz.max(0))

    # the list is the served memory's objects (label, point count) and its gone groups
    objects, _ = mem.objects()
    served = object_list(mem)
    assert sorted((r["label"], r["count"]) for r in listed if r["change"] != "gone") == sorted(
        (o.label, o.point_count) for o in objects
    )
    marks = {r["label"]: r["change"] for r in listed if r["change"]}
    assert marks == {"chair": "moved", "lamp": "new", "potted plant": "gone"}, listed
    assert update.startswith("update 1: 1 moved, 1 new, 1 gone"), update
    gone = next(r for r in listed if r["change"] == "gone")
    assert gone["count"] == served["gone"][0]["point_count"] > 0
    assert "gone in capture 1" in gone["seen"] and "last seen in capture 0" in gone["seen"]
    seen = {r["label"]: r["seen"] for r in listed if not r["change"]}
    assert seen["bookshelf"].startswith("last seen: capture 0")  # never in the second's view
    assert seen["sofa"].startswith("last seen: capture 1")
    # the chair, clicked: outlined with its old place, framed (inside the canvas, filling more of
    # it than the whole scene does, which now reaches past the canvas)
    assert selected["label"] == "chair" and selected["change"] == "moved"
    assert "selected" in selected["highlight"] and "moved-from" in selected["highlight"]
    _assert_framed(chair_ndc, 0.6)
    assert (np.abs(scene_ndc[:, :2]) > 1.0).any()
