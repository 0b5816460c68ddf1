"""The live page: a browser view of an acquisition while it runs (``--serve``).

::

    from lscem.live import LiveHub, LiveServer, parse_serve_address, ServeError, png_bytes

    hub = LiveHub(title="lscem acquire: phantom", info={"slices": 40, "step_um": 3.0})
    srv = LiveServer(hub, *parse_serve_address("8080"), render=None).start()
    print("live page:", srv.url)
    hub.live(png_bytes(u8), nz, {"depth_um": z})   # from any thread, never blocks
    ...
    srv.linger(60); srv.stop()

:class:`LiveHub` (lscem.live.hub) keeps the latest state and needs nothing beyond the
standard library; :class:`LiveServer` (lscem.live.server) serves it with aiohttp on its
own thread.  The page, the protocol and the security rules: docs/live.md.
"""

from .hub import LiveHub, png_bytes
from .server import LiveServer, ServeError, parse_serve_address

__all__ = ["LiveHub", "LiveServer", "ServeError", "parse_serve_address", "png_bytes"]
