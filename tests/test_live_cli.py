"""``lscem acquire --serve`` and ``lscem view`` as a user runs them (subprocesses).

The session is the emulator replaying the phantom; a page is an aiohttp WebSocket client
(and, where Chromium is installed, a real headless browser).  What the page shows is
checked against what the session wrote to its folder (the live PNGs, session.json), not
against the server's own state.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

aiohttp = pytest.importorskip("aiohttp")

N = 8
BASE = ["--phantom-shape", f"{N}x96x96", "--size", "96x96", "--overview-size", "96x96",
        "--quiet"]


def lscem(*args, **kw) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen([sys.executable, "-m", "lscem.cli", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, **kw)


def first_line(p: subprocess.Popen, timeout=120.0) -> str:
    """The first stdout line (the URL), or fail with the process's stderr."""
    import selectors

    sel = selectors.DefaultSelector()
    sel.register(p.stdout, selectors.EVENT_READ)
    if not sel.select(timeout):
        p.kill()
        raise AssertionError(f"no URL within {timeout} s: {p.stderr.read()[-2000:]}")
    line = p.stdout.readline()
    assert line, f"no output: {p.stderr.read()[-2000:]}"
    return line.strip()


def url_path(url: str, path: str) -> str:
    base, _, q = url.partition("?")
    return base.rstrip("/") + path + (("?" + q) if q else "")


async def follow(url: str, *, view_at: int | None = None, leave_after: int | None = None,
                 timeout=180.0) -> dict:
    """A page: every notice; each live image fetched; optionally a view request once the
    live image holds ``view_at`` slices; optionally leave after that many messages."""
    got = {"live": [], "live_png": {}, "overview": [], "states": 0, "quality": {},
           "report": None, "view_seq": None}
    async with aiohttp.ClientSession() as http:
        async with http.ws_connect(url_path(url, "/ws")) as ws:
            t_end = time.monotonic() + timeout
            n = 0
            while time.monotonic() < t_end:
                try:
                    msg = await ws.receive(timeout=5)
                except asyncio.TimeoutError:
                    continue
                if msg.type != aiohttp.WSMsgType.TEXT:
                    break
                m = json.loads(msg.data)
                n += 1
                kind = m["type"]
                if kind == "state":
                    got["states"] += 1
                    for r in m["quality"]:
                        got["quality"][r["index"]] = r
                    if m["report"] is not None:
                        got["report"] = m["report"]
                elif kind == "live":
                    async with http.get(url_path(url, "/img/live")) as r:
                        body = await r.read()
                        nz = int(r.headers["X-Lscem-Nz"])
                    got["live"].append(nz)
                    got["live_png"][nz] = body
                    if view_at is not None and nz >= view_at and got["view_seq"] is None:
                        got["view_seq"] = 7
                        await ws.send_json({"type": "view", "seq": 7,
                                            "rotate": [10.0, -40.0, 0.0], "zoom": 1.5})
                elif kind == "overview":
                    got["overview"].append(m)
                elif kind == "quality":
                    for r in m["rows"]:
                        got["quality"][r["index"]] = r
                elif kind == "report":
                    got["report"] = m["report"]
                    break
                if leave_after is not None and n >= leave_after:
                    break
    return got


async def reported_state(url: str, timeout: float = 60.0) -> dict:
    """The page's state (``/state.json``) once it holds the session's report."""
    async with aiohttp.ClientSession() as http:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            async with http.get(url_path(url, "/state.json")) as r:
                st = await r.json()
            if st["report"] is not None:
                return st
            await asyncio.sleep(0.1)
    raise AssertionError("no report on the page")


def decode(png: bytes) -> np.ndarray:
    import io

    with Image.open(io.BytesIO(png)) as im:
        return np.asarray(im)


def test_acquire_serves_the_session(tmp_path):
    out = tmp_path / "out"
    p = lscem("acquire", *BASE, "--interval", "0.3", "--out", str(out), "--serve", "0",
              "--serve-linger", "1", "--inject-motion", "0.8,-0.5", "--motion-correct")
    url = first_line(p)
    assert url.startswith("http://127.0.0.1:") and "token" not in url    # loopback: none
    got = asyncio.run(follow(url, view_at=4))
    stdout, stderr = p.communicate(timeout=120)
    assert p.returncode == 0, stderr
    # the live image, slice by slice, is what the session wrote as slices/acc-NNNN.png
    assert got["live"] == sorted(got["live"]) and got["live"][-1] == N
    assert len(got["live"]) >= N // 2              # a page may skip, never go back
    for nz, png in got["live_png"].items():
        with Image.open(out / "slices" / f"acc-{nz:04d}.png") as im:
            np.testing.assert_array_equal(decode(png), np.asarray(im))
    # the turned overview arrived for the request, and the report records the change
    turned = [m for m in got["overview"] if m.get("source") == "view" and m.get("seq") == 7]
    assert turned and turned[-1]["info"]["rotate"] == [10.0, -40.0, 0.0]
    rep = json.loads((out / "session.json").read_text())
    changes = rep["live_page"]["viewer_changes"]
    assert any(c["rotate"] == [10.0, -40.0, 0.0] and c["zoom"] == 1.5 for c in changes)
    # quality rows for every slice, the same as the report's; the report on the page
    assert sorted(got["quality"]) == list(range(N))
    assert [r["index"] for r in rep["quality"]["rows"]] == list(range(N))
    assert got["report"]["totals"]["slices"] == N and got["report"]["motion"]["corrected"]
    # --quiet: after the URL (read above, the first line) comes the summary alone
    lines = [ln for ln in stdout.splitlines() if ln.strip()]
    assert lines[0].startswith(f"{N}/{N} slices"), lines
    assert all(ln.startswith("quality: ") for ln in lines[1:]), lines   # rows dropped, if any


def test_a_page_that_leaves_and_a_token(tmp_path):
    """Bound beyond loopback a token is printed in the URL and required; a page that
    disconnects mid-session disturbs nothing: every slice is acquired, exit status 0."""
    out = tmp_path / "out"
    p = lscem("acquire", *BASE, "--interval", "0.25", "--out", str(out), "--serve",
              "0.0.0.0:0")
    url = first_line(p)
    assert "?token=" in url
    port = int(url.split("://", 1)[1].split("/", 1)[0].rsplit(":", 1)[1])
    token = url.split("?token=", 1)[1]
    local = f"http://127.0.0.1:{port}/"

    async def probe():
        async with aiohttp.ClientSession() as http:
            for path in ("", "app.js", "img/live", "state.json", "ws"):
                async with http.get(local + path) as r:
                    assert r.status == 403, path
            async with http.get(local + f"state.json?token={token}") as r:
                assert r.status == 200

    asyncio.run(probe())
    got = asyncio.run(follow(f"{local}?token={token}", leave_after=3))
    assert got["states"] >= 1         # (a second when the session tells its info)
    _, stderr = p.communicate(timeout=120)
    assert p.returncode == 0, stderr
    rep = json.loads((out / "session.json").read_text())
    assert rep["totals"]["complete"] and rep["totals"]["slices"] == N


def test_serve_usage_errors(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        busy = s.getsockname()[1]
        for args, match in (
                (["--serve", "nonsense:port"], "--serve"),
                (["--serve", str(busy)], "in use"),
                (["--quality-thresholds", "shift=x"], "--quality-thresholds"),
                (["--inject-motion", "1"], "--inject-motion"),
                (["--source", "usb", "--inject-motion", "1,1"], "does not apply to --source usb")):
            p = lscem("acquire", *BASE, "--interval", "0", "--out", str(tmp_path / "o"), *args)
            _, err = p.communicate(timeout=120)
            assert p.returncode == 2, (args, err)
            assert match in err, (args, err)
            assert not (tmp_path / "o" / "recording.tif").exists()


def test_view_a_finished_recording(tmp_path):
    out = tmp_path / "out"
    p = lscem("acquire", *BASE, "--interval", "0", "--out", str(out))
    _, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    rec = out / "recording.tif"
    # --json: the quality report of every slice
    p = lscem("view", str(rec), "--json")
    stdout, err = p.communicate(timeout=120)
    assert p.returncode == 0, err
    q = json.loads(stdout)["quality"]
    assert [r["index"] for r in q["rows"]] == list(range(N))
    session_rows = json.loads((out / "session.json").read_text())["quality"]["rows"]
    for a, b in zip(q["rows"], session_rows):      # the same metrics offline as online
        assert a["focus"] == pytest.approx(b["focus"], rel=1e-6)
        assert a["snr"] == pytest.approx(b["snr"], rel=1e-6)
    # --serve: the page of the finished stack, with the session's report beside it
    p = lscem("view", str(rec), "--size", "96x96", "--serve", "0", "--serve-linger", "30")
    url = first_line(p)

    async def look():
        async with aiohttp.ClientSession() as http:
            for _ in range(200):
                async with http.get(url_path(url, "/state.json")) as r:
                    st = await r.json()
                if st["report"] is not None and st["images"]["overview"] is not None:
                    break
                await asyncio.sleep(0.1)
            async with http.get(url_path(url, "/img/live")) as r:
                live = decode(await r.read())
            return st, live

    try:
        st, live = asyncio.run(look())
    finally:
        p.terminate()
        p.communicate(timeout=60)
    assert st["report"]["totals"]["slices"] == N          # session.json, beside it
    assert st["progress"]["state"] == "done" and len(st["quality"]) == N
    with Image.open(out / "slices" / f"acc-{N:04d}.png") as im:
        # the full render equals the session's last live image (accumulation is exact)
        assert np.abs(live.astype(int) - np.asarray(im).astype(int)).max() <= 1


# --------------------------------------------------------------------------
# a real browser on a real session
# --------------------------------------------------------------------------
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
DRIVER = shutil.which("chromedriver")


@pytest.mark.skipif(CHROMIUM is None or DRIVER is None,
                    reason="needs chromium and chromedriver (apt-get install chromium "
                           "chromium-driver; .ci/run does as root)")
def test_browser_watches_an_emulated_session(tmp_path):
    pytest.importorskip("selenium")
    from selenium import webdriver
    from selenium.common.exceptions import TimeoutException, WebDriverException
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.action_chains import ActionChains
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    folders = [tmp_path / "shots"]
    if os.environ.get("LSCEM_ARTEFACTS"):
        folders.append(Path(os.environ["LSCEM_ARTEFACTS"]) / "live")

    def shot(drv, name):
        for f in folders:
            f.mkdir(parents=True, exist_ok=True)
            drv.save_screenshot(str(f / f"session-{name}.png"))

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1600,1000",
              "--disable-dev-shm-usage", "--no-first-run"):
        opts.add_argument(a)
    try:
        drv = webdriver.Chrome(service=Service(DRIVER), options=opts)
    except WebDriverException as e:
        pytest.skip(f"chromium would not start: {str(e).splitlines()[0]}")
    n = 16
    p = lscem("acquire", "--phantom-shape", f"{n}x256x256", "--size", "256x256",
              "--overview-size", "256x256", "--quiet", "--interval", "0.5",
              "--out", str(tmp_path / "out"), "--serve", "0", "--serve-linger", "20")
    try:
        url = first_line(p)
        drv.get(url)

        def until(cond, what, timeout=60):
            try:
                return WebDriverWait(drv, timeout, poll_frequency=0.05).until(lambda d: cond(d))
            except TimeoutException:
                raise AssertionError(f"timed out waiting for {what}") from None

        def live_nz():
            v = drv.find_element(By.ID, "live-img").get_attribute("data-nz")
            return int(v) if v else 0

        seen = []
        dragged = False
        while not seen or seen[-1] < n:
            until(lambda d: live_nz() > (seen[-1] if seen else 0), "the next live image")
            seen.append(live_nz())
            if len(seen) == 3:
                shot(drv, "acquiring")
            if len(seen) >= 4 and not dragged:
                # drag the overview mid-session: a new frame of the turned view
                before = drv.find_element(By.ID, "ov-img").get_attribute("data-version")
                ActionChains(drv).move_to_element(drv.find_element(By.ID, "ov-box")) \
                    .click_and_hold().move_by_offset(90, 0).release().perform()
                until(lambda d: d.find_element(By.ID, "ov-img").get_attribute("data-source")
                      == "view" and d.find_element(By.ID, "ov-img").get_attribute(
                          "data-version") != before, "the turned overview")
                rot = [float(a) for a in drv.find_element(By.ID, "ov-img")
                       .get_attribute("data-rotate").split(",")]
                assert rot[1] != 20.0 and rot[0] == pytest.approx(30.0, abs=3)  # about y
                shot(drv, "turned")
                dragged = True
        assert len(seen) >= n // 2 and seen == sorted(seen)   # slice by slice, in order
        until(lambda d: d.find_element(By.TAG_NAME, "body").get_attribute("data-report") == "1",
              "the report")
        shot(drv, "done")
        assert drv.find_element(By.ID, "plots").get_attribute("data-rows") == str(n)
    finally:
        drv.quit()
        p.terminate()
        _, err = p.communicate(timeout=60)
    rep = json.loads((tmp_path / "out" / "session.json").read_text())
    assert rep["totals"]["complete"]
    assert rep["live_page"]["viewer_changes"], "the drag is in the report"


def test_page_progress_counts_faults_and_retries(tmp_path):
    """A recovered CRC fault: the page's progress names it and counts one retry (a
    re-requested frame), as session.json does; the state ends "done"."""
    out = tmp_path / "out"
    p = lscem("acquire", *BASE, "--interval", "0", "--out", str(out), "--fault", "crc=3",
              "--serve", "0", "--serve-linger", "3")
    url = first_line(p)

    try:
        st = asyncio.run(reported_state(url))
        _, err = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 0, err                   # a recovered fault: a complete session
    rep = json.loads((out / "session.json").read_text())
    assert [f["kind"] for f in rep["faults"]] == ["crc"]
    assert rep["faults"][0]["action"] == "re-requested"
    pr = st["progress"]
    assert pr["state"] == "done" and pr["slice"] == N and pr["of"] == N
    assert pr["fault_count"] == 1 and pr["retries"] == 1
    assert [(f["kind"], f["action"], f["slice"]) for f in pr["faults"]] == \
        [("crc", "re-requested", rep["faults"][0]["slice"])]


def test_page_shows_a_session_that_ends_in_an_error(tmp_path):
    """The imager disconnects at frame 4: acquire exits 1 as without the page, and the
    page's final state is "error" with the report's error and the 4 slices kept."""
    out = tmp_path / "out"
    p = lscem("acquire", *BASE, "--interval", "0", "--out", str(out), "--fault",
              "disconnect=4", "--serve", "0", "--serve-linger", "3")
    url = first_line(p)

    try:
        st = asyncio.run(reported_state(url))
        _, err = p.communicate(timeout=60)          # the linger ends, the exit status comes
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 1, err                   # as without the page
    assert "disconnect" in err.lower() or "error" in err.lower()
    rep = json.loads((out / "session.json").read_text())
    assert rep["error"]["slices_kept"] == 4
    assert st["progress"]["state"] == "error" and st["progress"]["slice"] == 4
    assert st["report"]["error"]["type"] == rep["error"]["type"]
