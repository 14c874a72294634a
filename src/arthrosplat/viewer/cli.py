"""``arthrosplat view RUN``: the browser viewer."""

from __future__ import annotations

import argparse
import contextlib
import threading
from collections.abc import Iterator


def register(subparsers: argparse._SubParsersAction) -> None:
    view = subparsers.add_parser(
        "view",
        help="open a finished run in the browser viewer (viser) with the AR tools",
        description=(
            "Serve a viser web app showing the Gaussian model, the camera path and keyframe frustums, and a frame "
            "slider with the input frame and its AR overlay (labels, landmarks, measurements), side by side with or "
            "blended into the rendered view. Click two points to measure, drag a box or click to annotate, place "
            "landmarks, set the scale from a known length. Binds 127.0.0.1 unless --host says otherwise; "
            "prints the URL."
        ),
        epilog=(
            "Access: the printed URL ends in ?token=..., a secret drawn afresh at every start; open that URL "
            "(the page then keeps the token in a cookie for its websocket). Requests without the token, from "
            "another web page (a foreign Origin) or naming another host (DNS rebinding) are refused with 403, "
            "so no other page can read the model. A script may connect to ws://HOST:PORT/?token=... "
            "Stopping: Ctrl-C or SIGTERM stops the server cleanly and exits 0."
        ),
    )
    view.add_argument("run", metavar="RUN", help="run folder with a trained model (splat.ply) and trajectory")
    view.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1: this machine only)")
    view.add_argument(
        "--port",
        type=int,
        default=8080,
        help="port (default 8080); a port in use is an error, 0 picks a free one (printed)",
    )
    view.add_argument("--device", default="cpu", help="torch device for renders (default cpu)")
    view.add_argument(
        "--source",
        metavar="VIDEO",
        help="live mode: track VIDEO (a file, played at its rate, or device:N) in RUN and show it with the overlay",
    )
    view.add_argument("--camera", metavar="CAM", help="live mode: the source's camera (default: RUN's input camera)")
    view.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import logging

    from arthrosplat.run import RunPaths
    from arthrosplat.viewer.address import check_listen_address

    check_listen_address(args.host, args.port)  # before the slow imports and the model load
    if not args.debug:
        # websockets logs every start, stop and refused handshake at INFO; the guard names refusals itself.
        logging.getLogger("websockets").setLevel(logging.WARNING)
    with _stop_on_signals() as stop_requested:
        from arthrosplat.viewer.app import ViewerApp
        from arthrosplat.viewer.live import LiveViewer

        app: ViewerApp | LiveViewer
        if args.source is not None:
            app = LiveViewer(RunPaths(args.run), args.source, host=args.host, port=args.port, camera=args.camera)
        else:
            app = ViewerApp(RunPaths(args.run), host=args.host, port=args.port, device=args.device)
        try:
            if not stop_requested.is_set():
                print(f"arthrosplat viewer: {app.url}  (Ctrl-C to stop)", flush=True)
            stop_requested.wait()
        finally:
            app.stop()
    return 0  # a signal is the way to stop a server, not a failure


@contextlib.contextmanager
def _stop_on_signals() -> Iterator[threading.Event]:
    """An event that SIGINT (Ctrl-C) and SIGTERM set, so that ``run`` stops the server cleanly.

    The handler only sets the event: raising ``KeyboardInterrupt`` from it instead would land at
    any point of the model load, and one landing in ``exec``'d code (dataclasses, numpy and scipy
    build functions that way on import) makes CPython 3.11 kill itself with SIGINT at exit even
    when the exception was caught. So a signal during the load takes effect when the load is done;
    a second signal ends the process at once (the default action: no dump, no traceback).

    pycolmap's import installs glog's failure handler on SIGTERM, which prints a native stack dump
    and kills the process, and it silently replaces a Python handler set before it; so pycolmap (a
    core dependency the viewer imports anyway) is imported first. The previous handlers are back
    on exit.
    """
    import importlib
    import signal
    from types import FrameType

    importlib.import_module("pycolmap")
    stop_requested = threading.Event()
    stop_signals = (signal.SIGINT, signal.SIGTERM)
    previous = {number: signal.getsignal(number) for number in stop_signals}

    def request_stop(signum: int, frame: FrameType | None) -> None:
        for number in stop_signals:
            signal.signal(number, signal.SIG_DFL)
        stop_requested.set()

    for number in stop_signals:
        signal.signal(number, request_stop)
    try:
        yield stop_requested
    finally:
        for number, handler in previous.items():
            # None: a handler not set from Python (glog's, say), which cannot be put back; the default then.
            signal.signal(number, signal.SIG_DFL if handler is None else handler)
