"""From the bench loop to the pages: :class:`Broadcaster`.

The bench loop (a track, a collection, a replay) calls :meth:`Broadcaster.publish` from its own
thread; the server's event loop (another thread) sends to each connected page. ``publish``
never waits and never raises: the message is serialised once, then put in each page's
mailbox under a lock held for a few list operations, and the page's sender is woken with
``loop.call_soon_threadsafe`` (a write to a non-blocking pipe). Nothing the pages do reaches
the loop.

Each page (:class:`Client`) has

- a **frame queue** of :attr:`Broadcaster.queue_size` frames: when a page has not taken the
  older ones yet (a slow browser, a slow network, a hidden tab), the oldest is dropped and
  counted (:attr:`Client.dropped`) — the page shows the newest frame, never a backlog. The
  server sends a page a frame only while fewer than :data:`WINDOW` it was sent are not yet
  acknowledged (the page says "ack" when it has drawn one), so frames do not pile up unseen in
  the network's buffers either: they wait here, where a newer one replaces them;
- the **latest state** of every other kind (``setup``, ``progress``, ``end``): a new one
  replaces the one not yet sent (a state is a snapshot: nothing is lost by sending the newest).

A page that connects late is sent the setup, the latest progress, the latest frame and the
end, if there was one.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections import deque

FRAME = "frame"
WINDOW = 2  # frames a page may have been sent and not yet acknowledged


class Client:
    """One connected page: its mailbox, its drop count, and how to wake its sender."""

    def __init__(self, loop: asyncio.AbstractEventLoop, queue_size: int) -> None:
        self.loop = loop
        self.frames: deque[str] = deque()
        self.states: dict[str, str] = {}
        self.queue_size = queue_size
        self.dropped = 0  # frames dropped because this page had not taken the older ones
        self.sent = 0
        self.in_flight = 0  # frames sent, not yet acknowledged
        self.sending = 0  # messages taken from the mailbox and not yet written to the socket
        self.event = asyncio.Event()
        self._wake_pending = False
        self.closed = False
        self.closing = False  # the server is stopping: send what waits, then close

    def _wake(self) -> None:  # in the server's loop
        self.event.set()

    def take(self, lock: threading.Lock, max_frames: int | None = None) -> list[tuple[str, str]]:
        """What may be sent now: the states first (setup before anything), then up to
        ``max_frames`` frames, oldest first (the others wait, and are dropped if newer ones come
        first), then the end once no frame waits; clears the wake-up."""
        with lock:
            out = [(k, self.states.pop(k)) for k in ("setup", "progress") if k in self.states]
            n = len(self.frames) if max_frames is None else max(0, min(max_frames, len(self.frames)))
            out += [(FRAME, self.frames.popleft()) for _ in range(n)]
            if not self.frames:  # the end (and any other state) after the last frame
                out += list(self.states.items())
                self.states.clear()
            self._wake_pending = False
            self.event.clear()
            self.sending += len(out)
        return out


class Broadcaster:
    """Messages from the bench loop to every connected page (module description).
    ``queue_size``: frames each page may have waiting (1–8)."""

    def __init__(self, queue_size: int = 2) -> None:
        if not 1 <= int(queue_size) <= 8:
            raise ValueError(f"queue_size must be 1 to 8 frames, got {queue_size}")
        self.queue_size = int(queue_size)
        self._lock = threading.Lock()
        self._clients: list[Client] = []
        self._latest: dict[str, str] = {}  # kind → the latest message, for a page that connects later
        self.published = 0  # frames published
        self.errors = 0  # messages that could not be serialised or delivered (never raised)
        self.last_error: str | None = None
        self.dropped_gone = 0  # drops of the pages that have disconnected
        self.max_dropped_gone = 0
        self.clients_seen = 0

    # ---------------------------------------------------------------- the bench loop's side

    def publish(self, message: dict) -> None:
        """Send ``message`` (a dict with ``type``) to every page; returns at once, never raises."""
        try:
            text = json.dumps(message, allow_nan=False, separators=(",", ":"))
            kind = str(message.get("type", FRAME))
        except Exception as e:  # a message that cannot be JSON: counted, the loop goes on
            self.errors += 1
            self.last_error = f"{type(e).__name__}: {e}"
            return
        wake = []
        with self._lock:
            if kind == FRAME:
                self.published += 1
            self._latest[kind] = text
            for c in self._clients:
                if kind == FRAME:
                    if len(c.frames) >= c.queue_size:
                        c.frames.popleft()
                        c.dropped += 1
                    c.frames.append(text)
                else:
                    c.states[kind] = text
                if not c._wake_pending:
                    c._wake_pending = True
                    wake.append(c)
        for c in wake:
            try:
                c.loop.call_soon_threadsafe(c._wake)
            except RuntimeError:  # its loop has closed: the page is gone, and is no longer waited for
                c.closed = True
                self.disconnect(c)
            except Exception as e:
                self.errors += 1
                self.last_error = f"{type(e).__name__}: {e}"

    @property
    def has_clients(self) -> bool:
        return bool(self._clients)

    # ---------------------------------------------------------------- the server's side

    def connect(self, loop: asyncio.AbstractEventLoop | None = None) -> Client:
        """A new page (called in the server's loop): its mailbox primed with the latest state."""
        c = Client(loop or asyncio.get_running_loop(), self.queue_size)
        with self._lock:
            for kind, text in self._latest.items():
                if kind == FRAME:
                    c.frames.append(text)
                else:
                    c.states[kind] = text
            c._wake_pending = True
            c.event.set()
            self._clients.append(c)
            self.clients_seen += 1
        return c

    def close_all(self) -> None:
        """Ask every page's sender to send what waits, then close its websocket (a clean close:
        a page's last messages are not lost to a reset connection)."""
        with self._lock:
            clients = list(self._clients)
            for c in clients:
                c.closing = True
        for c in clients:
            try:
                c.loop.call_soon_threadsafe(c._wake)
            except RuntimeError:
                c.closed = True

    def disconnect(self, client: Client) -> None:
        with self._lock:
            if client in self._clients:
                self._clients.remove(client)
                self.dropped_gone += client.dropped
                self.max_dropped_gone = max(self.max_dropped_gone, client.dropped)
            client.closed = True

    def take(self, client: Client, max_frames: int | None = None) -> list[tuple[str, str]]:
        """``(kind, text)`` of what ``client`` may be sent now (:meth:`Client.take`)."""
        return client.take(self._lock, max_frames)

    def pending(self) -> int:
        """Messages waiting in all mailboxes or being written to a page."""
        with self._lock:
            return sum(len(c.frames) + len(c.states) + c.sending for c in self._clients)

    def wait_sent(self, timeout_s: float = 1.0) -> bool:
        """Wait until every page's queue of frames is empty (sent), at most ``timeout_s``; True
        when it is. Only for a source that may wait for its pages — a replay of a collected run,
        never the bench loop, which must not."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                if all(not c.frames for c in self._clients):
                    return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.002)

    def stats(self) -> dict:
        """Frames published, pages connected now and ever, frames dropped (in all, and for the
        page that lost the most), messages that failed."""
        with self._lock:
            now = [c.dropped for c in self._clients]
            return {"published": self.published, "clients": len(self._clients), "clients_seen": self.clients_seen,
                    "dropped": self.dropped_gone + sum(now), "max_dropped": max([self.max_dropped_gone, *now]),
                    "errors": self.errors}
