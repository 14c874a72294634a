"""Issue 24: only the page opened from the printed URL may talk to the viewer.

A web page on another origin, a request without the session's token and a DNS-rebinding page (a
foreign ``Host``) are refused with 403 before viser sees them: the websocket handshake fails and
not one byte of the model is sent. The printed URL's page and its websocket (token in a cookie,
as the browser sends it) work; the browser itself is tested in ``tests/test_viewer.py``.
"""

from __future__ import annotations

import urllib.error
import urllib.request

import pytest

pytest.importorskip("viser", reason="the viewer needs the optional package viser: pip install 'arthrosplat[viewer]'")

from websockets.datastructures import Headers

from helpers.ar_runs import ligament_scene, make_run, scene_poses

PORT = 8080


@pytest.fixture(scope="module")
def viewer(tmp_path_factory):
    from arthrosplat.viewer.app import ViewerApp

    model, _ = ligament_scene()
    app = ViewerApp(make_run(tmp_path_factory.mktemp("access_run"), model, scene_poses()), port=0)
    # In the free 3D view the scene's backlog holds the model's splats (the scope's view sends its
    # frame only once a browser reports its camera), so a connection that is let in gets the model.
    app.free_view.value = True
    yield app
    app.stop()


def _websocket(viewer, query: str = "", **options) -> tuple[int | None, bytes]:
    """Open viser's websocket as its client does; ``(403, body)`` when refused, ``(None, first message)`` if not."""
    import viser
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    url = f"ws://127.0.0.1:{viewer.server.get_port()}/{query}"
    protocols = [f"viser-v{viser.__version__}"]
    try:
        with connect(url, subprotocols=protocols, max_size=None, open_timeout=30, **options) as ws:
            message = ws.recv(timeout=30)
    except InvalidStatus as refused:
        return refused.response.status_code, refused.response.body or b""
    return None, message if isinstance(message, bytes) else message.encode()


def _origin(viewer) -> str:
    return f"http://127.0.0.1:{viewer.server.get_port()}"


def test_the_token_and_the_pages_own_origin_get_the_model(viewer):
    status, message = _websocket(viewer, f"?token={viewer.access.token}", origin=_origin(viewer))
    # The first message is the scene's backlog, the splats' arrays included (far beyond a refusal's text).
    assert status is None and len(message) > 10 * len(viewer.session.model)


@pytest.mark.parametrize(
    "case",
    ["foreign origin", "no token", "wrong token", "rebinding host", "null origin", "token of another port"],
)
def test_refused_websockets_get_403_and_no_model_bytes(viewer, case):
    port = viewer.server.get_port()
    token = f"?token={viewer.access.token}"
    query, options = {
        "foreign origin": (token, {"origin": "http://evil.example"}),
        "no token": ("", {"origin": _origin(viewer)}),
        "wrong token": (f"?token={viewer.access.token[:-1]}x", {"origin": _origin(viewer)}),
        # DNS rebinding: evil.example now resolves to 127.0.0.1, so the page is "same origin" with itself.
        "rebinding host": (
            token,
            {"origin": f"http://evil.example:{port}", "additional_headers": {"Host": f"evil.example:{port}"}},
        ),
        "null origin": (token, {"origin": "null"}),
        "token of another port": ("", {"additional_headers": {"Cookie": f"arthrosplat-viewer-{port + 1}={token[7:]}"}}),
    }[case]
    status, body = _websocket(viewer, query, **options)
    assert status == 403
    assert body.startswith(b"arthrosplat viewer: ") and len(body) < 200


def test_the_pages_cookie_opens_its_websocket(viewer):
    """What the browser does: the page at the printed URL sets the cookie, the websocket (whose URL
    viser's client builds without the query) sends it back."""
    with urllib.request.urlopen(viewer.url, timeout=30) as response:
        assert response.status == 200 and b"<html" in response.read(2000).lower()
        cookie = response.headers["Set-Cookie"].split(";")[0]
    assert "HttpOnly" in response.headers["Set-Cookie"] and "SameSite=Strict" in response.headers["Set-Cookie"]
    status, message = _websocket(viewer, origin=_origin(viewer), additional_headers={"Cookie": cookie})
    assert status is None and len(message) > 10 * len(viewer.session.model)


@pytest.mark.parametrize("case", ["no token", "wrong token", "rebinding host"])
def test_the_page_itself_needs_the_token_and_our_host(viewer, case):
    port = viewer.server.get_port()
    url, headers = {
        "no token": (f"http://127.0.0.1:{port}/", {}),
        "wrong token": (f"http://127.0.0.1:{port}/?token=guess", {}),
        "rebinding host": (viewer.url, {"Host": f"evil.example:{port}"}),
    }[case]
    with pytest.raises(urllib.error.HTTPError) as refused:
        urllib.request.urlopen(urllib.request.Request(url, headers=headers), timeout=30)
    assert refused.value.code == 403 and "Set-Cookie" not in refused.value.headers


def test_two_starts_draw_different_tokens():
    from arthrosplat.viewer.access import AccessGuard

    assert AccessGuard("127.0.0.1").token != AccessGuard("127.0.0.1").token
    assert len(AccessGuard("127.0.0.1").token) >= 40


@pytest.mark.parametrize(
    ("host_header", "allowed"),
    [
        (f"127.0.0.1:{PORT}", True),
        (f"localhost:{PORT}", True),
        (f"LOCALHOST:{PORT}", True),
        (f"[::1]:{PORT}", True),
        (f"my-box.lan:{PORT}", True),  # the name given as --host
        (f"127.0.0.1:{PORT + 1}", False),
        (f"attacker.example:{PORT}", False),
        (f"localhost.attacker.example:{PORT}", False),
        ("127.0.0.1:port", False),
        ("", False),
    ],
)
def test_host_header_names_this_server_or_an_address(host_header, allowed):
    from arthrosplat.viewer.access import AccessGuard

    guard = AccessGuard("my-box.lan")
    headers = Headers({"Host": host_header})
    refusal = guard.refusal(f"/?token={guard.token}", headers, PORT)
    assert (refusal is None) is allowed, refusal


def test_origin_must_be_the_pages_own_and_only_one():
    from arthrosplat.viewer.access import AccessGuard

    guard = AccessGuard("127.0.0.1")
    path = f"/?token={guard.token}"
    host = f"127.0.0.1:{PORT}"
    assert guard.refusal(path, Headers({"Host": host, "Origin": f"http://{host}"}), PORT) is None
    assert guard.refusal(path, Headers({"Host": host}), PORT) is None  # not a browser: no Origin
    for origin in (f"http://localhost:{PORT}", f"https://{host}", "http://127.0.0.1", "null"):
        assert guard.refusal(path, Headers({"Host": host, "Origin": origin}), PORT), origin
    twice = Headers([("Host", host), ("Origin", f"http://{host}"), ("Origin", "http://evil.example")])
    assert guard.refusal(path, twice, PORT)


def test_a_malformed_cookie_or_a_non_ascii_token_is_a_refusal_not_a_crash():
    from arthrosplat.viewer.access import AccessGuard

    guard = AccessGuard("127.0.0.1")
    host = {"Host": f"127.0.0.1:{PORT}"}
    assert guard.refusal("/?token=%C3%A9t%C3%A9", Headers(host), PORT)
    assert guard.refusal("/", Headers({**host, "Cookie": 'a="unterminated; b'}), PORT)
    among_others = f"x=1; {guard.cookie_name(PORT)}={guard.token}"
    assert guard.refusal("/", Headers({**host, "Cookie": among_others}), PORT) is None


def test_a_viser_that_does_not_start_through_serve_is_refused_not_served_unguarded(monkeypatch):
    """Fails loudly if viser changes how it starts its server: the guard would not be installed."""
    import viser

    from arthrosplat.errors import ArthrosplatError
    from arthrosplat.viewer.access import AccessGuard, start_guarded_server

    stopped = []

    class ServerThatBindsOtherwise:
        def __init__(self, **_options) -> None:
            pass

        def stop(self) -> None:
            stopped.append(True)

    monkeypatch.setattr(viser, "ViserServer", ServerThatBindsOtherwise)
    with pytest.raises(ArthrosplatError, match="will not serve the model unguarded"):
        start_guarded_server("127.0.0.1", 0, AccessGuard("127.0.0.1"))
    assert stopped == [True]
