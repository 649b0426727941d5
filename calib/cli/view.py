"""``calib view``: the bench seen live in a browser — a replay here; ``calib track --view`` and
``calib collect --view`` share its options (:data:`ViewPort`, :data:`ViewHost`,
:func:`view_request`); the view itself is :mod:`calib.view`'s (``start_view``, ``finish_view``)."""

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


def say(line: str) -> None:
    """A line of the view (its address, what the pages got) on the terminal."""
    console.print(line, highlight=False, soft_wrap=True)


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
    from calib.view.session import finish_view, open_replay, run_replay, start_view, stopped_by

    if replay is None:
        raise UserError("give --replay FILE (a stream or a collected run); calib track --view and calib collect "
                        "--view show a live run")
    from calib.view import bind_rule

    bind_rule(host, port, host_option="--host")  # refused before the file is read
    rep = open_replay(replay)
    for note in rep.notes:
        console.print(f"note: {note}", highlight=False, soft_wrap=True)
    session = start_view(rep.setup(), host=host, port=port, host_option="--host", port_option="--port", say=say)
    try:
        with _track_display(len(rep.t), rep.method.label) as show:
            res = run_replay(rep, session, speed=speed, progress=show)
    except BaseException as e:
        finish_view(session, stopped=stopped_by(e), say=say)
        if isinstance(e, KeyboardInterrupt):
            raise typer.Exit(130) from None
        raise
    n = int(res.processed.sum())
    console.print(f"replayed {n} {'frames' if rep.kind == 'stream' else 'configurations'} of {replay} "
                  f"({rep.method.label}, {res.flags.sum()} flagged)", highlight=False, soft_wrap=True)
    finish_view(session, keep_open=keep_open, say=say)
