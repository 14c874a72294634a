"""Who may talk to the viewer: the page opened from the printed URL, and nothing else (issue 24).

A server on ``127.0.0.1`` is reachable from every web page the user has open: a page on another
origin can open a websocket to it (browsers do not apply the same-origin policy to websockets) and
receive the Gaussian model and the input frames, and a page whose DNS name is rebound to
``127.0.0.1`` can even read plain HTTP responses. So every request to the viewer, the page and the
websocket upgrade alike, must pass three checks, as Jupyter's do:

- **Token.** Each start draws a random token (``secrets.token_urlsafe``); the printed URL carries it
  as ``?token=…``. The page's response sets it as an ``HttpOnly``, ``SameSite=Strict`` cookie,
  because viser's client builds its websocket URL from the page's address *without* the query
  string; the browser sends that cookie with the page's websocket. A client that is not a browser
  may pass ``?token=…`` on the websocket URL itself.
- **Host.** The ``Host`` header must name this server's port and either an IP address, ``localhost``
  or the ``--host`` given: a DNS-rebinding page sends its own domain name here.
- **Origin.** When a browser sends ``Origin`` (always on a websocket), it must be the page's own
  origin, ``http://`` + the ``Host`` header.

Anything else gets ``403 Forbidden`` and a one-line text body, before viser sees the request.
"""

from __future__ import annotations

import http
import http.cookies
import ipaddress
import logging
import secrets
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any
from urllib.parse import parse_qs, urlsplit

if TYPE_CHECKING:
    import viser
    from websockets.asyncio.server import ServerConnection
    from websockets.datastructures import Headers
    from websockets.http11 import Request, Response

    ProcessRequest = Callable[[ServerConnection, Request], Response | None]

log = logging.getLogger(__name__)

TOKEN_PARAMETER = "token"

# Held while a viser server is being constructed, the only time `websockets`' `serve` is replaced.
_SERVE_PATCH_LOCK = threading.Lock()


@dataclass(frozen=True)
class AccessGuard:
    """The checks of one viewer session.

    Args:
        host: the ``--host`` the server listens on (a name given there is an accepted ``Host``).
        token: the session's secret; drawn at random unless given.
    """

    host: str
    token: str = field(default_factory=lambda: secrets.token_urlsafe(32))

    def cookie_name(self, port: int) -> str:
        """One cookie per port: cookies ignore ports, and two viewers may run side by side."""
        return f"arthrosplat-viewer-{port}"

    def refusal(self, path: str, headers: Headers, port: int) -> str | None:
        """Why a request for ``path`` (with its query) reaching local ``port`` is refused, or None."""
        hosts = headers.get_all("Host")
        if len(hosts) != 1 or not self._host_allowed(hosts[0], port):
            return "the Host header does not name this viewer (a page of another site?)"
        origins = headers.get_all("Origin")
        if origins and (len(origins) > 1 or origins[0].lower() != f"http://{hosts[0]}".lower()):
            return "requests from other web pages are refused"
        if not self._token_given(path, headers, port):
            return "the token is missing or wrong"
        return None

    def token_in_query(self, path: str) -> bool:
        """Whether ``path`` carries the right ``?token=``."""
        given = parse_qs(urlsplit(path).query).get(TOKEN_PARAMETER, [])
        return any(self._matches(value) for value in given)

    def _token_given(self, path: str, headers: Headers, port: int) -> bool:
        if self.token_in_query(path):
            return True
        for line in headers.get_all("Cookie"):
            cookies: http.cookies.SimpleCookie = http.cookies.SimpleCookie()
            try:
                cookies.load(line)
            except http.cookies.CookieError:
                continue  # a malformed cookie line carries no token
            morsel = cookies.get(self.cookie_name(port))
            if morsel is not None and self._matches(morsel.value):
                return True
        return False

    def _matches(self, candidate: str) -> bool:
        # Bytes: compare_digest refuses non-ASCII str, and a query may hold anything.
        return secrets.compare_digest(candidate.encode(), self.token.encode())

    def _host_allowed(self, host_header: str, port: int) -> bool:
        try:
            parts = urlsplit(f"//{host_header}")
            header_port = parts.port or 80  # no port in Host means HTTP's default
        except ValueError:  # a port that is not a number
            return False
        name = parts.hostname
        if header_port != port or not name:
            return False
        if name in ("localhost", self.host.lower()):
            return True
        try:
            # An address, unlike a name, cannot be rebound: the browser reached it directly.
            ipaddress.ip_address(name)
        except ValueError:
            return False
        return True

    def cookie_header(self, port: int) -> str:
        """``Set-Cookie`` value handing the token to the page's websocket (see the module docstring)."""
        return f"{self.cookie_name(port)}={self.token}; Path=/; HttpOnly; SameSite=Strict"

    def wrap(self, inner: ProcessRequest | None) -> ProcessRequest:
        """A websockets ``process_request`` that refuses what the checks refuse, else defers to ``inner``."""

        def process_request(connection: ServerConnection, request: Request) -> Response | None:
            port = int(connection.local_address[1])
            reason = self.refusal(request.path, request.headers, port)
            if reason is not None:
                # The path without its query: never log a token, right or wrong.
                log.warning("viewer: refused %s: %s", urlsplit(request.path).path, reason)
                text = f"arthrosplat viewer: {reason}; open the URL that `arthrosplat view` printed\n"
                return connection.respond(http.HTTPStatus.FORBIDDEN, text)
            response = inner(connection, request) if inner is not None else None
            if response is not None and self.token_in_query(request.path):
                response.headers["Set-Cookie"] = self.cookie_header(port)
            return response

        return process_request


def start_guarded_server(host: str, port: int, guard: AccessGuard) -> viser.ViserServer:
    """A running ``viser.ViserServer`` on ``host:port`` whose every request passes ``guard``.

    Viser 1.1.1 has no hook for its handshake: its server thread calls
    ``websockets.asyncio.server.serve(..., process_request=<its file server>)`` and keeps the result
    to itself. So, in this one place, ``serve`` is replaced while the server is constructed (viser's
    constructor returns only once ``serve`` has been entered) by one that wraps viser's
    ``process_request`` in ``guard``; a lock keeps two constructions apart. Should a viser release
    stop calling ``serve`` this way, the guard is never installed: the server is stopped and an
    error raised rather than serving the model unguarded (``tests/test_viewer_access.py``).

    Viser's banner is swallowed: it names the URL without the token, which is refused.
    """
    import contextlib
    import io
    from unittest import mock

    import viser
    import websockets.asyncio.server

    from arthrosplat.errors import ArthrosplatError

    original_serve = websockets.asyncio.server.serve
    wrapped: list[bool] = []

    def guarded_serve(
        *args: Any, process_request: ProcessRequest | None = None, **kwargs: Any
    ) -> websockets.asyncio.server.serve:
        wrapped.append(True)
        return original_serve(*args, process_request=guard.wrap(process_request), **kwargs)

    with (
        _SERVE_PATCH_LOCK,
        mock.patch.object(websockets.asyncio.server, "serve", guarded_serve),
        contextlib.redirect_stdout(io.StringIO()),
    ):
        server = viser.ViserServer(host=host, port=port, verbose=False)
    if not wrapped:
        server.stop()
        raise ArthrosplatError(
            f"viser {viser.__version__} no longer starts its server through websockets' serve(); the "
            f"viewer cannot check who connects and will not serve the model unguarded; install viser 1.1.1"
        )
    return server
