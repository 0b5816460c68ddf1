"""Benchmarks of the live page (issue: "the live view a clinician watches").

``live session rate``
    ``lscem acquire --interval 0`` as a user runs it (a subprocess), with the page open
    -- ``--serve 0`` and a WebSocket client that reads every notice and fetches every
    live, depth-coded and overview image, as a browser does -- against the same run
    without ``--serve``, timed alternately (:class:`lifecycle.PairedBench`); the metric
    is the session's wall time from ``session.json`` (``totals.wall_s``: from the start
    to the last slice composited into the live image), so the phantom and program
    builds before the session do not count; the capture's own rate
    (``totals.slices_per_s``, which by design never waits for rendering) is in the entry
    too.  Goal: the page costs at most 10 % of the rate (time ratio <= 1.1).
``live overview latency``
    From a view request sent over the WebSocket (a drag) to the new overview image
    fetched by the client, against a :class:`lscem.cli.serve.OverviewViewer` on a
    finished phantom volume; ``render_ms`` (the viewer's own render and PNG) beside it
    says what the server and the socket add.
"""

from __future__ import annotations

import asyncio
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from .benchmarks import shape_name
from .lifecycle import Benchmark, Outcome, PairedBench, Validation

__all__ = ["SessionRateBench", "SessionRatePair", "OverviewLatencyBench", "PageClient"]

LABEL = "host session (PoCL) + aiohttp page"


class PageClient:
    """A page as a browser is one: follows the WebSocket, fetches each image it is told
    of (one fetch per kind at a time, the newest), on its own thread and loop."""

    def __init__(self, url: str):
        self.url = url
        self.fetched = {"live": 0, "coded": 0, "overview": 0}
        self.last_nz = {"live": 0}
        self.messages = 0
        self.errors: list[str] = []
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)

    def start(self) -> "PageClient":
        self._thread.start()
        self._ready.wait(30)
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(30)

    def _u(self, path: str) -> str:
        base, _, q = self.url.partition("?")
        return base.rstrip("/") + path + (("?" + q) if q else "")

    async def _run(self) -> None:
        import aiohttp

        try:
            async with aiohttp.ClientSession() as http:
                ws = await http.ws_connect(self._u("/ws"))
                self._ready.set()
                while not self._stop.is_set():
                    try:
                        msg = await ws.receive(timeout=0.2)
                    except asyncio.TimeoutError:
                        continue
                    if msg.type != aiohttp.WSMsgType.TEXT:
                        break
                    self.messages += 1
                    m = json.loads(msg.data)
                    kind = m.get("type")
                    if kind in self.fetched:
                        async with http.get(self._u(f"/img/{kind}")) as r:
                            await r.read()
                            if r.status == 200:
                                self.fetched[kind] += 1
                                if kind == "live":
                                    self.last_nz["live"] = int(r.headers.get("X-Lscem-Nz", 0))
                await ws.close()
        except Exception as exc:  # noqa: BLE001 - reported in the validation
            self.errors.append(f"{type(exc).__name__}: {exc}")
        finally:
            self._ready.set()


class SessionRateBench(Benchmark):
    """One ``lscem acquire --interval 0`` session, with or without the page open."""

    kind = "live"
    group = "live"
    label = LABEL
    metric = "session_ms"

    def __init__(self, ctx=None, *, shape=(40, 256, 256), size=(256, 256), page: bool = True):
        """``session_ms``: start to the last slice in the live image (totals.wall_s)."""
        self.ctx, self.shape, self.size, self.page = ctx, tuple(shape), tuple(size), bool(page)
        self.name = (f"live session/{'page open' if page else 'no page'}/"
                     f"{shape_name(self.shape)}/{self.size[0]}x{self.size[1]}")

    def params(self):
        return {"shape": list(self.shape), "size": list(self.size), "page": self.page,
                "interval_s": 0.0, "mode": "mip", "quality": True}

    def execute(self):
        with tempfile.TemporaryDirectory(prefix="lscem-live-bench-") as tmp:
            out = Path(tmp) / "out"
            cmd = [sys.executable, "-m", "lscem.cli", "acquire", "--interval", "0",
                   "--phantom-shape", "x".join(map(str, self.shape)),
                   "--size", "x".join(map(str, self.size)),
                   "--overview-size", "x".join(map(str, self.size)),
                   "--quiet", "--out", str(out)] + (["--serve", "0"] if self.page else [])
            env = dict(os.environ, PYTHONUNBUFFERED="1")
            p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True, env=env)
            client = None
            try:
                if self.page:
                    url = p.stdout.readline().strip()
                    client = PageClient(url).start()
                _, err = p.communicate(timeout=600)
            finally:
                if p.poll() is None:
                    p.kill()
                if client is not None:
                    client.stop()
            rep = json.loads((out / "session.json").read_text())
        tot = rep["totals"]
        extra = {"rc": p.returncode, "stderr": err[-2000:], "totals": tot,
                 "client": None if client is None else {
                     "fetched": client.fetched, "last_nz": client.last_nz["live"],
                     "messages": client.messages, "errors": client.errors},
                 "quality_dropped": (rep.get("quality") or {}).get("dropped")}
        return Outcome(None, {"session_ms": 1e3 * float(tot["wall_s"]),
                              "capture_ms": 1e3 * float(tot["capture_wall_s"]),
                              "slices_per_s": float(tot["slices_per_s"])}, extra)

    def validate(self, o):
        e = o.extra
        ok = e["rc"] == 0 and e["totals"]["complete"]
        why = "" if ok else f"the session failed (rc {e['rc']}): {e['stderr'][-300:]}"
        if ok and self.page:
            c = e["client"]
            ok = not c["errors"] and c["fetched"]["live"] >= 1 and c["last_nz"] == self.shape[0]
            why = "" if ok else f"the page client saw {c}"
        return Validation(ok, 0.0 if ok else 1.0, "session complete, page saw the last slice",
                          0.0, {"client": e["client"], "quality_dropped": e["quality_dropped"]},
                          why)

    def report(self, entry, validation, reps):
        if reps:
            entry["slices_per_s"] = float(np.median([o.times["slices_per_s"] for o in reps]))
            entry["rendered_slices_per_s"] = float(np.median(
                [self.shape[0] / (o.times["session_ms"] / 1e3) for o in reps]))
            if self.page:
                entry["page_fetched"] = [o.extra["client"]["fetched"] for o in reps]
        return entry


class SessionRatePair(PairedBench):
    """Page open (A) against no page (B), alternated; the entry adds both sides' capture
    rates and rendered rates (slices per second to the last slice in the live image)."""

    def report(self, entry, validation, reps):
        entry = super().report(entry, validation, reps)
        if reps:
            for side in ("a", "b"):
                outs = [o.extra[side] for o in reps]
                n = getattr(self, side).shape[0]
                entry[f"{side}_slices_per_s"] = float(np.median(
                    [o.times["slices_per_s"] for o in outs]))
                entry[f"{side}_rendered_slices_per_s"] = float(np.median(
                    [n / (o.times["session_ms"] / 1e3) for o in outs]))
                entry[f"{side}_capture_ms"] = [o.times["capture_ms"] for o in outs]
        return entry


class OverviewLatencyBench(Benchmark):
    """Drag to new overview frame on the page, over a real socket."""

    kind = "live"
    group = "live"
    label = LABEL
    metric = "latency_ms"

    def __init__(self, ctx=None, *, shape=(40, 256, 256), size=(256, 256), drags: int = 5):
        self.ctx, self.shape, self.size, self.drags = ctx, tuple(shape), tuple(size), int(drags)
        self.name = f"live overview latency/{shape_name(self.shape)}/{self.size[0]}x{self.size[1]}"
        self._srv = None
        self._angle = 0.0

    def params(self):
        return {"shape": list(self.shape), "size": list(self.size), "drags": self.drags,
                "mode": "mip"}

    def generate(self):
        from lscem.cli.serve import OverviewViewer
        from lscem.live import LiveHub, LiveServer
        from lscem.phantom import PHANTOM_SPACING, phantom
        from lscem.render import Renderer
        from lscem.view import View
        from lscem.volume import Volume

        vol = Volume(phantom(self.shape), PHANTOM_SPACING)
        renderer = self.ctx.renderer("ndrange", "linear") if self.ctx is not None \
            else Renderer()
        self.viewer = OverviewViewer(lambda: renderer, vol, View(rotate=(30, 20, 0),
                                                                 size=self.size),
                                     "mip", lambda m: {}, (0.0, 4095.0),
                                     z_range_um=(0.0, (self.shape[0] - 1) * PHANTOM_SPACING[0]))
        self.viewer({"rotate": [30, 20, 0]})                 # builds the program
        hub = LiveHub(title="bench", info={"slices": self.shape[0], "modes": ["mip"]})
        self._srv = LiveServer(hub, render=self.viewer).start()

    async def _drags(self):
        import aiohttp

        url = self._srv.url.rstrip("/")
        lat, ren = [], []
        async with aiohttp.ClientSession() as http:
            ws = await http.ws_connect(url + "/ws")
            await ws.receive_json()                         # the state
            for i in range(self.drags):
                self._angle = (self._angle + 7.0) % 360.0
                seq = 1000 * len(lat) + i + int(time.time() * 10) % 1000
                t = time.perf_counter()
                await ws.send_json({"type": "view", "seq": seq,
                                    "rotate": [30.0, self._angle - 180.0, 0.0]})
                while True:
                    m = await ws.receive_json(timeout=60)
                    if m.get("type") == "overview" and m.get("seq") == seq:
                        break
                    if m.get("type") in ("view_error", "error"):
                        raise RuntimeError(str(m))
                async with http.get(url + "/img/overview") as r:
                    png = await r.read()
                lat.append(1e3 * (time.perf_counter() - t))
                ren.append(float(m.get("render_ms") or 0.0))
            await ws.close()
        return lat, ren, png

    def execute(self):
        lat, ren, png = asyncio.run(self._drags())
        return Outcome(None, {"latency_ms": float(np.median(lat)),
                              "render_ms": float(np.median(ren))}, {"png": png, "all": lat})

    def validate(self, o):
        ok = o.extra["png"][:8] == b"\x89PNG\r\n\x1a\n"
        return Validation(ok, 0.0 if ok else 1.0, "each drag answered with a PNG", 0.0, {},
                          "" if ok else "no PNG came back")

    def report(self, entry, validation, reps):
        if self._srv is not None:
            self._srv.stop()
        if reps:
            entry["latency_all_ms"] = [x for o in reps for x in o.extra["all"]]
        return entry
