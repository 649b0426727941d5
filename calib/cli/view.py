"""``calib view``: the bench seen live in a browser — a replay here; ``calib track --view`` and
``calib collect --view`` use the same helpers (:func:`start_view`, :func:`say_address`)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from calib.cli.common import _user_errors, console
from calib.errors import UserError

#: the options the three commands share
ViewPort = Annotated[int | None, typer.Option("--view-port", min=0, max=65535, help="With --view: the port the page is served on (default 8765; 0: any free port).")]
ViewHost = Annotated[str | None, typer.Option("--view-host", help="With --view: serve on this address instead of 127.0.0.1 (this machine only); any other address gets a token in the URL, printed, and requests without it are refused.")]
KeepOpen = Annotated[bool, typer.Option("--keep-open", help="Keep serving the page after the work ends, until Ctrl-C (without it the server shuts down when the work ends).")]


def view_request(view: bool, *, view_host, view_port, keep_open: bool | None = None) -> None:
    """--view-host, --view-port and --keep-open are --view's: refused without it."""
    given = [name for name, v in (("--view-host", view_host), ("--view-port", view_port), ("--keep-open", keep_open))
             if v not in (None, False)]
    if given and not view:
        raise UserError(f"{', '.join(given)} {'is' if len(given) == 1 else 'are'} for the page of --view: add --view")


def stopped_by(e: BaseException) -> str:
    """Why the work stopped early, for the page."""
    from calib.messages import one_line

    return "interrupted (Ctrl-C)" if isinstance(e, KeyboardInterrupt) else f"failed: {one_line(e) or type(e).__name__}"


def start_view(setup: dict, *, host: str | None, port: int | None, host_option: str, port_option: str):
    """A started :class:`calib.view.ViewSession` for ``setup``, its address said."""
    from calib.view import ViewSession, bind_rule
    from calib.view.server import DEFAULT_PORT

    bind = bind_rule(host, DEFAULT_PORT if port is None else port, host_option=host_option)
    session = ViewSession(setup, bind, port_option=port_option).start()
    say_address(session)
    return session


def say_address(session) -> None:
    b = session.server.bind
    where = ("this machine only" if b.token is None else
             "reachable from other machines: share the whole address, token included, only with those who should watch")
    console.print(f"view: {session.url} ({where}; the page only watches)", highlight=False, soft_wrap=True)


def finish_view(session, *, stopped: str | None = None, keep_open: bool = False) -> None:
    """The end of the work: the pages told, kept open until Ctrl-C with ``keep_open``, the
    server shut down, what the pages received and lost said."""
    if session is None:
        return
    session.finish(stopped=stopped)
    if keep_open:
        console.print(f"view: still serving {session.url}; Ctrl-C to stop", highlight=False, soft_wrap=True)
        try:
            session.server.wait()
        except KeyboardInterrupt:
            pass
    session.close()
    console.print(session.report(), highlight=False, soft_wrap=True)


@_user_errors
def view(
    replay: Annotated[Path | None, typer.Option(help="A recording with a /stream (localized frame by frame with the dipole LM, the tracker's poses beside), or a collected run (each configuration's burst mean and recorded pose in order).")] = None,
    speed: Annotated[float, typer.Option(min=0.01, max=1000.0, help="Replay at this many times the recorded pace.")] = 1.0,
    port: Annotated[int, typer.Option(min=0, max=65535, help="The port the page is served on (0: any free port).")] = 8765,
    host: Annotated[str | None, typer.Option(help="Serve on this address instead of 127.0.0.1 (this machine only); any other address gets a token in the URL, printed, and requests without it are refused.")] = None,
    keep_open: KeepOpen = False,
):
    """Show the bench in a browser: the array with each sensor's field, the magnet's estimate
    beside the tracker's pose, the quality verdict and the latency, a 3-D view to turn — here
    for a replay; calib track --view and calib collect --view show a run as it happens. The
    page is served on 127.0.0.1 unless --host says otherwise, can only watch, and a slow or
    closed page never slows the replay (its frames are dropped, counted and said)."""
    from calib.cli.track import _track_display
    from calib.view import open_replay, run_replay

    if replay is None:
        raise UserError("give --replay FILE (a stream or a collected run); calib track --view and calib collect "
                        "--view show a live run")
    from calib.view import bind_rule

    bind_rule(host, port, host_option="--host")  # refused before the file is read
    rep = open_replay(replay)
    for note in rep.notes:
        console.print(f"note: {note}", highlight=False, soft_wrap=True)
    session = start_view(rep.setup(), host=host, port=port, host_option="--host", port_option="--port")
    try:
        with _track_display(len(rep.t), rep.method.label) as show:
            res = run_replay(rep, session, speed=speed, progress=show)
    except BaseException as e:
        finish_view(session, stopped=stopped_by(e))
        if isinstance(e, KeyboardInterrupt):
            raise typer.Exit(130) from None
        raise
    n = int(res.processed.sum())
    console.print(f"replayed {n} {'frames' if rep.kind == 'stream' else 'configurations'} of {replay} "
                  f"({rep.method.label}, {res.flags.sum()} flagged)", highlight=False, soft_wrap=True)
    finish_view(session, keep_open=keep_open)
