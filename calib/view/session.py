"""A view for one command: the broadcaster, the server on its thread, the feeds, and what is
said at the end (:class:`ViewSession`; started and ended by :func:`start_view` and
:func:`finish_view`, the page of ``calib collect --view`` by :func:`collect_view`); what is
replayed (:func:`open_replay`, :func:`run_replay`).

``calib view --replay FILE``:

- a recorded stream (``/stream``: ``calib simulate --plan TRAJECTORY.toml``, ``calib track
  --bench … --record``) is localized frame by frame with the dipole LM as ``calib track``
  does (:func:`calib.track.run.track_stream`, warm-started, the quality verdict), at
  ``speed`` × the recorded pace, the tracker's poses beside it;
- a collected run (``/configs``) shows each configuration's burst mean (the validity rule and
  background of :func:`calib.data.frames.prepare_frames`), localized the same way, and its
  recorded pose, in order, at ``speed`` × the pace of the collection.

The tracker's pose shown beside a frame is the tracker's sample interpolated at the frame's
time on the recorded clocks (:func:`pirnet.tracking.clock.poses_at`, no lag: the lag is
estimated over the whole track, which ``calib track`` does at the end).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calib.view.broadcast import Broadcaster
from calib.view.feeds import CollectFeed, Pacer, TrackFeed, chain
from calib.view.messages import setup_message
from calib.view.server import Bind, ViewServer


class ViewSession:
    """The broadcaster and the server of one command; ``setup``: the array message
    (:func:`calib.view.messages.setup_message`), sent to every page first."""

    def __init__(self, setup: dict, bind: Bind, *, port_option: str = "--port", queue_size: int = 2) -> None:
        self.broadcaster = Broadcaster(queue_size=queue_size)
        self.broadcaster.publish(setup)
        self.server = ViewServer(self.broadcaster, bind, port_option=port_option)
        self.feeds: list = []

    @property
    def url(self) -> str:
        return self.server.url

    def start(self) -> ViewSession:
        self.server.start()
        return self

    def track_feed(self, array, flags: dict, *, tracker=None, rate_hz: float | None = None) -> TrackFeed:
        feed = TrackFeed(self.broadcaster, array, flags, tracker=tracker,
                         **({} if rate_hz is None else {"rate_hz": rate_hz}))
        self.feeds.append(feed)
        return feed

    def finish(self, *, stopped: str | None = None) -> None:
        """Tell the pages the source has ended (``stopped``: why it stopped early)."""
        for f in self.feeds:
            f.finish(stopped=stopped)
            break  # one end message
        else:
            from calib.view.messages import end_message

            self.broadcaster.publish(end_message(state="stopped" if stopped else "done", reason=stopped))

    def close(self) -> None:
        self.server.stop()

    def report(self) -> str:
        """One line: what the pages were sent and lost, and what went wrong in the feeds."""
        st = self.broadcaster.stats()
        shown = sum(getattr(f, "shown", 0) for f in self.feeds)
        skipped = sum(getattr(f, "skipped", 0) for f in self.feeds)
        errors = st["errors"] + sum(f.errors for f in self.feeds)
        line = (f"view: {st['published']} frames sent to {st['clients_seen']} page(s)"
                + (f" ({skipped} skipped between them at the display rate; the bench kept them all)" if shown else "")
                + f", {st['dropped']} dropped for slow pages (most by one page: {st['max_dropped']})")
        if errors:
            last = next((f.last_error for f in self.feeds if f.last_error), None) or self.broadcaster.last_error
            line += f"; {errors} messages failed ({last})"
        return line

    def __enter__(self) -> ViewSession:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()


def start_view(setup: dict, *, host: str | None, port: int | None, host_option: str = "--view-host",
               port_option: str = "--view-port", say: Callable[[str], None] | None = None) -> ViewSession:
    """A started :class:`ViewSession` for ``setup`` on ``host``:``port`` (defaults 127.0.0.1 and
    :data:`~calib.view.server.DEFAULT_PORT`; refusals name ``host_option`` and ``port_option``),
    its address said through ``say``."""
    from calib.view.server import DEFAULT_PORT, bind_rule

    bind = bind_rule(host, DEFAULT_PORT if port is None else port, host_option=host_option)
    session = ViewSession(setup, bind, port_option=port_option).start()
    if say is not None:
        say(address_line(session))
    return session


def address_line(session: ViewSession) -> str:
    """Where the page is, and who can reach it."""
    where = ("this machine only" if session.server.bind.token is None else
             "reachable from other machines: share the whole address, token included, only with those who should watch")
    return f"view: {session.url} ({where}; the page only watches)"


def finish_view(session: ViewSession | None, *, stopped: str | None = None, keep_open: bool = False,
                say: Callable[[str], None] | None = None) -> None:
    """The end of the work: the pages told (``stopped``: why it ended early), kept open until
    Ctrl-C with ``keep_open``, the server shut down, and what the pages received and lost
    said through ``say``. Nothing without a session."""
    if session is None:
        return
    session.finish(stopped=stopped)
    if keep_open:
        if say is not None:
            say(f"view: still serving {session.url}; Ctrl-C to stop")
        try:
            session.server.wait()
        except KeyboardInterrupt:
            pass
    session.close()
    if say is not None:
        say(session.report())


def stopped_by(e: BaseException) -> str:
    """Why the work stopped early, for the page."""
    from calib.messages import one_line

    return "interrupted (Ctrl-C)" if isinstance(e, KeyboardInterrupt) else f"failed: {one_line(e) or type(e).__name__}"


def collect_view(cfg, plan, out, *, resume: bool, host: str | None, port: int | None,
                 say: Callable[[str], None] | None = None) -> tuple[ViewSession, CollectFeed]:
    """The page of ``calib collect --view`` of ``plan`` on bench ``cfg`` into ``out``, started,
    and the feed of the collection's progress; a resumed run's configurations already in
    ``out`` count as done (configuration k of N, and the time left at this session's pace)."""
    from calib.data.completeness import run_completeness

    have = run_completeness(out) if resume else None
    session = start_view(setup_message(cfg.array, source=f"calib collect {Path(out).name} (bench {cfg.name}, plan "
                                       f"{plan.name})", kind="collect", n_configs=plan.n_configs),
                         host=host, port=port, say=say)
    feed = CollectFeed(session.broadcaster, cfg.array, done_at_start=0 if have is None else have.done)
    session.feeds.append(feed)
    feed.start(plan.n_configs)
    return session, feed


def tracker_at_frames(t_s, pose_t, pose) -> np.ndarray | None:
    """(F, 6) the tracker's poses at the frames' times (module description), None without any."""
    if pose is None or pose_t is None or len(pose_t) < 2:
        return None
    from pirnet.tracking.clock import poses_at

    return poses_at(t_s, pose_t, pose, 0.0)


@dataclass
class Replay:
    """What ``calib view --replay`` shows: the frames (B (F, N, 3), t (F,), valid, noise), the
    dipole-LM method, the tracker's poses at the frames (or None), and the dataset."""

    path: Path
    kind: str  # "stream" or "run"
    ds: object
    B: np.ndarray
    t: np.ndarray
    valid: np.ndarray
    noise_T: np.ndarray | None
    tracker: np.ndarray | None
    method: object
    notes: list

    def setup(self) -> dict:
        what = "stream" if self.kind == "stream" else "collected run"
        return setup_message(self.ds.array, source=f"replay of {self.path.name} ({what})", kind=self.kind,
                             method=self.method.label, n_frames=len(self.t),
                             n_configs=len(self.t) if self.kind == "run" else None)


def open_replay(path) -> Replay:
    """Read ``path`` for a replay: its ``/stream`` when it has one, else its configurations."""
    from calib.data.dataset import read_dataset
    from calib.data.frames import prepare_frames, prepare_stream
    from calib.localize import build_method

    path = Path(path)
    ds = read_dataset(str(path))
    meth = build_method("lm", ds)
    if ds.stream and "B" in ds.stream:
        sf = prepare_stream(ds)
        return Replay(path, "stream", ds, sf.B, sf.t, sf.valid, sf.noise_T,
                      tracker_at_frames(sf.t, sf.pose_t, sf.pose), meth, list(sf.notes))
    fr = prepare_frames(ds)
    t = np.asarray(ds.t, dtype=float)
    with np.errstate(invalid="ignore"):
        t0 = np.nanmin(t, axis=1) if np.isfinite(t).any() else np.arange(len(t), dtype=float)
    if not np.isfinite(t0).all() or (np.diff(t0) < 0).any():  # no usable clock: one configuration a second
        t0 = np.arange(len(fr.B), dtype=float)
    return Replay(path, "run", ds, fr.B, t0, fr.valid, fr.noise_T, fr.gt, meth, list(fr.notes))


def run_replay(rep: Replay, session: ViewSession, *, speed: float, progress=None):
    """Localize ``rep``'s frames with its method, feeding ``session`` and holding the pace at
    ``speed`` × the recorded one; ``progress``: another ``track_stream`` callback (the terminal).
    Returns the :class:`calib.track.run.TrackResult`."""
    from calib.track.run import TRACK_FLAGS, track_stream

    # a run's configurations are few and seconds apart: each one is shown, however fast the replay
    feed = session.track_feed(rep.ds.array, TRACK_FLAGS, tracker=rep.tracker,
                              rate_hz=None if rep.kind == "stream" else 1e9)
    # ... and sent before the next: a replay of a run is no bench loop, it may wait for its pages
    # (a second at most each, so that a page that hangs cannot hold it)
    sent = (lambda k, F, st: session.broadcaster.wait_sent(1.0)) if rep.kind == "run" else None
    return track_stream(rep.B, rep.t, rep.method, noise_T=rep.noise_T, valid=rep.valid,
                        progress=chain(feed, sent, progress, Pacer(rep.t, speed)))
