"""The live page's server: HTTP + WebSocket (aiohttp) on its own thread and event loop.

::

    hub = LiveHub(title="lscem acquire: phantom", info={...})
    srv = LiveServer(hub, host="127.0.0.1", port=0, render=render).start()
    print(srv.url)                 # http://127.0.0.1:PORT/   (+ ?token=... where one applies)
    ...                            # producers feed the hub from any thread
    srv.stop()

What it serves (nothing else; every other path is 404, and no path reaches the file
system):

``/`` (``/index.html``), ``/app.js``, ``/style.css``, ``/favicon.svg``
    the page, read once from the package (:data:`ASSETS`, a fixed list).
``/img/live``, ``/img/coded``, ``/img/overview``
    the latest image of each kind from memory (PNG, ``Cache-Control: no-store``; headers
    ``X-Lscem-Version`` and ``X-Lscem-Nz`` say which one it is); 404 before the first.
``/state.json``
    the state a page gets on connect (as the WebSocket's first message).
``/ws``
    the WebSocket: the state, then a small notice per change; the page sends view
    requests for the overview.  Protocol: docs/live.md.

The token rule: bound to a loopback address no token is needed unless one is given;
bound to any other address a token is required (the one given, else a random one), and
every request without it is refused with 403.  Pushing never waits on a client: each
client has its own coalescing mailbox (the latest message of each kind, quality rows
batched) drained by its own task, so a slow or vanished browser holds up nothing but
itself.
"""

from __future__ import annotations

import asyncio
import errno
import hmac
import ipaddress
import json
import math
import re
import secrets
import socket
import threading
import time
import urllib.parse
from collections import deque
from importlib import resources
from typing import Any, Callable

from aiohttp import WSCloseCode, WSMsgType, web

from .hub import LiveHub, jsonable

__all__ = ["LiveServer", "ServeError", "parse_serve_address", "validate_view", "ASSETS",
           "ZOOM_RANGE", "DEFAULT_MODES"]


class ServeError(RuntimeError):
    """The live server cannot serve (address in use, not bindable, ...)."""


#: The page's files: URL path -> (file in lscem/live/page/, content type).  The only
#: files the server ever reads, once, when it is made.
ASSETS = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/index.html": ("index.html", "text/html; charset=utf-8"),
    "/app.js": ("app.js", "text/javascript; charset=utf-8"),
    "/style.css": ("style.css", "text/css; charset=utf-8"),
    "/favicon.svg": ("favicon.svg", "image/svg+xml"),
}

#: Image slots served from memory.
IMAGE_PATHS = {"/img/live": "live", "/img/coded": "coded", "/img/overview": "overview"}

#: Zoom factors a view request may ask for (1 = the default framing).
ZOOM_RANGE = (0.1, 20.0)

#: Modes offered when neither the constructor nor the hub's info lists any.
DEFAULT_MODES = ("mip", "minip", "average", "nearest", "alpha")

#: Longest transfer-function text accepted in a view request.
MAX_TF_CHARS = 256

#: Most WebSocket clients at once (more get 503).
MAX_CLIENTS = 32

#: Quality rows a client may have pending before it is sent a fresh state instead.
MAX_PENDING_ROWS = 4096

#: Order in which a client's pending messages go out.
_ORDER = ("state", "progress", "quality", "live", "coded", "overview", "view", "view_error",
          "report", "pong", "error", "bye")

_HOSTNAME = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
                       r"(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")

_SECURITY_HEADERS = {
    "Cache-Control": "no-store",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "X-Frame-Options": "DENY",
    "Content-Security-Policy": ("default-src 'none'; script-src 'self'; style-src 'self'; "
                                "img-src 'self' blob:; connect-src 'self' ws: wss:; "
                                "base-uri 'none'; form-action 'none'; frame-ancestors 'none'"),
}


# --------------------------------------------------------------------------
# addresses
# --------------------------------------------------------------------------
def parse_serve_address(text) -> tuple[str, int]:
    """``--serve`` text to ``(host, port)``.

    ``"8080"`` -> ``("127.0.0.1", 8080)``; ``"0"`` a free port on 127.0.0.1;
    ``"0.0.0.0:8080"``, ``"[::1]:0"`` (IPv6 in brackets), ``"localhost:9000"``.
    Raises ValueError naming what is wrong."""
    if not isinstance(text, str):
        raise ValueError(f"serve address must be text such as 8080 or 0.0.0.0:8080, "
                         f"got {text!r}")
    s = text.strip()
    usage = "PORT, HOST:PORT or [IPv6]:PORT (e.g. 8080, 0.0.0.0:8080, [::1]:8080)"
    if not s:
        raise ValueError(f"empty serve address: give {usage}")
    if s.startswith("["):
        end = s.find("]")
        if end < 0 or not s[end + 1:].startswith(":"):
            raise ValueError(f"serve address {text!r}: an IPv6 address is written "
                             f"[ADDRESS]:PORT, e.g. [::1]:8080")
        host, port_s = s[1:end], s[end + 2:]
        try:
            ipaddress.IPv6Address(host)
        except ValueError:
            raise ValueError(f"serve address {text!r}: {host!r} is not an IPv6 "
                             f"address") from None
    elif ":" in s:
        host, _, port_s = s.rpartition(":")
        if ":" in host:
            raise ValueError(f"serve address {text!r}: write an IPv6 address in brackets, "
                             f"e.g. [::1]:8080")
        if not host:
            raise ValueError(f"serve address {text!r}: no host before ':'; give {usage}")
        if not _HOSTNAME.match(host):
            raise ValueError(f"serve address {text!r}: {host!r} is not a host name or "
                             f"IPv4 address")
    else:
        host, port_s = "127.0.0.1", s
    if not port_s.isdigit():
        raise ValueError(f"serve address {text!r}: port {port_s!r} is not a number; "
                         f"give {usage}")
    port = int(port_s)
    if not 0 <= port <= 65535:
        raise ValueError(f"serve address {text!r}: port {port} is outside 0..65535")
    return host, port


def _is_loopback(host: str) -> bool:
    if host.lower() in ("localhost", "localhost."):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _url_host(host: str) -> str:
    if ":" in host:
        return f"[{host}]"
    return host


# --------------------------------------------------------------------------
# view requests
# --------------------------------------------------------------------------
def _number(v, what: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ValueError(f"{what} must be a number, got {type(v).__name__}")
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"{what} must be finite")
    return v


def _wrap(deg: float) -> float:
    """Degrees to [-180, 180)."""
    w = math.fmod(deg + 180.0, 360.0)
    if w < 0:
        w += 360.0
    return round(w - 180.0, 6)


def validate_view(msg: dict, current: dict, modes) -> tuple[dict, int | None]:
    """A page's view message checked and completed from ``current``: returns
    ``(request, seq)`` with request = ``{"rotate": [ax, ay, az], "zoom", "mode",
    "window", "tf"}``.  Raises ValueError with the reason."""
    req = {"rotate": list(current["rotate"]), "zoom": current["zoom"],
           "mode": current["mode"], "window": current["window"], "tf": current["tf"]}
    unknown = set(msg) - {"type", "rotate", "zoom", "mode", "window", "tf", "seq"}
    if unknown:
        raise ValueError(f"unknown view field(s): {', '.join(sorted(unknown)[:5])}")
    if "rotate" in msg:
        r = msg["rotate"]
        if not isinstance(r, list) or len(r) != 3:
            raise ValueError("rotate must be a list of 3 angles in degrees")
        vals = [_number(v, "rotate") for v in r]
        if any(abs(v) > 1e6 for v in vals):
            raise ValueError("rotate angles must be within +-1e6 degrees")
        req["rotate"] = [_wrap(v) for v in vals]
    if "zoom" in msg:
        z = _number(msg["zoom"], "zoom")
        if not ZOOM_RANGE[0] <= z <= ZOOM_RANGE[1]:
            raise ValueError(f"zoom must be in {ZOOM_RANGE[0]:g}..{ZOOM_RANGE[1]:g}, got {z:g}")
        req["zoom"] = z
    if "mode" in msg:
        m = msg["mode"]
        if not isinstance(m, str) or m not in modes:
            raise ValueError(f"mode must be one of {', '.join(modes)}, got {m!r}"[:200])
        req["mode"] = m
    if "window" in msg:
        w = msg["window"]
        if w is not None:
            if not isinstance(w, list) or len(w) != 2:
                raise ValueError("window must be [lo, hi] or null")
            lo, hi = _number(w[0], "window lo"), _number(w[1], "window hi")
            if not lo < hi:
                raise ValueError(f"window must have lo < hi, got {lo:g}, {hi:g}")
            w = [lo, hi]
        req["window"] = w
    if "tf" in msg:
        t = msg["tf"]
        if t is not None:
            if not isinstance(t, str):
                raise ValueError("tf must be text or null")
            t = t.strip()
            if len(t) > MAX_TF_CHARS:
                raise ValueError(f"tf text is longer than {MAX_TF_CHARS} characters")
            if any(ord(ch) < 32 for ch in t):
                raise ValueError("tf text has control characters")
            t = t or None
        req["tf"] = t
    seq = msg.get("seq")
    if seq is not None:
        if isinstance(seq, bool) or not isinstance(seq, (int, float)) or \
                not math.isfinite(seq) or seq != int(seq) or not 0 <= seq < 2 ** 53:
            raise ValueError("seq must be an integer >= 0")
        seq = int(seq)
    return req, seq


def _same_view(a: dict, b: dict) -> bool:
    return (all(abs(_wrap(x - y)) < 1e-6 for x, y in zip(a["rotate"], b["rotate"]))
            and abs(a["zoom"] - b["zoom"]) < 1e-9 and a["mode"] == b["mode"]
            and a["window"] == b["window"] and a["tf"] == b["tf"])


# --------------------------------------------------------------------------
# the viewer thread
# --------------------------------------------------------------------------
class _Viewer:
    """One thread that runs ``render(request)``; only the latest pending request waits.

    A *refresh* (the same turned view again because the volume grew, not a page's own
    request) waits until ``refresh_s`` after the previous render ended, and at least
    ``duty`` times that render's duration: so a turned view follows the growing volume
    without taking more than 1/(1+duty) of the machine from the live image.  A page's
    request replaces a waiting refresh and runs at once."""

    def __init__(self, render: Callable, deliver: Callable, *, refresh_s: float = 2.0,
                 duty: float = 3.0):
        self._render = render
        self._deliver = deliver
        self.refresh_s, self.duty = max(0.0, float(refresh_s)), max(0.0, float(duty))
        self._last_end = -math.inf
        self._last_s = 0.0
        self._cond = threading.Condition()
        self._pending: tuple[dict, Any, bool] | None = None
        self._stop = False
        self.busy = False
        self.requests = self.renders = self.replaced = self.errors = 0
        self.thread = threading.Thread(target=self._run, name="lscem-live-viewer",
                                       daemon=True)

    def start(self) -> None:
        self.thread.start()

    def submit(self, request: dict, tag, refresh: bool = False) -> None:
        with self._cond:
            if self._pending is not None:
                self.replaced += 1
            self._pending = (request, tag, bool(refresh))
            self.requests += 1
            self._cond.notify()

    def stop(self, timeout: float) -> None:
        with self._cond:
            self._stop = True
            self._pending = None
            self._cond.notify_all()
        if self.thread.is_alive() and threading.current_thread() is not self.thread:
            self.thread.join(max(0.0, timeout))

    def _run(self) -> None:
        while True:
            with self._cond:
                while True:
                    while self._pending is None and not self._stop:
                        self._cond.wait()
                    if self._stop:
                        return
                    request, tag, refresh = self._pending
                    if refresh:
                        due = self._last_end + max(self.refresh_s, self.duty * self._last_s)
                        left = due - time.monotonic()
                        if left > 0:               # a page's request may come meanwhile
                            self._cond.wait(left)
                            continue
                    self._pending = None
                    break
                self.busy = True
            t0 = time.perf_counter()
            png = info = err = None
            try:
                out = self._render({**request, "rotate": list(request["rotate"])})
                if not (isinstance(out, tuple) and len(out) == 2):
                    raise TypeError(f"render must return (png bytes, info dict), got "
                                    f"{type(out).__name__}")
                png, info = out
                if isinstance(png, (bytearray, memoryview)):
                    png = bytes(png)
                if not isinstance(png, bytes) or not png.startswith(b"\x89PNG\r\n\x1a\n"):
                    raise TypeError("render must return the bytes of a PNG file")
                info = jsonable(dict(info or {}))
            except Exception as exc:                  # noqa: BLE001 - reported to the page
                err = f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
                err = err.rstrip(": ")[:500]
                self.errors += 1
            ms = (time.perf_counter() - t0) * 1e3
            self.renders += 1
            with self._cond:
                self._last_end, self._last_s = time.monotonic(), ms / 1e3
                self.busy = False
                if self._stop:
                    return
            try:
                self._deliver(request, tag, png, info, err, ms)
            except Exception:                         # noqa: BLE001 - the loop is gone
                pass


# --------------------------------------------------------------------------
# clients
# --------------------------------------------------------------------------
class _Client:
    __slots__ = ("ws", "id", "pending", "rows", "errors", "wake", "task", "sent",
                 "coalesced", "closed", "peer")

    def __init__(self, ws, cid: int, peer):
        self.ws = ws
        self.id = cid
        self.peer = peer
        self.pending: dict[str, Any] = {}
        self.rows: dict[int, dict] = {}
        self.errors: deque = deque(maxlen=8)
        self.wake = asyncio.Event()
        self.task: asyncio.Task | None = None
        self.sent = 0
        self.coalesced = 0
        self.closed = False

    def put(self, kind: str, msg) -> None:
        if kind in self.pending:
            self.coalesced += 1
        self.pending[kind] = msg
        self.wake.set()

    def error(self, message: str, **extra) -> None:
        self.errors.append({"type": "error", "message": message, **extra})
        self.wake.set()

    def take(self) -> list:
        out = []
        pend, self.pending = self.pending, {}
        for kind in _ORDER:
            if kind == "quality" and self.rows:
                out.append({"type": "quality", "rows": list(self.rows.values())})
                self.rows = {}
            elif kind == "error":
                out.extend(self.errors)
                self.errors.clear()
            elif kind in pend:
                out.append(pend[kind])
        return out


def _dumps(msg) -> str:
    return json.dumps(msg, separators=(",", ":"), allow_nan=False, default=str)


# --------------------------------------------------------------------------
# the server
# --------------------------------------------------------------------------
class LiveServer:
    """Serves a :class:`LiveHub` to browsers (module docstring).

    Parameters
    ----------
    hub : LiveHub
    host, port : where to listen (port 0: a free port, see :attr:`port` after start).
    token : str, optional
        Required on every request when given; generated when the host is not loopback.
    render : callable, optional
        ``render(request) -> (png, info)`` makes the overview turnable: called on one
        dedicated thread with ``{"rotate": [ax, ay, az], "zoom", "mode", "window",
        "tf"}``; newer requests replace a waiting one; exceptions go to the page.
    max_message_bytes : int
        Largest WebSocket message accepted from a page (larger closes it, code 1009).
    modes : sequence of str, optional
        Overview modes a page may ask for (default: ``hub.info["modes"]``, else the
        default view's mode).
    view_default : dict, optional
        The overview's default request (what 'r' on the page returns to; default
        ``hub.info["overview_view"]``, else rotate 30,20,0, zoom 1, the info's mode and
        window).
    min_interval_s : float
        Least time between two batches sent to one client (coalescing window).
    """

    def __init__(self, hub: LiveHub, host: str = "127.0.0.1", port: int = 0, token=None,
                 render: Callable | None = None, max_message_bytes: int = 65536, *,
                 modes=None, view_default: dict | None = None,
                 min_interval_s: float = 1 / 30, heartbeat_s: float = 20.0,
                 max_clients: int = MAX_CLIENTS, view_refresh_s: float = 2.0,
                 view_duty: float = 3.0):
        if not isinstance(hub, LiveHub):
            raise TypeError(f"LiveServer needs a LiveHub, got {type(hub).__name__}")
        if not isinstance(host, str) or not host:
            raise ValueError(f"host must be a non-empty string, got {host!r}")
        if isinstance(port, bool) or not isinstance(port, int) or not 0 <= port <= 65535:
            raise ValueError(f"port must be an integer in 0..65535, got {port!r}")
        if token is not None and (not isinstance(token, str) or not token
                                  or len(token) > 256 or not token.isprintable()):
            raise ValueError("token must be a non-empty printable string of at most 256 "
                             "characters")
        if render is not None and not callable(render):
            raise TypeError("render must be callable or None")
        if int(max_message_bytes) < 256:
            raise ValueError("max_message_bytes must be at least 256")
        self.hub = hub
        self.host = host.strip("[]")
        self.port = int(port)
        self.loopback = _is_loopback(self.host)
        self.token: str | None = token if token is not None else (
            None if self.loopback else secrets.token_urlsafe(16))
        self.render = render
        self.max_message_bytes = int(max_message_bytes)
        self.min_interval_s = max(0.0, float(min_interval_s))
        self.heartbeat_s = float(heartbeat_s)
        self.max_clients = int(max_clients)
        self.view_refresh_s, self.view_duty = float(view_refresh_s), float(view_duty)
        self._view_default_arg, self._modes_arg = view_default, modes
        self._apply_info()
        self._assets = self._read_assets()
        if self.token is not None:
            # the page's own references carry the token (every request needs it)
            q = ("?token=" + urllib.parse.quote(self.token, safe="")).encode()
            for path in ("/", "/index.html"):
                body, ctype = self._assets[path]
                for ref in (b'"app.js"', b'"style.css"', b'"favicon.svg"'):
                    body = body.replace(ref, ref[:-1] + q + b'"')
                self._assets[path] = (body, ctype)
        # state kept on the loop thread
        self._view = dict(self.view_default, rotate=list(self.view_default["rotate"]))
        self._view_seq: int | None = None
        self._view_client: int | None = None
        self._view_active = False
        self._ov: tuple[bytes, dict] | None = None     # the overview shown: (png, meta)
        self._ov_version = 0
        self._session_ov_version = 0
        self._clients: set[_Client] = set()
        self._next_client = 0
        # producer -> loop hand-over
        self._dirty_lock = threading.Lock()
        self._dirty: set[str] = set()
        self._dirty_rows: list[dict] = []
        self._rows_overflow = False
        self._wake_scheduled = False
        self._merged = 0
        # lifecycle
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._runner: web.AppRunner | None = None
        self._viewer: _Viewer | None = None
        self._started = False
        self._bound_host: str | None = None
        self._stopped = threading.Event()
        self._stop_lock = threading.Lock()
        self.counters = {"connections": 0, "rejected": 0, "bad_messages": 0,
                         "view_requests": 0, "forbidden": 0, "sent": 0, "coalesced": 0}

    # ------------------------------------------------------------------ set-up
    def _apply_info(self) -> None:
        """The overview's default view and the modes, from the arguments, else the
        hub's info (again after :meth:`LiveHub.set_info`)."""
        info = self.hub.info if isinstance(self.hub.info, dict) else {}
        self.view_default = self._default_view(self._view_default_arg
                                               or info.get("overview_view"), info)
        m = self._modes_arg if self._modes_arg is not None else info.get("modes")
        if m is None:
            m = [self.view_default["mode"]]
        modes = [str(x) for x in m]
        if not modes:
            raise ValueError("modes must name at least one mode")
        if self.view_default["mode"] not in modes:
            modes.insert(0, self.view_default["mode"])
        self.modes = modes

    @staticmethod
    def _default_view(v, info: dict) -> dict:
        v = dict(v) if isinstance(v, dict) else {}
        mode = v.get("mode", info.get("mode", "mip"))
        window = v.get("window", info.get("window"))
        if not (isinstance(window, (list, tuple)) and len(window) == 2
                and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                        for x in window) and window[0] < window[1]):
            window = None
        rot = v.get("rotate", (30.0, 20.0, 0.0))
        try:
            rot = [_wrap(float(x)) for x in rot][:3]
            if len(rot) != 3:
                raise ValueError
        except (TypeError, ValueError):
            rot = [30.0, 20.0, 0.0]
        try:
            zoom = float(v.get("zoom", 1.0))
        except (TypeError, ValueError):
            zoom = 1.0
        tf = v.get("tf")
        return {"rotate": rot, "zoom": zoom, "mode": str(mode),
                "window": None if window is None else [float(window[0]), float(window[1])],
                "tf": tf if isinstance(tf, str) and tf else None}

    @staticmethod
    def _read_assets() -> dict[str, tuple[bytes, str]]:
        page = resources.files(__package__).joinpath("page")
        out = {}
        cache: dict[str, bytes] = {}
        for path, (name, ctype) in ASSETS.items():
            if name not in cache:
                cache[name] = page.joinpath(name).read_bytes()
            out[path] = (cache[name], ctype)
        return out

    @property
    def url(self) -> str:
        """The page's address (with ``?token=`` where a token applies).  For a wildcard
        bind (0.0.0.0, ::) the host is this machine's name."""
        host = self.host
        if host in ("0.0.0.0", "::", ""):
            host = socket.gethostname() or "127.0.0.1"
        elif host.lower().rstrip(".") == "localhost" and self._bound_host:
            host = self._bound_host          # the address bound (a browser may try ::1 first)
        q = f"?token={self.token}" if self.token else ""
        return f"http://{_url_host(host)}:{self.port}/{q}"

    @property
    def running(self) -> bool:
        return self._started and not self._stopped.is_set()

    def _bind(self) -> socket.socket:
        where = f"{_url_host(self.host)}:{self.port}"
        try:
            infos = socket.getaddrinfo(self.host, self.port, type=socket.SOCK_STREAM,
                                       flags=socket.AI_PASSIVE)
        except socket.gaierror as e:
            raise ServeError(f"cannot serve on {where}: unknown host ({e.strerror})") from None
        if not infos:
            raise ServeError(f"cannot serve on {where}: the host has no address")
        # prefer IPv4 for names such as localhost (one socket, one port)
        infos.sort(key=lambda i: 0 if i[0] == socket.AF_INET else 1)
        family, stype, proto, _, addr = infos[0]
        sock = socket.socket(family, stype, proto)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            if family == socket.AF_INET6 and self.host == "::":
                try:
                    sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 0)
                except OSError:
                    pass
            sock.bind(addr)
            sock.listen(128)
            sock.setblocking(False)
        except OSError as e:
            sock.close()
            hint = (" (another program, or another lscem, uses that port: pick another, "
                    "or 0 for a free one)" if e.errno == errno.EADDRINUSE else "")
            raise ServeError(f"cannot serve on {where}: {e.strerror or e}{hint}") from None
        self._bound_host, self.port = sock.getsockname()[:2]
        return sock

    def _make_app(self) -> web.Application:
        app = web.Application(middlewares=[self._guard], client_max_size=4096)
        r = app.router
        for path in ASSETS:
            r.add_get(path, self._asset)
        for path in IMAGE_PATHS:
            r.add_get(path, self._image)
        r.add_get("/state.json", self._state_json)
        r.add_get("/ws", self._ws)
        return app

    def start(self) -> "LiveServer":
        """Bind and serve on a daemon thread; raises ServeError when that cannot be."""
        if self._started:
            raise ServeError("this LiveServer was already started (make a new one)")
        sock = self._bind()
        self._started = True
        loop = asyncio.new_event_loop()
        self._loop = loop
        ready = threading.Event()
        failure: list[BaseException] = []

        def run() -> None:
            asyncio.set_event_loop(loop)
            try:
                loop.run_until_complete(self._setup(sock))
            except BaseException as exc:             # noqa: BLE001 - reported by start()
                failure.append(exc)
                ready.set()
                sock.close()
                loop.close()
                self._stopped.set()
                return
            ready.set()
            try:
                loop.run_forever()
            finally:
                try:
                    loop.run_until_complete(self._teardown())
                except BaseException:                # noqa: BLE001 - stopping anyway
                    pass
                try:
                    pending = [t for t in asyncio.all_tasks(loop) if not t.done()]
                    for t in pending:
                        t.cancel()
                    if pending:
                        loop.run_until_complete(asyncio.gather(*pending,
                                                               return_exceptions=True))
                    loop.run_until_complete(loop.shutdown_asyncgens())
                finally:
                    loop.close()
                    self._stopped.set()

        self._thread = threading.Thread(target=run, name="lscem-live-server", daemon=True)
        self._thread.start()
        if not ready.wait(15.0) or failure:
            why = failure[0] if failure else "the server thread did not start in 15 s"
            self._stopped.set()
            raise ServeError(f"cannot serve on {_url_host(self.host)}:{self.port}: {why}")
        if self.render is not None:
            self._viewer = _Viewer(self.render, self._from_viewer,
                                   refresh_s=self.view_refresh_s, duty=self.view_duty)
            self._viewer.start()
        self.hub.subscribe(self._on_hub)
        # what the hub had before we listened
        loop.call_soon_threadsafe(self._sync_overview_initial)
        return self

    async def _setup(self, sock) -> None:
        self._runner = web.AppRunner(self._make_app(), access_log=None, handle_signals=False,
                                     shutdown_timeout=1.0)
        await self._runner.setup()
        await web.SockSite(self._runner, sock).start()

    async def _teardown(self) -> None:
        clients = list(self._clients)
        for c in clients:
            c.closed = True
            if c.task is not None:
                c.task.cancel()

        async def bye(c):
            try:
                await asyncio.wait_for(c.ws.send_str(_dumps(
                    {"type": "bye", "reason": "the server is stopping"})), 0.5)
            except BaseException:                    # noqa: BLE001 - closing anyway
                pass
            try:
                await asyncio.wait_for(c.ws.close(code=WSCloseCode.GOING_AWAY,
                                                  message=b"server stopping"), 1.0)
            except BaseException:                    # noqa: BLE001 - closing anyway
                pass

        if clients:
            await asyncio.gather(*(bye(c) for c in clients), return_exceptions=True)
        if self._runner is not None:
            try:
                await asyncio.wait_for(self._runner.cleanup(), 3.0)
            except BaseException:                    # noqa: BLE001 - stopping anyway
                pass

    def stop(self, timeout: float = 5) -> None:
        """Close every client and stop serving; idempotent, never raises."""
        try:
            with self._stop_lock:
                if not self._started or self._stopped.is_set() and self._thread is None:
                    return
                self.hub.unsubscribe(self._on_hub)
                t_end = time.monotonic() + max(0.0, float(timeout))
                if self._viewer is not None:
                    self._viewer.stop(0.0)
                loop, thread = self._loop, self._thread
                self._thread = None
                if loop is not None and not loop.is_closed():
                    try:
                        loop.call_soon_threadsafe(loop.stop)
                    except RuntimeError:
                        pass
                if thread is not None and thread is not threading.current_thread():
                    thread.join(max(0.0, t_end - time.monotonic()))
                if self._viewer is not None:
                    self._viewer.stop(max(0.0, min(1.0, t_end - time.monotonic())))
                self._stopped.set()
        except Exception:                            # noqa: BLE001 - never into the caller
            self._stopped.set()

    def linger(self, seconds: float) -> None:
        """Keep serving for up to ``seconds`` (returns early once stopped)."""
        try:
            s = float(seconds)
        except (TypeError, ValueError):
            return
        if s > 0 and self._started:
            self._stopped.wait(s)

    def __enter__(self):
        return self if self._started else self.start()

    def __exit__(self, *exc):
        self.stop()

    def stats(self) -> dict:
        """Counters: clients now, connections, messages sent, updates coalesced (superseded
        before they were sent: on the way to the loop, or in a client's mailbox), view
        requests, renders (and how many requests a newer one replaced), errors."""
        v = self._viewer
        out = dict(self.counters)
        out["clients"] = len(self._clients)
        out["coalesced"] += self._merged + sum(c.coalesced for c in list(self._clients))
        out["sent"] += sum(c.sent for c in list(self._clients))
        out.update({"renders": v.renders if v else 0, "render_requests": v.requests if v else 0,
                    "render_replaced": v.replaced if v else 0,
                    "render_errors": v.errors if v else 0})
        return out

    # ------------------------------------------------------------------ producer side
    def _on_hub(self, kind: str, payload) -> None:
        """From a producer's thread: mark and wake the loop; never blocks."""
        with self._dirty_lock:
            if kind == "quality":
                if len(self._dirty_rows) < MAX_PENDING_ROWS:
                    self._dirty_rows.append(payload)
                else:
                    self._rows_overflow = True
            elif kind in self._dirty:
                self._merged += 1            # an update superseded before it was sent
            else:
                self._dirty.add(kind)
            if self._wake_scheduled:
                return
            self._wake_scheduled = True
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(self._flush_dirty)
        except RuntimeError:                         # the loop closed meanwhile
            pass

    # ------------------------------------------------------------------ loop side
    def _broadcast(self, kind: str, msg) -> None:
        for c in self._clients:
            c.put(kind, msg)

    def _flush_dirty(self) -> None:
        with self._dirty_lock:
            kinds, self._dirty = self._dirty, set()
            rows, self._dirty_rows = self._dirty_rows, []
            overflow, self._rows_overflow = self._rows_overflow, False
            self._wake_scheduled = False
        if not (kinds or rows or overflow):
            return
        hub = self.hub
        if "info" in kinds:
            try:
                self._apply_info()
            except ValueError:                        # a bad info keeps the old view
                pass
            if not self._view_active:
                self._view = dict(self.view_default, rotate=list(self.view_default["rotate"]))
            for c in self._clients:
                c.put("state", self._state(c))
        for kind in ("live", "coded"):
            if kind in kinds:
                meta = hub.image_meta(kind)
                if meta is not None:
                    self._broadcast(kind, {"type": kind, **meta})
        if "overview" in kinds:
            self._session_overview()
        if "progress" in kinds:
            self._broadcast("progress", {"type": "progress", "progress": hub.latest_progress()})
        if overflow:
            for c in self._clients:
                c.rows = {}
                c.put("state", self._state(c))
        elif rows:
            for c in self._clients:
                if "state" in c.pending:          # the state already holds them
                    c.pending["state"] = self._state(c)
                    continue
                for row in rows:
                    c.rows[row["index"]] = row
                if len(c.rows) > MAX_PENDING_ROWS:
                    c.rows = {}
                    c.put("state", self._state(c))
                else:
                    c.wake.set()
        if "report" in kinds:
            self._broadcast("report", {"type": "report", "report": hub.latest_report()})

    def _sync_overview_initial(self) -> None:
        if self._ov is None and self.hub.image_meta("overview") is not None:
            self._session_overview()

    def _session_overview(self) -> None:
        """The session published an overview: show it, or, while a page has turned the
        view, render the turned view again on the volume as it is now."""
        got = self.hub.image("overview")
        if got is None:
            return
        png, meta = got
        if meta["version"] == self._session_ov_version:
            return
        self._session_ov_version = meta["version"]
        if self._view_active and self._viewer is not None:
            self._viewer.submit(self._view, (self._view_seq, meta["nz"], self._view_client),
                                refresh=True)
            return
        self._show_overview(png, meta["nz"], meta["info"], None, "session")

    def _show_overview(self, png: bytes, nz, info, seq, source: str, **extra) -> None:
        self._ov_version += 1
        meta = {"version": self._ov_version, "nz": nz, "info": info, "seq": seq,
                "source": source, "bytes": len(png), **extra}
        self._ov = (png, meta)
        self._broadcast("overview", {"type": "overview", **meta})

    def _from_viewer(self, request, tag, png, info, err, ms) -> None:
        """From the viewer thread: hand the result to the loop."""
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(self._view_result, request, tag, png, info, err, ms)
        except RuntimeError:
            pass

    def _view_result(self, request, tag, png, info, err, ms) -> None:
        seq, nz_hint, client = tag
        if err is not None:
            self._broadcast("view_error", {"type": "view_error", "seq": seq, "message": err,
                                           "request": request})
            return
        if not self._view_active and not _same_view(request, self._view):
            return                                   # reset meanwhile: the session's shows
        nz = info.get("nz") if isinstance(info.get("nz"), int) else nz_hint
        if nz is None:
            m = self.hub.image_meta("overview") or self.hub.image_meta("live")
            nz = m["nz"] if m else 0
        self._show_overview(png, nz, info, seq, "view", request=request,
                            render_ms=round(ms, 2), client=client)

    def _state(self, client: _Client | None = None) -> dict:
        snap = self.hub.snapshot()
        snap["images"]["overview"] = None if self._ov is None else self._ov[1]
        return {"type": "state", **snap, "turnable": self.render is not None,
                "modes": self.modes, "view": self._view, "view_seq": self._view_seq,
                "view_default": self.view_default, "view_active": self._view_active,
                "limits": {"zoom": list(ZOOM_RANGE), "max_message_bytes": self.max_message_bytes,
                           "tf_chars": MAX_TF_CHARS},
                "server_time": round(time.time(), 3),
                "you": None if client is None else client.id}

    # ------------------------------------------------------------------ HTTP
    def _authorised(self, request: web.Request) -> bool:
        if self.token is None:
            return True
        given = request.query.get("token", "")
        return hmac.compare_digest(given.encode("utf-8", "surrogateescape"),
                                   self.token.encode("utf-8"))

    @web.middleware
    async def _guard(self, request: web.Request, handler):
        if not self._authorised(request):
            self.counters["forbidden"] += 1
            resp = web.Response(status=403, text="403: forbidden (this page needs its "
                                                 "?token=... -- use the URL lscem printed)\n")
        else:
            try:
                resp = await handler(request)
            except web.HTTPException as exc:
                resp = web.Response(status=exc.status, text=f"{exc.status}: {exc.reason}\n")
        if not isinstance(resp, web.WebSocketResponse) and not resp.prepared:
            for k, v in _SECURITY_HEADERS.items():
                resp.headers.setdefault(k, v)
        return resp

    async def _asset(self, request: web.Request) -> web.Response:
        body, ctype = self._assets[request.path]
        return web.Response(body=body, headers={"Content-Type": ctype})

    async def _image(self, request: web.Request) -> web.Response:
        kind = IMAGE_PATHS[request.path]
        if kind == "overview":
            self._flush_dirty()
            got = self._ov
        else:
            got = self.hub.image(kind)
        if got is None:
            raise web.HTTPNotFound(reason=f"no {kind} image yet")
        png, meta = got
        return web.Response(body=png, headers={
            "Content-Type": "image/png", "X-Lscem-Version": str(meta["version"]),
            "X-Lscem-Nz": str(meta["nz"]),
            "Access-Control-Expose-Headers": "X-Lscem-Version, X-Lscem-Nz"})

    async def _state_json(self, request: web.Request) -> web.Response:
        self._flush_dirty()
        return web.Response(text=_dumps(self._state()),
                            headers={"Content-Type": "application/json; charset=utf-8"})

    def _origin_ok(self, request: web.Request) -> bool:
        """A browser's WebSocket from another site's page (which CORS does not stop)
        is refused: the Origin, when sent, must name the host the page was served as."""
        origin = request.headers.get("Origin")
        if origin is None:
            return True
        host = request.headers.get("Host", "")
        o = origin.lower().split("://", 1)
        return len(o) == 2 and o[0] in ("http", "https") and o[1].rstrip("/") == host.lower()

    async def _ws(self, request: web.Request):
        if not self._origin_ok(request):
            self.counters["forbidden"] += 1
            return web.Response(status=403, text="403: cross-origin WebSocket refused\n")
        if len(self._clients) >= self.max_clients:
            self.counters["rejected"] += 1
            return web.Response(status=503, text=f"503: at most {self.max_clients} pages at "
                                                 f"once\n")
        ws = web.WebSocketResponse(max_msg_size=self.max_message_bytes, timeout=1.0,
                                   heartbeat=self.heartbeat_s if self.heartbeat_s > 0 else None)
        await ws.prepare(request)
        self._next_client += 1
        self.counters["connections"] += 1
        c = _Client(ws, self._next_client, request.remote)
        self._clients.add(c)
        self._flush_dirty()
        c.put("state", self._state(c))
        c.task = asyncio.get_running_loop().create_task(self._sender(c))
        try:
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    self._on_text(c, msg.data)
                elif msg.type == WSMsgType.BINARY:
                    self.counters["bad_messages"] += 1
                    c.error("binary messages are not understood; send JSON text")
                elif msg.type == WSMsgType.ERROR:
                    break
        except Exception:                            # noqa: BLE001 - this client only
            pass
        finally:
            c.closed = True
            self._clients.discard(c)
            self.counters["sent"] += c.sent
            self.counters["coalesced"] += c.coalesced
            if c.task is not None:
                c.task.cancel()
            try:
                await asyncio.wait_for(ws.close(), 1.0)
            except BaseException:                    # noqa: BLE001 - gone anyway
                pass
        return ws

    async def _sender(self, c: _Client) -> None:
        """Drain one client's mailbox; only this task ever waits on its socket."""
        try:
            while not c.closed:
                await c.wake.wait()
                c.wake.clear()
                msgs = c.take()
                for m in msgs:
                    await c.ws.send_str(_dumps(m))
                    c.sent += 1
                if self.min_interval_s:
                    await asyncio.sleep(self.min_interval_s)
        except asyncio.CancelledError:
            raise
        except Exception:                            # noqa: BLE001 - the socket went away
            c.closed = True

    def _on_text(self, c: _Client, data: str) -> None:
        try:
            msg = json.loads(data)
        except (ValueError, RecursionError):
            self.counters["bad_messages"] += 1
            c.error("not JSON")
            return
        if not isinstance(msg, dict):
            self.counters["bad_messages"] += 1
            c.error("a message must be a JSON object with a 'type'")
            return
        kind = msg.get("type")
        if kind == "view":
            self._on_view(c, msg)
        elif kind == "ping":
            t = msg.get("t")
            c.put("pong", {"type": "pong", "t": t if isinstance(t, (int, float))
                           and not isinstance(t, bool) and math.isfinite(t) else None,
                           "server_time": round(time.time(), 3)})
        elif kind == "state":
            c.put("state", self._state(c))
        else:
            self.counters["bad_messages"] += 1
            c.error(f"unknown message type {str(kind)[:40]!r}")

    def _on_view(self, c: _Client, msg: dict) -> None:
        seq = msg.get("seq")
        if self._viewer is None:
            c.error("this overview cannot be turned (the server has no renderer)",
                    seq=seq if isinstance(seq, int) else None)
            return
        try:
            req, seq = validate_view(msg, self._view, self.modes)
        except ValueError as exc:
            self.counters["bad_messages"] += 1
            c.error(f"view request refused: {exc}", seq=seq if isinstance(seq, int) else None)
            return
        self.counters["view_requests"] += 1
        changed = not _same_view(req, self._view)
        self._view, self._view_seq, self._view_client = req, seq, c.id
        if changed:
            self.hub.record_view({**req, "seq": seq, "client": c.id})
        self._broadcast("view", {"type": "view", "view": req, "seq": seq, "client": c.id})
        if _same_view(req, self.view_default):
            self._view_active = False
            got = self.hub.image("overview")
            if got is not None:
                png, meta = got
                self._session_ov_version = meta["version"]
                self._show_overview(png, meta["nz"], meta["info"], seq, "session",
                                    client=c.id)
                return
        else:
            self._view_active = True
        self._viewer.submit(req, (seq, None, c.id))
