"""A view for one command: the broadcaster, the server on its thread, the feeds, and what is
said at the end (:class:`ViewSession`); what is replayed (:func:`open_replay`,
:func:`run_replay`).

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

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from calib.view.broadcast import Broadcaster
from calib.view.feeds import Pacer, TrackFeed, chain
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
