"""``arthrosplat view RUN``: the browser viewer."""

from __future__ import annotations

import argparse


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
            "so no other page can read the model. A script may connect to ws://HOST:PORT/?token=..."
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
    view.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import time

    from arthrosplat.run import RunPaths
    from arthrosplat.viewer.address import check_listen_address

    check_listen_address(args.host, args.port)  # before the slow imports and the model load
    from arthrosplat.viewer.app import ViewerApp

    app = ViewerApp(RunPaths(args.run), host=args.host, port=args.port, device=args.device)
    print(f"arthrosplat viewer: {app.url}  (Ctrl-C to stop)", flush=True)
    try:
        while True:
            time.sleep(1.0)
    finally:
        app.stop()
