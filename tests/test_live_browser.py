"""The live page in headless Chromium (Selenium): what a person at the endomicroscope sees.

A LiveServer is fed by a test producer publishing synthetic slices (a growing MIP of a
few blobs) and a fake overview render that draws its rotation (a bar at the angle about
y, the angles written in); the page is loaded, and the test watches the live image change
slice by slice, drags the overview and sees a new frame with the rotation changed, sees
the quality plots and a warning, the report at the end, and the page reconnecting after
the server restarts.  Screenshots go to pytest's tmp_path and, when LSCEM_ARTEFACTS is
set, to $LSCEM_ARTEFACTS/live/.

Skips where selenium, chromium or chromedriver is missing (.ci/run installs them as root).
"""

from __future__ import annotations

import io
import math
import os
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("selenium", reason="selenium is not installed (pip install -e '.[test]')")
pytest.importorskip("aiohttp", reason="aiohttp is not installed")

from PIL import Image, ImageDraw  # noqa: E402
from selenium import webdriver  # noqa: E402
from selenium.common.exceptions import TimeoutException, WebDriverException  # noqa: E402
from selenium.webdriver.chrome.service import Service  # noqa: E402
from selenium.webdriver.common.action_chains import ActionChains  # noqa: E402
from selenium.webdriver.common.by import By  # noqa: E402
from selenium.webdriver.support.ui import Select, WebDriverWait  # noqa: E402

from lscem.live import LiveHub, LiveServer  # noqa: E402


def _which(*names):
    for n in names:
        p = shutil.which(n) or (f"/usr/bin/{n}" if os.access(f"/usr/bin/{n}", os.X_OK) else None)
        if p:
            return p
    return None


CHROMIUM = _which("chromium", "chromium-browser", "google-chrome")
DRIVER = _which("chromedriver")
pytestmark = pytest.mark.skipif(
    CHROMIUM is None or DRIVER is None,
    reason=f"headless browser tests need chromium and chromedriver (found chromium={CHROMIUM}, "
           f"chromedriver={DRIVER}; apt-get install chromium chromium-driver)")

N = 12                    # slices in the synthetic session
STEP = 3.0
SIZE = 96


# --------------------------------------------------------------------------
# synthetic data
# --------------------------------------------------------------------------
def png_bytes(a: np.ndarray) -> bytes:
    b = io.BytesIO()
    Image.fromarray(a).save(b, format="PNG")
    return b.getvalue()


def blob_stack(n=N, size=SIZE, seed=3) -> np.ndarray:
    """(n, size, size) in 0..1: blobs at different depths, so the MIP grows."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size]
    vol = np.zeros((n, size, size), np.float32)
    for k in range(n):                          # at least one new blob per slice
        for _ in range(2):
            y, x, r = rng.uniform(8, size - 8), rng.uniform(8, size - 8), rng.uniform(3, 7)
            vol[k] += np.exp(-((yy - y) ** 2 + (xx - x) ** 2) / (2 * r * r))
    return np.clip(vol, 0, 1)


def fake_render(request: dict):
    """The overview 'render': a bar at the angle about y (cos ax shortens it), angles and
    mode written in."""
    ax, ay, az = request["rotate"]
    s = 160
    im = Image.new("RGB", (s, s), (6, 8, 12))
    d = ImageDraw.Draw(im)
    c, length = s / 2, 60 * request["zoom"]
    a = math.radians(ay)
    dx, dy = length * math.cos(a), length * math.sin(a) * math.cos(math.radians(ax))
    d.line((c - dx, c - dy, c + dx, c + dy), fill=(90, 190, 255), width=9)
    d.text((6, 6), f"{ax:.0f},{ay:.0f},{az:.0f} {request['mode']}", fill=(255, 255, 255))
    return png_bytes(np.asarray(im)), {"rotate": [ax, ay, az]}


INFO = {"slices": N, "step_um": STEP, "mode": "mip", "window": [0, 4095],
        "view": "0,0,0 96x96", "source": "synthetic blobs", "device": "test",
        "modes": ["mip", "minip", "alpha"],
        "overview_view": {"rotate": [30, 20, 0], "zoom": 1, "mode": "mip", "window": [0, 4095]},
        # as lscem.quality.Thresholds.as_dict() gives them (focus_ratio is relative: no line)
        "thresholds": {"max_shift_um": 2.0, "focus_ratio": 0.5, "focus_window": 8,
                       "max_saturated": 0.01, "min_snr": 4.0}}


class Session:
    """Publishes slice k on demand (the test steps it) or all at once."""

    def __init__(self, hub: LiveHub):
        self.hub = hub
        self.vol = blob_stack()
        self.k = 0

    def publish(self, k: int) -> None:
        hub, vol = self.hub, self.vol
        mip = (vol[:k].max(0) * 255).astype(np.uint8)
        arg = vol[:k].argmax(0) / max(1, N - 1)
        rgb = np.stack([mip * (1 - arg), mip * 0.6, mip * arg], -1).astype(np.uint8)
        z = STEP * (k - 1)
        hub.live(png_bytes(mip), k, {"depth_um": z})
        hub.coded(png_bytes(rgb), k)
        if k >= 2:
            hub.overview(png_bytes((vol[:k].mean(0) * 700).clip(0, 255).astype(np.uint8)), k,
                         {"rotate": [30, 20, 0]})
        warn = [{"kind": "motion", "message": "shift 2.9 µm exceeds 2 µm"}] if k == 4 else []
        hub.quality({"index": k - 1, "depth_um": z,
                     "shift_um": None if k == 1 else ([2.5, 1.5] if k == 4 else [0.2, -0.1]),
                     "focus": 0.8 - 0.02 * k, "snr": 12 - 0.5 * k, "saturated": 0.002 * k,
                     "mean": 800 * math.exp(-0.01 * z), "warnings": warn})
        hub.progress({"slice": k, "of": N, "depth_um": z, "relay": "stepped",
                      "faults": [{"device": "imager", "kind": "crc", "action": "re-requested"}]
                      if k >= 3 else [], "retries": 1 if k >= 3 else 0, "state": "acquiring"})
        self.k = k

    def finish(self) -> None:
        self.hub.progress({"state": "done", "relay": "idle"})
        self.hub.report({
            "totals": {"slices": N, "requested": N, "complete": True, "slices_per_s": 0.71,
                       "mean_period_s": 1.4, "capture_wall_s": 16.8},
            "faults": [{"device": "imager", "kind": "crc", "action": "re-requested"}],
            "error": None, "render_error": None,
            "renders": {"updates": N, "coalesced_updates": 0, "latency_ms": {"median": 40.0}},
            "outputs": {"recording": "out/recording.tif", "report": "out/session.json"},
            "viewer_changes": self.hub.viewer_changes()})


# --------------------------------------------------------------------------
# fixtures
# --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def browser():
    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1600,1000",
              "--hide-scrollbars", "--disable-dev-shm-usage", "--no-first-run",
              "--disable-extensions", "--disable-background-networking"):
        opts.add_argument(a)
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    try:
        drv = webdriver.Chrome(service=Service(DRIVER), options=opts)
    except WebDriverException as e:
        pytest.skip(f"chromium would not start under chromedriver: {str(e).splitlines()[0]}")
    drv.set_page_load_timeout(20)
    yield drv
    drv.quit()


@pytest.fixture
def shots(tmp_path, request):
    """save(name): a screenshot into tmp_path and $LSCEM_ARTEFACTS/live/."""
    folders = [tmp_path]
    if os.environ.get("LSCEM_ARTEFACTS"):
        folders.append(Path(os.environ["LSCEM_ARTEFACTS"]) / "live")

    def save(drv, name: str) -> Path:
        first = None
        for f in folders:
            f.mkdir(parents=True, exist_ok=True)
            p = f / f"{request.node.name}-{name}.png"
            drv.save_screenshot(str(p))
            first = first or p
        return first
    return save


def wait(drv, cond, timeout=10.0, what="condition"):
    try:
        return WebDriverWait(drv, timeout, poll_frequency=0.05).until(lambda d: cond(d))
    except TimeoutException:
        raise AssertionError(f"timed out waiting for {what}") from None


def attr(drv, el_id, name):
    return drv.find_element(By.ID, el_id).get_attribute(name)


def mean_level(drv, el_id) -> float:
    """The mean grey level of an image element as the page decoded it (canvas)."""
    return drv.execute_script("""
        const img = document.getElementById(arguments[0]);
        const c = document.createElement('canvas');
        c.width = img.naturalWidth; c.height = img.naturalHeight;
        const g = c.getContext('2d');
        g.drawImage(img, 0, 0);
        const d = g.getImageData(0, 0, c.width, c.height).data;
        let s = 0;
        for (let i = 0; i < d.length; i += 4) s += d[i];
        return s / (d.length / 4);""", el_id)


def severe_console(drv) -> list[str]:
    return [e["message"] for e in drv.get_log("browser") if e.get("level") == "SEVERE"]


# --------------------------------------------------------------------------
# tests
# --------------------------------------------------------------------------
def test_page_follows_a_session(browser, shots):
    drv = browser
    hub = LiveHub(title="lscem acquire: synthetic", info=INFO)
    sess = Session(hub)
    renders: list[dict] = []

    def render(req):
        renders.append(req)
        time.sleep(0.02)
        return fake_render(req)

    srv = LiveServer(hub, render=render).start()
    try:
        drv.get(srv.url)
        wait(drv, lambda d: d.find_element(By.TAG_NAME, "body").get_attribute("data-conn") == "ok",
             what="the page to connect")
        assert drv.title == "lscem acquire: synthetic"
        shots(drv, "0-waiting")

        # the live image, slice by slice
        levels = []
        for k in range(1, 7):
            sess.publish(k)
            wait(drv, lambda d: attr(d, "live-img", "data-version") == str(k),
                 what=f"live image version {k}")
            assert attr(drv, "live-img", "data-nz") == str(k)
            # the progress line comes in the state message, which may follow the image
            wait(drv, lambda d: d.find_element(By.ID, "p-slice").text == str(k),
                 what=f"progress at slice {k}")
            levels.append(mean_level(drv, "live-img"))
        assert all(b >= a for a, b in zip(levels, levels[1:])), levels   # a MIP only grows
        assert levels[-1] > levels[0] + 1.0, levels
        assert "after 6 of 12 slices" in drv.find_element(By.ID, "live-caption").text
        assert drv.find_element(By.ID, "p-depth").text == "15.0"
        assert "acquiring" in drv.find_element(By.ID, "state").get_attribute("class")
        assert drv.find_element(By.ID, "p-faults").text == "1"

        # quality: plots with a point per slice and the warning highlighted and listed
        wait(drv, lambda d: d.find_element(By.ID, "plots").get_attribute("data-rows") == "6",
             what="six quality rows")
        shift = drv.find_element(By.CSS_SELECTOR, '.plot[data-metric="shift_um"]')
        assert len(shift.find_elements(By.CSS_SELECTOR, "circle.warn")) == 1
        assert len(shift.find_elements(By.CSS_SELECTOR, "line.thr")) == 1      # max 2 µm
        assert len(drv.find_elements(By.CSS_SELECTOR, '.plot[data-metric="snr"] circle')) == 6
        assert len(drv.find_elements(By.CSS_SELECTOR, '.plot[data-metric="snr"] line.thr')) == 1
        assert len(drv.find_elements(By.CSS_SELECTOR, '.plot[data-metric="saturated"] line.thr')) == 1
        assert not drv.find_elements(By.CSS_SELECTOR, '.plot[data-metric="focus"] line.thr')
        # the newest saturated value (1.2 %) is past its 1 % line
        assert "over" in drv.find_element(
            By.CSS_SELECTOR, '.plot[data-metric="saturated"] .pv').get_attribute("class")
        warnings = drv.find_element(By.ID, "warnings")
        assert warnings.get_attribute("data-count") == "1"
        assert "motion" in warnings.text and "slice 4" in warnings.text
        assert drv.find_element(By.ID, "p-warnings").text == "1"

        # the overview: the session's own first, then dragged
        wait(drv, lambda d: attr(d, "ov-img", "data-source") == "session",
             what="the session's overview")
        shots(drv, "1-acquiring")
        before = attr(drv, "ov-img", "data-version")
        box = drv.find_element(By.ID, "ov-box")
        ActionChains(drv).move_to_element(box).click_and_hold().move_by_offset(40, 0) \
            .move_by_offset(40, 0).move_by_offset(40, 0).release().perform()
        wait(drv, lambda d: attr(d, "ov-img", "data-source") == "view",
             what="a turned overview frame")
        wait(drv, lambda d: not d.find_element(By.ID, "ov-busy").is_displayed(), what="idle")
        rot = [float(v) for v in attr(drv, "ov-img", "data-rotate").split(",")]
        assert rot[0] == pytest.approx(30, abs=0.5)          # horizontal drag: about y only
        assert rot[1] > 40, rot
        assert int(attr(drv, "ov-img", "data-version")) > int(before)
        assert renders and renders[-1]["rotate"] == rot
        assert "turned view" in drv.find_element(By.ID, "ov-caption").text
        ActionChains(drv).move_to_element(box).click_and_hold().move_by_offset(0, 60) \
            .release().perform()
        wait(drv, lambda d: float(attr(d, "ov-img", "data-rotate").split(",")[0]) > 40,
             what="a vertical drag to turn about x")
        # keys: arrows 5°, + zoom, then r back to the session's view
        ActionChains(drv).send_keys("+").perform()
        wait(drv, lambda d: renders[-1]["zoom"] == pytest.approx(1.1), what="zoom 1.1")
        assert "zoom 1.10×" in drv.find_element(By.ID, "ov-readout").text
        ay = renders[-1]["rotate"][1]
        ActionChains(drv).send_keys("\ue014").perform()           # arrow right
        wait(drv, lambda d: renders[-1]["rotate"][1] == pytest.approx(ay + 5, abs=1e-3),
             what="arrow right: 5° about y")
        shots(drv, "2-turned")
        # overview controls: mode alpha enables the transfer function, not the window
        Select(drv.find_element(By.ID, "c-mode")).select_by_value("alpha")
        wait(drv, lambda d: renders[-1]["mode"] == "alpha", what="an alpha request")
        assert not drv.find_element(By.ID, "c-lo").is_enabled()
        assert drv.find_element(By.ID, "c-tf").is_enabled()
        tf = drv.find_element(By.ID, "c-tf")
        tf.send_keys("100,900,0.2\n")
        drv.find_element(By.ID, "ov-box").click()                  # blur: change fires
        wait(drv, lambda d: renders[-1]["tf"] == "100,900,0.2", what="a tf request")
        drv.find_element(By.ID, "ov-box").click()
        ActionChains(drv).send_keys("r").perform()
        wait(drv, lambda d: attr(d, "ov-img", "data-source") == "session",
             what="r: back to the session's overview")
        assert drv.find_element(By.ID, "c-mode").get_attribute("value") == "mip"
        changes = hub.viewer_changes()
        assert len(changes) >= 5 and changes[-1]["rotate"] == [30.0, 20.0, 0.0]

        # the rest of the session, and the report
        for k in range(7, N + 1):
            sess.publish(k)
        sess.finish()
        wait(drv, lambda d: d.find_element(By.ID, "report-card").is_displayed(),
             what="the report")
        wait(drv, lambda d: attr(d, "live-img", "data-version") == str(N), what="the last slice")
        summary = drv.find_element(By.ID, "report-summary").text
        assert "12 / 12" in summary and "0.71 slices/s" in summary and "none" in summary
        line = drv.find_element(By.ID, "p-report").text
        assert "12/12 slices complete" in line and "1 fault" in line and "no errors" in line
        assert "done" in drv.find_element(By.ID, "state").get_attribute("class")
        assert drv.find_element(By.ID, "p-pct").text == "100%"
        assert '"viewer_changes"' in drv.find_element(By.ID, "report-json") \
            .get_attribute("textContent")
        shots(drv, "3-done")
        drv.find_element(By.ID, "show-coded").click()
        assert drv.find_element(By.ID, "coded-img").is_displayed()
        assert not drv.find_element(By.ID, "live-img").is_displayed()
        assert "hue = depth" in drv.find_element(By.ID, "live-caption").text
        drv.find_element(By.ID, "show-grey").click()
        assert severe_console(drv) == []
    finally:
        srv.stop()


def test_page_reconnects_after_a_restart(browser, shots):
    drv = browser
    hub = LiveHub(title="first", info=INFO)
    Session(hub).publish(3)
    srv = LiveServer(hub).start()
    port = srv.port
    try:
        drv.get(srv.url)
        wait(drv, lambda d: attr(d, "live-img", "data-version") == "1", what="the first image")
        assert not drv.find_element(By.ID, "ov-controls").is_displayed()     # not turnable
        assert "fixed" in drv.find_element(By.ID, "ov-note").text
        srv.stop()
        wait(drv, lambda d: d.find_element(By.TAG_NAME, "body").get_attribute("data-conn")
             in ("stopped", "down"), what="the page to see the server go")
        wait(drv, lambda d: "retry in" in d.find_element(By.ID, "conn").text or
             "retrying" in d.find_element(By.ID, "conn").text, what="a retry countdown")
        shots(drv, "stopped")
        hub2 = LiveHub(title="second", info=INFO)
        s2 = Session(hub2)
        for k in (1, 2):
            s2.publish(k)
        srv = LiveServer(hub2, port=port).start()
        wait(drv, lambda d: d.find_element(By.TAG_NAME, "body").get_attribute("data-conn") == "ok",
             timeout=15, what="the page to reconnect")
        # the restarted server counts from 1 again: the page still shows its newest
        wait(drv, lambda d: attr(d, "live-img", "data-version") == "2"
             and attr(d, "live-img", "data-nz") == "2", what="the new server's image")
        assert drv.title == "second"
        assert severe_console(drv) == [] or all("ws" in m or "WebSocket" in m
                                                for m in severe_console(drv))
    finally:
        srv.stop()


def test_page_with_a_token(browser, shots):
    drv = browser
    hub = LiveHub(title="tokened", info=INFO)
    Session(hub).publish(2)
    srv = LiveServer(hub, token="t0ken-for-test").start()
    try:
        drv.get(f"http://127.0.0.1:{srv.port}/")
        assert "403" in drv.find_element(By.TAG_NAME, "body").text
        drv.get(srv.url)
        wait(drv, lambda d: attr(d, "live-img", "data-version") == "1",
             what="the image fetched with the token")
        wait(drv, lambda d: attr(d, "ov-img", "data-version") == "1", what="the overview")
        shots(drv, "tokened")
    finally:
        srv.stop()


def test_many_slices_fast_page_keeps_up(browser):
    """A burst faster than the page can fetch: it skips to the newest, never falls behind."""
    drv = browser
    hub = LiveHub(title="burst", info={**INFO, "slices": 200})
    srv = LiveServer(hub).start()
    try:
        drv.get(srv.url)
        wait(drv, lambda d: d.find_element(By.TAG_NAME, "body").get_attribute("data-conn") == "ok",
             what="connect")
        pics = [png_bytes(np.full((64, 64), v, np.uint8)) for v in range(0, 250, 10)]
        t0 = time.perf_counter()
        worst = 0.0

        def produce():
            nonlocal worst
            for k in range(1, 201):
                t = time.perf_counter()
                hub.live(pics[k % len(pics)], k)
                hub.progress({"slice": k, "of": 200})
                worst = max(worst, time.perf_counter() - t)
                time.sleep(0.002)

        th = threading.Thread(target=produce)
        th.start()
        th.join(20)
        assert time.perf_counter() - t0 < 5 and worst < 0.05
        wait(drv, lambda d: attr(d, "live-img", "data-version") == "200", what="the newest")
        assert drv.find_element(By.ID, "p-slice").text == "200"
    finally:
        srv.stop()
