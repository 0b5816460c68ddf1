"""lscem.live's server over real sockets on 127.0.0.1 (aiohttp's client; no browser).

What is checked: the page and its assets, nothing else on disk (unknown and traversal
paths), images from memory after each publish, the WebSocket's state and notices, the
token rule, producers never held up (a client vanishing mid-stream, a client that does
not read), view requests coalescing on the viewer thread, malformed and oversize
messages, stop() with clients connected, and a port in use.
"""

from __future__ import annotations

import asyncio
import io
import json
import math
import socket
import threading
import time
from importlib import resources

import numpy as np
import pytest

aiohttp = pytest.importorskip("aiohttp")
from aiohttp import WSMsgType  # noqa: E402
from PIL import Image  # noqa: E402
from yarl import URL  # noqa: E402

from lscem.live import LiveHub, LiveServer, ServeError, parse_serve_address  # noqa: E402
from lscem.live.server import ZOOM_RANGE, validate_view  # noqa: E402


# --------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------
def png(value: int = 0, shape=(8, 8), rgb: bool = False) -> bytes:
    a = np.full(shape + ((3,) if rgb else ()), value % 256, np.uint8)
    b = io.BytesIO()
    Image.fromarray(a).save(b, format="PNG")
    return b.getvalue()


def run(coro, timeout: float = 30.0):
    async def guarded():
        return await asyncio.wait_for(coro, timeout)
    return asyncio.run(guarded())


def base(srv: LiveServer) -> str:
    return f"http://127.0.0.1:{srv.port}"


def tok(srv: LiveServer) -> dict:
    return {"token": srv.token} if srv.token else {}


async def recv(ws, timeout: float = 5.0) -> dict:
    msg = await ws.receive(timeout=timeout)
    assert msg.type == WSMsgType.TEXT, f"expected a text message, got {msg.type} {msg.data!r}"
    return json.loads(msg.data)


async def until(ws, pred, timeout: float = 5.0) -> list[dict]:
    """Messages until one satisfies pred (that one last)."""
    got: list[dict] = []
    t_end = time.monotonic() + timeout
    while True:
        left = t_end - time.monotonic()
        if left <= 0:
            raise AssertionError(f"timed out; got {[m.get('type') for m in got]}")
        try:
            m = await recv(ws, left)
        except asyncio.TimeoutError:
            raise AssertionError(f"timed out; got {[m.get('type') for m in got]}") from None
        got.append(m)
        if pred(m):
            return got


async def drain(ws, quiet: float = 0.4) -> list[dict]:
    """Everything that arrives until the socket is quiet for ``quiet`` s."""
    got = []
    while True:
        try:
            msg = await ws.receive(timeout=quiet)
        except asyncio.TimeoutError:
            return got
        if msg.type != WSMsgType.TEXT:
            return got
        got.append(json.loads(msg.data))


INFO = {"slices": 5, "step_um": 3.0, "mode": "mip", "window": [0, 4095],
        "modes": ["mip", "minip", "alpha"], "source": "test"}


@pytest.fixture
def hub():
    return LiveHub(title="lscem test", info=INFO)


@pytest.fixture
def server(hub):
    srv = LiveServer(hub).start()
    yield srv
    srv.stop()


# --------------------------------------------------------------------------
# addresses
# --------------------------------------------------------------------------
@pytest.mark.parametrize("text, want", [
    ("8080", ("127.0.0.1", 8080)),
    ("0", ("127.0.0.1", 0)),
    (" 9000 ", ("127.0.0.1", 9000)),
    ("0.0.0.0:8080", ("0.0.0.0", 8080)),
    ("[::1]:0", ("::1", 0)),
    ("[::]:8080", ("::", 8080)),
    ("localhost:9000", ("localhost", 9000)),
    ("scope-pc.local:80", ("scope-pc.local", 80)),
])
def test_parse_serve_address(text, want):
    assert parse_serve_address(text) == want


@pytest.mark.parametrize("text, says", [
    ("", "empty"),
    ("http", "not a number"),
    ("65536", "outside 0..65535"),
    ("-1", "not a number"),
    ("::1:8080", "brackets"),
    ("[::1]", "[ADDRESS]:PORT"),
    ("[nothex]:80", "not an IPv6"),
    (":8080", "no host"),
    ("bad host:80", "not a host name"),
    ("0.0.0.0:", "not a number"),
    ("localhost:80x", "not a number"),
])
def test_parse_serve_address_refuses(text, says):
    with pytest.raises(ValueError, match="serve address|empty") as e:
        parse_serve_address(text)
    assert says in str(e.value)


def test_port_in_use_is_a_serve_error(hub):
    blocker = socket.socket()
    blocker.bind(("127.0.0.1", 0))
    blocker.listen(1)
    port = blocker.getsockname()[1]
    try:
        with pytest.raises(ServeError, match=f"127.0.0.1:{port}.*in use"):
            LiveServer(hub, port=port).start()
    finally:
        blocker.close()
    with pytest.raises(ServeError, match="unknown host"):
        LiveServer(hub, host="no-such-host.invalid", port=0).start()


def test_second_server_on_a_taken_port(server, hub):
    with pytest.raises(ServeError, match="in use"):
        LiveServer(hub, port=server.port).start()
    # the first one still serves
    async def go():
        async with aiohttp.ClientSession() as s, s.get(base(server) + "/") as r:
            return r.status
    assert run(go()) == 200


# --------------------------------------------------------------------------
# the page, its assets, nothing else
# --------------------------------------------------------------------------
def test_page_and_assets_served(server):
    page = resources.files("lscem.live").joinpath("page")

    async def go():
        out = {}
        async with aiohttp.ClientSession() as s:
            for path in ("/", "/index.html", "/app.js", "/style.css", "/favicon.svg"):
                async with s.get(base(server) + path) as r:
                    out[path] = (r.status, r.headers.copy(), await r.read())
        return out

    got = run(go())
    files = {"/": "index.html", "/index.html": "index.html", "/app.js": "app.js",
             "/style.css": "style.css", "/favicon.svg": "favicon.svg"}
    for path, (status, headers, body) in got.items():
        assert status == 200, path
        assert body == page.joinpath(files[path]).read_bytes(), path
        assert headers["Cache-Control"] == "no-store"
        assert headers["X-Content-Type-Options"] == "nosniff"
        assert "default-src 'none'" in headers["Content-Security-Policy"]
    assert got["/"][1]["Content-Type"].startswith("text/html")
    assert got["/app.js"][1]["Content-Type"].startswith("text/javascript")
    assert got["/style.css"][1]["Content-Type"].startswith("text/css")
    html = got["/"][2].decode()
    assert 'src="app.js"' in html and 'href="style.css"' in html
    assert "http" not in html.replace("http-equiv", "").replace("http://www.w3.org", ""), \
        "the page loads nothing from the network"


@pytest.mark.parametrize("path", [
    "/nope", "/img/other", "/img/", "/img/live/", "/index.htm", "/setup.cfg",
    "/../setup.cfg", "/page/../../x", "/../../../../etc/passwd", "/page/index.html",
    "/%2e%2e/setup.cfg", "/..%2fsetup.cfg", "/%2e%2e%2f%2e%2e%2fsetup.cfg",
    "/page/%2e%2e/%2e%2e/setup.cfg", "/app.js/../../setup.cfg", "/./app.js", "//app.js",
    "/img/../../setup.cfg", "/app.js%00", "/hub.py", "/live/hub.py", "/%5c..%5csetup.cfg",
])
def test_unknown_and_traversal_paths_404(server, path):
    async def go():
        async with aiohttp.ClientSession() as s:
            async with s.get(URL(base(server) + path, encoded=True)) as r:
                assert r.url.raw_path == path.split("?")[0]      # sent as written
                return r.status, await r.text()
    status, text = run(go())
    assert status in (400, 404), (path, status)
    assert "[metadata]" not in text and "root:" not in text


def test_only_get(server):
    async def go():
        async with aiohttp.ClientSession() as s:
            async with s.post(base(server) + "/state.json", data=b"x" * 100000) as r:
                return r.status
    assert run(go()) in (405, 413)


# --------------------------------------------------------------------------
# images and the WebSocket
# --------------------------------------------------------------------------
def test_images_follow_each_publish(server, hub):
    async def get(s, path):
        async with s.get(base(server) + path) as r:
            return r.status, r.headers.copy(), await r.read()

    async def go():
        async with aiohttp.ClientSession() as s:
            for kind in ("live", "coded", "overview"):
                assert (await get(s, f"/img/{kind}"))[0] == 404
            for k in range(1, 4):
                pic = png(10 * k, rgb=(k == 2))
                assert hub.live(pic, k, {"depth_um": 3.0 * (k - 1)}) == k
                st, h, body = await get(s, "/img/live")
                assert st == 200 and body == pic
                assert h["X-Lscem-Version"] == str(k) and h["X-Lscem-Nz"] == str(k)
                assert h["Content-Type"] == "image/png" and h["Cache-Control"] == "no-store"
            c = png(99, rgb=True)
            hub.coded(c, 3)
            st, h, body = await get(s, "/img/coded")
            assert (st, body, h["X-Lscem-Version"]) == (200, c, "1")
            for k in range(1, 3):
                o = png(200 + k)
                hub.overview(o, 3, {"rotate": [30, 20, 0]})
                st, h, body = await get(s, "/img/overview")
                assert (st, body, h["X-Lscem-Version"], h["X-Lscem-Nz"]) == (200, o, str(k), "3")
    run(go())


def test_ws_state_then_notices(server, hub):
    hub.progress({"slice": 1, "of": 5, "depth_um": 0.0, "state": "acquiring"})
    hub.quality({"index": 0, "depth_um": 0.0, "shift_um": None, "focus": 0.5, "snr": 9.0,
                 "saturated": 0.0, "mean": 100.0, "warnings": []})
    hub.live(png(1), 1, {"depth_um": 0.0})

    async def go():
        async with aiohttp.ClientSession() as s, s.ws_connect(base(server) + "/ws") as ws:
            st = await recv(ws)
            assert st["type"] == "state"
            assert st["title"] == "lscem test" and st["info"]["slices"] == 5
            assert st["progress"]["slice"] == 1 and st["progress"]["state"] == "acquiring"
            assert [r["index"] for r in st["quality"]] == [0]
            assert st["images"]["live"]["version"] == 1 and st["images"]["live"]["nz"] == 1
            assert st["images"]["overview"] is None and st["report"] is None
            assert st["turnable"] is False and st["modes"] == ["mip", "minip", "alpha"]
            assert st["view_default"]["mode"] == "mip"

            hub.live(png(2), 2, {"depth_um": 3.0})
            m = (await until(ws, lambda m: m["type"] == "live"))[-1]
            assert (m["version"], m["nz"], m["info"]) == (2, 2, {"depth_um": 3.0})

            hub.progress({"slice": 2, "depth_um": 3.0, "relay": "stepped"})
            m = (await until(ws, lambda m: m["type"] == "progress"))[-1]
            assert m["progress"] == {"slice": 2, "of": 5, "depth_um": 3.0,
                                     "state": "acquiring", "relay": "stepped"}   # merged

            for k in (1, 2, 3):
                hub.quality({"index": k, "depth_um": 3.0 * k, "shift_um": [0.1, -0.2],
                             "focus": 0.4, "snr": float("nan"), "saturated": 0.01,
                             "mean": np.float32(90.5), "warnings": [
                                 {"kind": "motion", "message": "moved"}] if k == 2 else []})
            rows = []
            while len(rows) < 3:
                m = (await until(ws, lambda m: m["type"] == "quality"))[-1]
                rows += m["rows"]
            assert [r["index"] for r in rows] == [1, 2, 3]
            assert rows[0]["snr"] is None                   # NaN is not JSON
            assert rows[0]["mean"] == 90.5
            assert rows[1]["warnings"][0]["kind"] == "motion"

            hub.overview(png(5), 3, {"rotate": [30, 20, 0]})
            m = (await until(ws, lambda m: m["type"] == "overview"))[-1]
            assert (m["version"], m["nz"], m["source"], m["seq"]) == (1, 3, "session", None)

            hub.coded(png(6, rgb=True), 3)
            m = (await until(ws, lambda m: m["type"] == "coded"))[-1]
            assert m["version"] == 1

            hub.report({"totals": {"slices": 3}, "path": __import__("pathlib").Path("/x")})
            m = (await until(ws, lambda m: m["type"] == "report"))[-1]
            assert m["report"] == {"totals": {"slices": 3}, "path": "/x"}

            await ws.send_json({"type": "ping", "t": 12.5})
            m = (await until(ws, lambda m: m["type"] == "pong"))[-1]
            assert m["t"] == 12.5

        # a late page gets everything in its state
        async with aiohttp.ClientSession() as s, s.ws_connect(base(server) + "/ws") as ws:
            st = await recv(ws)
            assert [r["index"] for r in st["quality"]] == [0, 1, 2, 3]
            assert st["report"]["totals"] == {"slices": 3}
            assert st["images"]["live"]["version"] == 2
            assert st["images"]["coded"]["version"] == 1
            assert st["images"]["overview"]["version"] == 1
        async with aiohttp.ClientSession() as s, s.get(base(server) + "/state.json") as r:
            assert r.status == 200
            assert (await r.json())["images"]["live"]["version"] == 2
    run(go())


def test_hub_checks_what_it_is_given(hub):
    with pytest.raises(TypeError, match="PNG"):
        hub.live(b"not a png", 1)
    with pytest.raises(TypeError, match="PNG"):
        hub.overview("x", 1)
    with pytest.raises(ValueError, match="nz"):
        hub.live(png(), -1)
    hub.live(bytearray(png()), 1, {"z": np.float64(2.5), "arr": np.arange(3), "inf": math.inf})
    _, meta = hub.image("live")
    assert meta["info"] == {"z": 2.5, "arr": [0, 1, 2], "inf": None}
    json.dumps(hub.snapshot(), allow_nan=False)


# --------------------------------------------------------------------------
# the token rule
# --------------------------------------------------------------------------
PATHS = ["/", "/index.html", "/app.js", "/style.css", "/favicon.svg", "/img/live",
         "/img/coded", "/img/overview", "/state.json", "/nope"]


def _statuses(srv, params):
    async def go():
        out = {}
        async with aiohttp.ClientSession() as s:
            for p in PATHS:
                async with s.get(base(srv) + p, params=params) as r:
                    out[p] = r.status
            try:
                async with s.ws_connect(base(srv) + "/ws", params=params) as ws:
                    out["/ws"] = 101 if (await recv(ws))["type"] == "state" else -1
            except aiohttp.WSServerHandshakeError as e:
                out["/ws"] = e.status
        return out
    return run(go())


def _publish_all(hub):
    hub.live(png(1), 1)
    hub.coded(png(2, rgb=True), 1)
    hub.overview(png(3), 1)


def test_loopback_needs_no_token(server, hub):
    _publish_all(hub)
    assert server.token is None and "token" not in server.url
    assert server.url == f"http://127.0.0.1:{server.port}/"
    got = _statuses(server, {})
    assert got.pop("/nope") == 404 and got.pop("/ws") == 101
    assert set(got.values()) == {200}


def test_a_given_token_is_required_everywhere(hub):
    _publish_all(hub)
    srv = LiveServer(hub, token="s3cret-token").start()
    try:
        assert srv.url == f"http://127.0.0.1:{srv.port}/?token=s3cret-token"
        for params in ({}, {"token": ""}, {"token": "s3cret"}, {"token": "s3cret-token2"},
                       {"tok": "s3cret-token"}, {"token": "s3cret-tokén"}):
            assert set(_statuses(srv, params).values()) == {403}, params
        got = _statuses(srv, {"token": "s3cret-token"})
        assert got.pop("/nope") == 404 and got.pop("/ws") == 101
        assert set(got.values()) == {200}
        async def page():                 # the page's own references carry the token
            async with aiohttp.ClientSession() as s, \
                    s.get(base(srv) + "/", params={"token": "s3cret-token"}) as r:
                return await r.text()
        html = run(page())
        for ref in ("app.js", "style.css", "favicon.svg"):
            assert f'"{ref}?token=s3cret-token"' in html
    finally:
        srv.stop()


def test_non_loopback_bind_requires_a_token(hub):
    _publish_all(hub)
    srv = LiveServer(hub, host="0.0.0.0", port=0).start()    # reached here via 127.0.0.1
    try:
        assert srv.token and len(srv.token) >= 16
        assert srv.url.endswith(f":{srv.port}/?token={srv.token}")
        assert set(_statuses(srv, {}).values()) == {403}
        assert set(_statuses(srv, {"token": srv.token[:-1]}).values()) == {403}
        got = _statuses(srv, {"token": srv.token})
        assert got.pop("/nope") == 404 and got.pop("/ws") == 101
        assert set(got.values()) == {200}
    finally:
        srv.stop()
    other = LiveServer(hub, host="0.0.0.0", port=0)
    assert other.token != srv.token                          # random per server


def test_cross_origin_websocket_refused(server):
    async def go():
        async with aiohttp.ClientSession() as s:
            with pytest.raises(aiohttp.WSServerHandshakeError) as e:
                async with s.ws_connect(base(server) + "/ws",
                                        headers={"Origin": "http://evil.example"}):
                    pass
            assert e.value.status == 403
            origin = f"http://127.0.0.1:{server.port}"
            async with s.ws_connect(base(server) + "/ws", headers={"Origin": origin}) as ws:
                assert (await recv(ws))["type"] == "state"
    run(go())


# --------------------------------------------------------------------------
# producers are never held up
# --------------------------------------------------------------------------
class Producer(threading.Thread):
    """Publishes live images (and progress) and times every call."""

    def __init__(self, hub, n, period=0.0, progress_bytes=0):
        super().__init__(daemon=True)
        self.hub, self.n, self.period, self.progress_bytes = hub, n, period, progress_bytes
        self.times: list[float] = []
        self.error = None
        self.pics = [png(k) for k in range(8)]

    def run(self):
        try:
            for k in range(1, self.n + 1):
                t0 = time.perf_counter()
                self.hub.live(self.pics[k % 8], k, {"depth_um": 3.0 * k})
                self.hub.progress({"slice": k, "pad": "x" * self.progress_bytes})
                self.times.append(time.perf_counter() - t0)
                if self.period:
                    time.sleep(self.period)
        except BaseException as exc:                         # noqa: BLE001 - checked
            self.error = exc


def test_client_vanishing_mid_stream_does_not_touch_the_producer(server, hub):
    prod = Producer(hub, 400, period=0.002)

    async def go():
        s = aiohttp.ClientSession()
        ws = await s.ws_connect(base(server) + "/ws")
        assert (await recv(ws))["type"] == "state"
        prod.start()
        await until(ws, lambda m: m["type"] == "live" and m["version"] >= 20)
        await s.close()                                       # no close frame: gone
        async with aiohttp.ClientSession() as s2:
            async with s2.ws_connect(base(server) + "/ws") as ws2:   # a graceful one too
                await recv(ws2)
                await until(ws2, lambda m: m["type"] == "live" and m["version"] >= 60)
            while prod.is_alive():
                await asyncio.sleep(0.05)
            async with s2.ws_connect(base(server) + "/ws") as ws3:
                st = await recv(ws3)
                assert st["images"]["live"]["version"] == 400
                assert st["progress"]["slice"] == 400
    run(go())
    prod.join(5)
    assert prod.error is None
    assert len(prod.times) == 400
    assert max(prod.times) < 0.05, f"a publish took {max(prod.times) * 1e3:.1f} ms"
    assert sorted(prod.times)[200] < 0.005
    t_end = time.monotonic() + 3
    while server.stats()["clients"] and time.monotonic() < t_end:
        time.sleep(0.02)
    assert server.stats()["clients"] == 0               # the vanished one was let go
    assert server.stats()["connections"] == 3


def test_slow_client_gets_the_latest_coalesced(server, hub):
    """A page that does not read for a while: the producer's 200 publishes (each with a
    20 kB progress, so the socket's buffers fill) finish quickly, and when it reads it
    gets the latest, not 200 stale ones."""
    prod = Producer(hub, 200, progress_bytes=20000)

    async def go():
        async with aiohttp.ClientSession() as s, s.ws_connect(base(server) + "/ws") as ws:
            assert (await recv(ws))["type"] == "state"
            t0 = time.perf_counter()
            prod.start()
            while prod.is_alive():
                await asyncio.sleep(0.01)
            wall = time.perf_counter() - t0
            await asyncio.sleep(1.0)                          # still not reading
            got = await drain(ws)
            return wall, got
    wall, got = run(go())
    assert prod.error is None
    assert wall < 2.0, f"200 publishes took {wall:.2f} s"
    assert max(prod.times) < 0.05, f"a publish took {max(prod.times) * 1e3:.1f} ms"
    lives = [m for m in got if m["type"] == "live"]
    progs = [m for m in got if m["type"] == "progress"]
    assert lives and lives[-1]["version"] == 200 and lives[-1]["nz"] == 200
    assert progs and progs[-1]["progress"]["slice"] == 200
    assert len(lives) < 40 and len(progs) < 40, (len(lives), len(progs))
    versions = [m["version"] for m in lives]
    assert versions == sorted(versions)
    assert server.stats()["coalesced"] > 100


def test_quality_rows_batched_for_a_slow_client(server, hub):
    async def go():
        async with aiohttp.ClientSession() as s, s.ws_connect(base(server) + "/ws") as ws:
            await recv(ws)
            for k in range(300):
                hub.quality({"index": k, "depth_um": float(k), "focus": 1.0})
            await asyncio.sleep(0.5)
            got = await drain(ws)
            batches = [m for m in got if m["type"] in ("quality", "state")]
            rows = {}
            for m in batches:
                for r in m.get("rows", m.get("quality", [])):
                    rows[r["index"]] = r
            assert sorted(rows) == list(range(300))           # every row, none lost
            assert len(batches) < 30
    run(go())


# --------------------------------------------------------------------------
# the turnable overview
# --------------------------------------------------------------------------
class SlowRender:
    def __init__(self, delay=0.08, fail_on=None):
        self.delay = delay
        self.fail_on = fail_on
        self.calls: list[dict] = []
        self.threads: set[str] = set()

    def __call__(self, request):
        self.threads.add(threading.current_thread().name)
        self.calls.append(request)
        time.sleep(self.delay)
        if self.fail_on is not None and request["rotate"][0] == self.fail_on:
            raise RuntimeError("the volume is empty\nsecond line")
        return png(int(request["rotate"][0]) % 256), {"nz": 3, "rotate": request["rotate"]}


def test_view_requests_coalesce(hub):
    render = SlowRender()
    srv = LiveServer(hub, render=render).start()
    try:
        async def go():
            async with aiohttp.ClientSession() as s, s.ws_connect(base(srv) + "/ws") as ws:
                st = await recv(ws)
                assert st["turnable"] is True
                for i in range(1, 21):
                    await ws.send_json({"type": "view", "rotate": [i, 5, 0], "zoom": 1.5,
                                        "seq": i})
                got = await until(ws, lambda m: m["type"] == "overview" and m["seq"] == 20,
                                  timeout=10)
                frames = [m for m in got if m["type"] == "overview"]
                assert all(m["source"] == "view" for m in frames)
                assert [m["seq"] for m in frames] == sorted(m["seq"] for m in frames)
                last = frames[-1]
                assert last["request"]["rotate"] == [20, 5, 0] and last["nz"] == 3
                assert last["client"] == st["you"] and last["render_ms"] >= 50
                async with s.get(base(srv) + "/img/overview") as r:
                    assert await r.read() == png(20)
                    assert r.headers["X-Lscem-Version"] == str(last["version"])
                await asyncio.sleep(0.3)
                assert not [m for m in await drain(ws, 0.2) if m["type"] == "overview"]
        run(go())
        assert 1 <= len(render.calls) <= 5, len(render.calls)
        assert render.calls[-1] == {"rotate": [20.0, 5.0, 0.0], "zoom": 1.5, "mode": "mip",
                                    "window": [0.0, 4095.0], "tf": None}
        assert render.threads == {"lscem-live-viewer"}
        st = srv.stats()
        assert st["render_requests"] == 20 and st["renders"] == len(render.calls)
        assert st["render_replaced"] >= 20 - len(render.calls) - 1
        ch = hub.viewer_changes()
        assert [c["seq"] for c in ch] == list(range(1, 21))
        assert ch[-1]["rotate"] == [20.0, 5.0, 0.0] and ch[-1]["zoom"] == 1.5
        assert {"time", "t_s", "rotate", "zoom", "mode", "window", "tf", "seq"} <= set(ch[0])
    finally:
        srv.stop()


def test_render_errors_go_to_the_page(hub):
    render = SlowRender(delay=0.0, fail_on=7)
    srv = LiveServer(hub, render=render).start()
    try:
        async def go():
            async with aiohttp.ClientSession() as s, s.ws_connect(base(srv) + "/ws") as ws:
                await recv(ws)
                await ws.send_json({"type": "view", "rotate": [7, 0, 0], "seq": 1})
                m = (await until(ws, lambda m: m["type"] == "view_error"))[-1]
                assert m["seq"] == 1
                assert m["message"] == "RuntimeError: the volume is empty"
                await ws.send_json({"type": "view", "rotate": [8, 0, 0], "seq": 2})
                m = (await until(ws, lambda m: m["type"] == "overview"))[-1]
                assert m["seq"] == 2
        run(go())
        assert srv.stats()["render_errors"] == 1
    finally:
        srv.stop()


def test_bad_render_results_are_errors_too(hub):
    for bad in (lambda r: b"not png", lambda r: (b"nope", {}), lambda r: (png(), "x")):
        srv = LiveServer(hub, render=bad).start()
        try:
            async def go():
                async with aiohttp.ClientSession() as s, s.ws_connect(base(srv) + "/ws") as ws:
                    await recv(ws)
                    await ws.send_json({"type": "view", "rotate": [1, 0, 0], "seq": 1})
                    m = (await until(ws, lambda m: m["type"] == "view_error"))[-1]
                    assert m["message"].startswith(("TypeError", "ValueError"))
            run(go())
        finally:
            srv.stop()


def test_turned_overview_follows_the_session(hub):
    """While a page has turned the view, a new session overview re-renders the turned
    view (the page is not snapped back); the default view shows the session's own."""
    render = SlowRender(delay=0.0)
    srv = LiveServer(hub, render=render).start()
    try:
        async def img(s):
            async with s.get(base(srv) + "/img/overview") as r:
                return await r.read(), r.headers["X-Lscem-Version"]

        async def go():
            async with aiohttp.ClientSession() as s, s.ws_connect(base(srv) + "/ws") as ws:
                st = await recv(ws)
                default = st["view_default"]
                assert default["rotate"] == [30.0, 20.0, 0.0] and default["zoom"] == 1.0
                hub.overview(png(100), 2)
                m = (await until(ws, lambda m: m["type"] == "overview"))[-1]
                assert m["source"] == "session"
                assert (await img(s))[0] == png(100)
                await ws.send_json({"type": "view", "rotate": [45, 0, 0], "seq": 1})
                m = (await until(ws, lambda m: m["type"] == "overview"))[-1]
                assert m["source"] == "view" and (await img(s))[0] == png(45)
                n = len(render.calls)
                hub.overview(png(101), 3)                     # a new session overview
                m = (await until(ws, lambda m: m["type"] == "overview"))[-1]
                assert m["source"] == "view" and m["seq"] == 1
                assert len(render.calls) == n + 1 and render.calls[-1]["rotate"][0] == 45
                await ws.send_json({"type": "view", **{k: default[k] for k in default},
                                    "seq": 2})                # 'r': back to the default
                m = (await until(ws, lambda m: m["type"] == "overview" and m["seq"] == 2))[-1]
                assert m["source"] == "session" and (await img(s))[0] == png(101)
                hub.overview(png(102), 4)
                m = (await until(ws, lambda m: m["type"] == "overview"))[-1]
                assert m["source"] == "session" and (await img(s))[0] == png(102)
        run(go())
    finally:
        srv.stop()


def test_view_without_a_renderer_is_refused(server, hub):
    async def go():
        async with aiohttp.ClientSession() as s, s.ws_connect(base(server) + "/ws") as ws:
            await recv(ws)
            await ws.send_json({"type": "view", "rotate": [1, 2, 3], "seq": 4})
            m = (await until(ws, lambda m: m["type"] == "error"))[-1]
            assert "cannot be turned" in m["message"] and m["seq"] == 4
    run(go())
    assert hub.viewer_changes() == []


CURRENT = {"rotate": [30.0, 20.0, 0.0], "zoom": 1.0, "mode": "mip", "window": None, "tf": None}


@pytest.mark.parametrize("msg, says", [
    ({"rotate": [1, 2]}, "3 angles"),
    ({"rotate": "1,2,3"}, "3 angles"),
    ({"rotate": [1, "2", 3]}, "number"),
    ({"rotate": [1, True, 3]}, "number"),
    ({"rotate": [1e9, 0, 0]}, "1e6"),
    ({"zoom": 0}, "zoom must be in"),
    ({"zoom": 100}, "zoom must be in"),
    ({"zoom": None}, "number"),
    ({"mode": "xray"}, "mode must be one of"),
    ({"mode": 3}, "mode must be one of"),
    ({"window": [5, 5]}, "lo < hi"),
    ({"window": [1]}, "window"),
    ({"window": "0,1"}, "window"),
    ({"tf": 5}, "tf must be text"),
    ({"tf": "x" * 300}, "longer than"),
    ({"tf": "1,2\x07,3"}, "control"),
    ({"seq": -1}, "seq"),
    ({"seq": 1.5}, "seq"),
    ({"seq": "3"}, "seq"),
    ({"evil": 1}, "unknown view field"),
])
def test_view_validation(msg, says):
    with pytest.raises(ValueError, match=says):
        validate_view({"type": "view", **msg}, CURRENT, ["mip", "alpha"])


def test_view_validation_completes_and_wraps():
    req, seq = validate_view({"type": "view", "rotate": [190, -190, 720.5], "seq": 3},
                             CURRENT, ["mip", "alpha"])
    assert req == {"rotate": [-170.0, 170.0, 0.5], "zoom": 1.0, "mode": "mip",
                   "window": None, "tf": None} and seq == 3
    req, seq = validate_view({"type": "view", "mode": "alpha", "tf": " 100,900,0.2 ",
                              "zoom": ZOOM_RANGE[1], "window": [0, 1.5]}, CURRENT,
                             ["mip", "alpha"])
    assert req["mode"] == "alpha" and req["tf"] == "100,900,0.2" and seq is None
    assert req["window"] == [0.0, 1.5]


def test_refused_views_are_answered_and_not_recorded(hub):
    srv = LiveServer(hub, render=SlowRender(delay=0.0)).start()
    try:
        async def go():
            async with aiohttp.ClientSession() as s, s.ws_connect(base(srv) + "/ws") as ws:
                await recv(ws)
                await ws.send_json({"type": "view", "mode": "xray", "seq": 1})
                m = (await until(ws, lambda m: m["type"] == "error"))[-1]
                assert "refused" in m["message"] and m["seq"] == 1
                await ws.send_json({"type": "view", "mode": "alpha", "seq": 2})
                m = (await until(ws, lambda m: m["type"] == "overview"))[-1]
                assert m["request"]["mode"] == "alpha"
        run(go())
        assert [c["seq"] for c in hub.viewer_changes()] == [2]
    finally:
        srv.stop()


# --------------------------------------------------------------------------
# malformed and oversize messages, stopping
# --------------------------------------------------------------------------
def test_malformed_messages_are_answered(server):
    async def go():
        async with aiohttp.ClientSession() as s, s.ws_connect(base(server) + "/ws") as ws:
            await recv(ws)
            bad = ["not json", "[1, 2]", "null", '"text"', '{"type": "nope"}', "{}",
                   '{"type": ["view"]}', "[" * 20000 + "]" * 20000]
            for text in bad:
                await ws.send_str(text)
                m = (await until(ws, lambda m: m["type"] == "error"))[-1]
                assert m["message"], text[:20]
            await ws.send_bytes(b"\x00\x01binary")
            m = (await until(ws, lambda m: m["type"] == "error"))[-1]
            assert "binary" in m["message"]
            await ws.send_json({"type": "ping"})
            assert (await until(ws, lambda m: m["type"] == "pong"))[-1]["t"] is None
        return server.stats()["bad_messages"]
    assert run(go()) >= 9


def test_oversize_message_closes_only_that_client(hub):
    srv = LiveServer(hub, max_message_bytes=4096).start()
    try:
        async def go():
            async with aiohttp.ClientSession() as s:
                other = await s.ws_connect(base(srv) + "/ws")
                await recv(other)
                async with s.ws_connect(base(srv) + "/ws") as ws:
                    await recv(ws)
                    await ws.send_str(json.dumps({"type": "view", "tf": "x" * 10000}))
                    msg = await ws.receive(timeout=5)
                    while msg.type == WSMsgType.TEXT:
                        msg = await ws.receive(timeout=5)
                    assert msg.type in (WSMsgType.CLOSE, WSMsgType.CLOSED, WSMsgType.CLOSING)
                    assert ws.close_code == aiohttp.WSCloseCode.MESSAGE_TOO_BIG
                hub.live(png(3), 1)
                m = (await until(other, lambda m: m["type"] == "live"))[-1]
                assert m["version"] == 1
                await other.close()
                async with s.ws_connect(base(srv) + "/ws") as ws:
                    assert (await recv(ws))["type"] == "state"
        run(go())
    finally:
        srv.stop()


def test_stop_with_clients_connected(hub):
    srv = LiveServer(hub, render=SlowRender(delay=0.3)).start()
    url = base(srv)
    prod = Producer(hub, 300, period=0.003)

    async def go():
        async with aiohttp.ClientSession() as s:
            wss = [await s.ws_connect(url + "/ws") for _ in range(3)]
            for ws in wss:
                await recv(ws)
            await wss[0].send_json({"type": "view", "rotate": [1, 0, 0], "seq": 1})
            prod.start()
            await asyncio.sleep(0.2)
            t0 = time.perf_counter()
            await asyncio.get_running_loop().run_in_executor(None, srv.stop)
            took = time.perf_counter() - t0
            for ws in wss:
                got = await drain(ws, 2.0)
                assert ws.closed or (await ws.receive(timeout=2)).type in (
                    WSMsgType.CLOSE, WSMsgType.CLOSED, WSMsgType.CLOSING)
                assert any(m["type"] == "bye" for m in got) or ws.close_code == 1001
            with pytest.raises(aiohttp.ClientConnectionError):
                async with s.get(url + "/"):
                    pass
            return took
    took = run(go())
    assert took < 3.0, f"stop took {took:.2f} s"
    prod.join(10)
    assert prod.error is None and len(prod.times) == 300      # the producer went on
    assert max(prod.times) < 0.05
    srv.stop()                                                # idempotent
    srv.stop(timeout=0)
    assert not srv.running
    hub.live(png(1), 999)                                     # still fine


def test_linger_and_lifecycle(hub):
    srv = LiveServer(hub)
    srv.stop()                                                # never started: fine
    srv.linger(0.01)
    srv.start()
    with pytest.raises(ServeError, match="already started"):
        srv.start()
    t0 = time.perf_counter()
    srv.linger(0.15)
    assert 0.1 < time.perf_counter() - t0 < 2.0
    threading.Timer(0.2, srv.stop).start()
    t0 = time.perf_counter()
    srv.linger(30)
    assert time.perf_counter() - t0 < 3.0
    assert not srv.running
    with LiveServer(hub) as s2:
        assert s2.running
    assert not s2.running


def test_png_bytes():
    from lscem.live import png_bytes
    grey = np.arange(64, dtype=np.uint8).reshape(8, 8)
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 1] = 200
    for a in (grey, rgb):
        b = png_bytes(a)
        assert b.startswith(b"\x89PNG")
        assert np.array_equal(np.asarray(Image.open(io.BytesIO(b))), a)
    with pytest.raises(ValueError, match="uint8"):
        png_bytes(grey.astype(np.uint16))
    with pytest.raises(ValueError, match="uint8"):
        png_bytes(np.zeros((2, 2, 2), np.uint8))


def test_localhost_url_names_the_bound_address(hub):
    with LiveServer(hub, host="localhost") as s:
        assert s.url == f"http://127.0.0.1:{s.port}/"


def test_constructor_checks(hub):
    with pytest.raises(TypeError):
        LiveServer({"not": "a hub"})
    with pytest.raises(ValueError, match="port"):
        LiveServer(hub, port=70000)
    with pytest.raises(ValueError, match="token"):
        LiveServer(hub, token="")
    with pytest.raises(TypeError, match="render"):
        LiveServer(hub, render="no")
    with pytest.raises(ValueError, match="max_message_bytes"):
        LiveServer(hub, max_message_bytes=10)
    s = LiveServer(hub, modes=["alpha"], view_default={"rotate": [0, 90, 0], "mode": "mip"})
    assert s.modes == ["mip", "alpha"] and s.view_default["rotate"] == [0.0, 90.0, 0.0]
    v6 = LiveServer(hub, host="::1")
    assert v6.loopback and v6.token is None
    assert LiveServer(hub, host="localhost").token is None
    assert LiveServer(hub, host="192.0.2.1").token                # not bound: no traffic


def test_refreshes_of_a_turned_view_are_rate_limited(hub):
    """The growing volume re-renders a turned view only view_refresh_s after the last
    render (and duty x its duration); a page's own request never waits for that."""
    render = SlowRender(delay=0.05)
    srv = LiveServer(hub, render=render, view_refresh_s=30.0, view_duty=3.0).start()
    try:
        async def go():
            async with aiohttp.ClientSession() as s, s.ws_connect(base(srv) + "/ws") as ws:
                await recv(ws)
                await ws.send_json({"type": "view", "rotate": [45, 0, 0], "seq": 1})
                await until(ws, lambda m: m["type"] == "overview" and m["seq"] == 1)
                n0 = len(render.calls)
                for k in range(20):                      # the volume grows at 20 Hz
                    hub.overview(png(k), 3 + k)
                    await asyncio.sleep(0.05)
                assert len(render.calls) == n0           # every refresh waits 30 s
                # a page's request runs at once (until() gives up after 5 s, not 30)
                await ws.send_json({"type": "view", "rotate": [60, 0, 0], "seq": 2})
                m = (await until(ws, lambda m: m["type"] == "overview" and m["seq"] == 2))[-1]
                assert m["source"] == "view" and render.calls[-1]["rotate"][0] == 60
        run(go())
        assert srv.stats()["renders"] == 2
    finally:
        srv.stop()
