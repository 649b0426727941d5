"""``calib view``: the bench seen live in a browser (docs/view.md).

A local web server (Starlette on uvicorn, on a thread of its own) serves one page, shipped in
``static/`` (no CDN, no network), and streams to it over a websocket what the bench loop
publishes:

- :mod:`calib.view.messages` — a frame, a collection's progress and the array as JSON (SI);
- :mod:`calib.view.broadcast` — :class:`Broadcaster`: ``publish`` from the loop never blocks or
  raises; each page has a bounded queue, a slow page loses its older frames, counted;
- :mod:`calib.view.feeds` — the callbacks of ``calib track`` and ``calib collect`` that feed it,
  and the pace of a replay;
- :mod:`calib.view.server` — the routes (read only), the bind rule (127.0.0.1 by default; any
  other address only when given, and then a token in the URL), the server's thread;
- :mod:`calib.view.session` — one command's view, and ``calib view --replay``'s sources.
"""

from calib.view.broadcast import Broadcaster
from calib.view.server import Bind, ViewServer, bind_rule
from calib.view.session import (
    ViewSession,
    collect_view,
    finish_view,
    open_replay,
    run_replay,
    start_view,
    stopped_by,
)

__all__ = ["Bind", "Broadcaster", "ViewServer", "ViewSession", "bind_rule", "collect_view", "finish_view",
           "open_replay", "run_replay", "start_view", "stopped_by"]
