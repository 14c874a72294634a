"""The viewer's listen address, checked before anything slow is loaded (issue 17, case 6)."""

from __future__ import annotations


def check_listen_address(host: str, port: int) -> int:
    """Bind ``host:port`` once, as the server will, and release it; return the port bound.

    Fails fast, before the model loads, where viser would hang or silently move on: a port outside
    0..65535, a host that is not an address of this machine, a port in use. Nothing is sent
    anywhere: binding a local socket is all it does. ``port`` 0 returns the free port the system
    chose (the server itself is then asked for 0 again, so no other process can take it between).

    Raises:
        ArthrosplatError: naming the host or port and what to do.
    """
    import errno
    import socket

    from arthrosplat.errors import ArthrosplatError

    if not 0 <= port <= 65535:
        raise ArthrosplatError(f"--port {port} is not a TCP port; use 1..65535, or 0 for a free one")
    try:
        family, kind, proto, _, address = socket.getaddrinfo(
            host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE
        )[0]
    except socket.gaierror as exc:
        raise ArthrosplatError(
            f"--host {host!r} is not a usable address ({exc.strerror}); "
            f"use 127.0.0.1 (this machine only) or an address of this machine"
        ) from None
    with socket.socket(family, kind, proto) as sock:
        # As asyncio's server does: a port whose old connections linger in TIME_WAIT is free.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(address)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise ArthrosplatError(
                    f"port {port} on {host} is in use (another viewer?); choose another "
                    f"with --port, or --port 0 for a free one"
                ) from None
            if exc.errno == errno.EADDRNOTAVAIL:
                raise ArthrosplatError(
                    f"--host {host} is not an address of this machine; use 127.0.0.1 "
                    f"(this machine only) or one of its interfaces' addresses"
                ) from None
            raise ArthrosplatError(
                f"cannot listen on {host}:{port}: {exc.strerror}"
                f"{' (ports below 1024 need root)' if exc.errno == errno.EACCES else ''}; "
                f"choose another --port or --host"
            ) from None
        return int(sock.getsockname()[1])
