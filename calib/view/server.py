"""The page's server: a Starlette app run by uvicorn on a thread of its own.

Routes (nothing else; every one only reads — the page can watch, never command):

- ``GET /`` — the page (``static/index.html``);
- ``GET /static/NAME`` — its script and style, shipped in the package (no CDN, no network);
- ``WS /ws`` — the stream of :mod:`calib.view.messages`, from a :class:`~calib.view.broadcast.Broadcaster`;
  what the page sends is read only as acknowledgements (a frame drawn: the next may come) and to
  notice that it has gone.

**The bind rule** (:func:`bind_rule`): the server listens on 127.0.0.1 unless told otherwise;
a host that is not a loopback address is taken only when given explicitly, and then every
request must carry a random token in its URL (``?token=…``, printed with the address);
without it, or with another, the answer is 403. On a loopback address the ``Host`` header must
name a loopback host (a web page elsewhere cannot reach the server by rebinding a name to
127.0.0.1), and a websocket opened by a browser page must come from the server's own origin.
Every response carries a Content-Security-Policy that lets the page load only from the server.

:class:`ViewServer` binds the socket itself (so a port in use is one line, and ``port=0`` a
free port), runs ``uvicorn.Server`` in a daemon thread with its own event loop (a bench loop
on the main thread is never slowed by it, and Ctrl-C reaches the main thread as without the
view), and :meth:`ViewServer.stop` gives the pages a moment to receive the last messages, then
shuts down.
"""

from __future__ import annotations

import asyncio
import contextlib
import ipaddress
import secrets
import socket
import threading
import time
from dataclasses import dataclass
from importlib import resources
from urllib.parse import urlsplit

from calib.errors import UserError
from calib.view.broadcast import FRAME, WINDOW, Broadcaster

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
STATIC_FILES = ("index.html", "view.js", "view.css")
_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
          ".css": "text/css; charset=utf-8"}
_LOOPBACK_NAMES = ("localhost",)


def is_loopback(host: str) -> bool:
    """Whether ``host`` (an address or ``localhost``) is this machine's loopback."""
    h = host.strip().strip("[]").lower()
    if h in _LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class Bind:
    """Where the server listens and the token its requests need (None: loopback, no token)."""

    host: str
    port: int
    token: str | None

    def url(self, port: int | None = None) -> str:
        h = self.host
        shown = "127.0.0.1" if h == "0.0.0.0" else "[::1]" if h == "::" else f"[{h}]" if ":" in h else h
        q = f"?token={self.token}" if self.token else ""
        return f"http://{shown}:{self.port if port is None else port}/{q}"


def bind_rule(host: str | None, port: int, *, host_option: str = "--host") -> Bind:
    """The bind rule (module description): ``host`` None is 127.0.0.1; a loopback host needs no
    token; any other host — given explicitly with ``host_option`` — gets a fresh random token.
    A host that is neither an IP address nor ``localhost`` is refused (:class:`UserError`,
    naming ``host_option``): the address the server is reachable on must be the one typed."""
    if host is None:
        return Bind(DEFAULT_HOST, int(port), None)
    h = host.strip()
    if is_loopback(h):
        return Bind(h.strip("[]"), int(port), None)
    try:
        ipaddress.ip_address(h.strip("[]"))
    except ValueError:
        raise UserError(f"{host_option} {host!r}: give an IP address of this machine (0.0.0.0: every "
                        "interface; the default is 127.0.0.1, this machine only)") from None
    return Bind(h.strip("[]"), int(port), secrets.token_urlsafe(18))


def _static(name: str) -> str:
    return resources.files("calib.view").joinpath("static", name).read_text(encoding="utf-8")


def build_app(broadcaster: Broadcaster, bind: Bind):
    """The Starlette app (module description)."""
    from starlette.applications import Starlette
    from starlette.responses import PlainTextResponse, Response
    from starlette.routing import Route, WebSocketRoute
    from starlette.websockets import WebSocket, WebSocketDisconnect

    token = bind.token
    pages = {name: _static(name) for name in STATIC_FILES}
    q = f"?token={token}" if token else ""
    pages["index.html"] = pages["index.html"].replace("__TOKEN_QUERY__", q)
    csp = ("default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' data:; connect-src 'self'; "
           "base-uri 'none'; form-action 'none'; frame-ancestors 'none'")

    def allowed(scope_headers, query) -> str | None:
        """Why a request is refused (None: it is not)."""
        if token is not None:
            given = query.get("token", "")
            if not secrets.compare_digest(given.encode(), token.encode()):
                return "this view needs the token printed with its address"
        host = scope_headers.get("host", "")
        if token is None:  # loopback: a page elsewhere must not reach it through a rebound name
            name = urlsplit(f"//{host}").hostname or ""
            if not is_loopback(name):
                return "not a loopback Host"
        return None

    async def page(request):
        why = allowed(request.headers, request.query_params)
        if why:
            return PlainTextResponse(f"403: {why}\n", status_code=403)
        name = request.path_params.get("name", "index.html")
        if name not in pages:
            return PlainTextResponse("404\n", status_code=404)
        suffix = name[name.rfind("."):]
        return Response(pages[name], media_type=_TYPES[suffix],
                        headers={"Content-Security-Policy": csp, "Cache-Control": "no-store",
                                 "X-Content-Type-Options": "nosniff", "Referrer-Policy": "no-referrer"})

    async def ws(websocket: WebSocket):
        why = allowed(websocket.headers, websocket.query_params)
        origin = websocket.headers.get("origin")
        if why is None and origin is not None:  # a browser page: only the server's own
            if urlsplit(origin).netloc.lower() != websocket.headers.get("host", "").lower():
                why = "another origin"
        if why:
            await websocket.close(code=1008)  # before accept: uvicorn answers the handshake with 403
            return
        await websocket.accept()
        client = broadcaster.connect()
        reader = asyncio.ensure_future(_acks(websocket, client))
        try:
            while not reader.done():
                waiter = asyncio.ensure_future(client.event.wait())
                await asyncio.wait({waiter, reader}, return_when=asyncio.FIRST_COMPLETED)
                waiter.cancel()
                if reader.done():
                    break
                first = client.sent == 0
                reported = client.dropped
                for kind, text in broadcaster.take(client, WINDOW - client.in_flight):
                    try:
                        await websocket.send_text(text)
                    finally:
                        client.sending -= 1
                    client.sent += 1
                    client.in_flight += kind == FRAME
                if first or client.dropped != reported:  # this page's own losses, when they change
                    await websocket.send_text(f'{{"type":"stats","dropped":{client.dropped}}}')
                if client.closing and not client.frames and not client.states:
                    await websocket.close(code=1000)  # the close handshake: the page reads everything first
                    await asyncio.wait({reader}, timeout=2.0)
                    break
        except (WebSocketDisconnect, RuntimeError, OSError):
            pass
        finally:
            broadcaster.disconnect(client)
            reader.cancel()

    async def _acks(websocket: WebSocket, client) -> None:
        """Read what the page sends until it goes: each message acknowledges one frame (it has
        been drawn), whatever it says — there is nothing a page can ask for."""
        with contextlib.suppress(WebSocketDisconnect, RuntimeError):
            while True:
                msg = await websocket.receive()
                if msg["type"] == "websocket.disconnect":
                    return
                client.in_flight = max(0, client.in_flight - 1)
                client.event.set()

    return Starlette(routes=[Route("/", page), Route("/static/{name}", page), WebSocketRoute("/ws", ws)])


class ViewServer:
    """The server on its own thread (module description); a context manager."""

    def __init__(self, broadcaster: Broadcaster, bind: Bind, *, port_option: str = "--port") -> None:
        self.broadcaster = broadcaster
        self.bind = bind
        self.port_option = port_option
        self.port: int | None = None
        self._server = None
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None

    @property
    def url(self) -> str:
        return self.bind.url(self.port)

    def start(self, timeout_s: float = 10.0) -> ViewServer:
        import uvicorn

        if self.bind.token is None and not is_loopback(self.bind.host):
            raise UserError(f"{self.bind.host}: a view on a non-loopback address needs a token (bind_rule)")
        family = socket.AF_INET6 if ":" in self.bind.host else socket.AF_INET
        host = "127.0.0.1" if self.bind.host == "localhost" else self.bind.host
        sock = socket.socket(family, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, self.bind.port))
            sock.listen(16)
        except OSError as e:
            sock.close()
            hint = " (another view or program uses it; --port 0 takes a free one)" if e.errno == 98 else ""
            raise UserError(f"{self.port_option} {self.bind.port}: cannot listen on {self.bind.host}:"
                            f"{self.bind.port}: {e.strerror or e}{hint}") from None
        self._sock = sock
        self.port = sock.getsockname()[1]
        app = build_app(self.broadcaster, self.bind)
        config = uvicorn.Config(app, log_level="warning", access_log=False, lifespan="off", loop="asyncio",
                                http="h11", ws="websockets-sansio", timeout_graceful_shutdown=2,
                                ws_ping_interval=None)
        server = uvicorn.Server(config)
        self._server = server
        self._thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, name="calib-view",
                                        daemon=True)
        self._thread.start()
        deadline = time.monotonic() + timeout_s
        while not server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                server.should_exit = True  # a server still starting stops too
                self._thread.join(1.0)
                self._close_socket()
                raise UserError(f"the view's server did not start on {self.bind.host}:{self.port}")
            time.sleep(0.01)
        return self

    def stop(self, grace_s: float = 1.0) -> None:
        """Let the pages take what is waiting (up to ``grace_s``), then shut the server down."""
        if self._server is None:
            return
        deadline = time.monotonic() + grace_s
        while self.broadcaster.pending() and time.monotonic() < deadline:
            time.sleep(0.02)
        self.broadcaster.close_all()  # each page closed cleanly, after its last messages
        while self.broadcaster.has_clients and time.monotonic() < deadline + 1.0:
            time.sleep(0.02)
        self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._close_socket()
        self._server = None

    def wait(self) -> None:
        """Serve until the server stops (or Ctrl-C in the caller)."""
        while self._thread is not None and self._thread.is_alive():
            self._thread.join(timeout=0.5)

    def _close_socket(self) -> None:
        if self._sock is not None:
            with contextlib.suppress(OSError):
                self._sock.close()
            self._sock = None

    def __enter__(self) -> ViewServer:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
