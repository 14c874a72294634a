"""Issue 17 case 6: the viewer's start-up failures exit 2 at once with one line, never hang.

A port outside 0..65535, a host that is not an address of this machine (binding only: nothing is
sent anywhere) and a port in use are refused before the model loads; ``--port 0`` picks a free
port and the URL names it. Issue 24: SIGTERM and Ctrl-C stop a running viewer quietly, exit 0.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
import urllib.request

import pytest

from arthrosplat.cli import main

# Outside every network this machine could be on (a TEST-NET-like private address nobody uses
# locally); only a bind is tried, which fails with EADDRNOTAVAIL without any traffic.
FOREIGN_HOST = "10.255.255.1"


def _not_local(address: str) -> bool:
    with socket.socket() as sock:
        try:
            sock.bind((address, 0))
        except OSError:
            return True
    return False


def _view(tmp_path, capsys, *flags: str) -> tuple[int, str, float]:
    started = time.monotonic()
    rc = main(["view", str(tmp_path), *flags])
    return rc, capsys.readouterr().err, time.monotonic() - started


def test_port_out_of_range_exits_2_at_once(tmp_path, capsys):
    rc, err, seconds = _view(tmp_path, capsys, "--port", "99999")
    assert rc == 2 and seconds < 1.0
    assert err.count("\n") == 1 and "--port 99999" in err and "0 for a free one" in err


@pytest.mark.skipif(not _not_local(FOREIGN_HOST), reason=f"{FOREIGN_HOST} is an address of this machine")
def test_host_not_on_this_machine_exits_2_at_once(tmp_path, capsys):
    rc, err, seconds = _view(tmp_path, capsys, "--host", FOREIGN_HOST, "--port", "0")
    assert rc == 2 and seconds < 1.0
    assert err.count("\n") == 1 and f"--host {FOREIGN_HOST} is not an address of this machine" in err


def test_unresolvable_host_exits_2(tmp_path, capsys):
    rc, err, _ = _view(tmp_path, capsys, "--host", "no such host.invalid")
    assert rc == 2 and err.count("\n") == 1 and "--host 'no such host.invalid'" in err


def test_busy_port_is_an_error_not_a_silent_move(tmp_path, capsys):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        rc, err, seconds = _view(tmp_path, capsys, "--port", str(port))
    assert rc == 2 and seconds < 1.0
    assert err.count("\n") == 1 and f"port {port} on 127.0.0.1 is in use" in err


def test_cli_refuses_without_hanging_in_a_fresh_process(tmp_path):
    """The whole command, interpreter start included: one line on stderr, exit 2, no thread traceback."""
    result = subprocess.run([sys.executable, "-m", "arthrosplat", "view", str(tmp_path), "--port", "99999"],
                            check=False, capture_output=True, text=True, timeout=60)
    assert result.returncode == 2
    assert result.stderr.count("\n") == 1 and "Traceback" not in result.stderr


def test_port_zero_picks_a_free_port_and_serves_it(tmp_path):
    from arthrosplat.viewer.app import ViewerApp

    from helpers.ar_runs import ligament_scene, make_run, scene_poses

    model, _ = ligament_scene()
    app = ViewerApp(make_run(tmp_path / "run", model, scene_poses()), host="127.0.0.1", port=0)
    try:
        port = app.server.get_port()
        assert 0 < port <= 65535 and app.url == f"http://127.0.0.1:{port}/?token={app.access.token}"
        with urllib.request.urlopen(app.url, timeout=30) as response:
            assert response.status == 200
    finally:
        app.stop()


@pytest.mark.parametrize("stop_signal", [signal.SIGTERM, signal.SIGINT], ids=["SIGTERM", "SIGINT"])
def test_a_signal_stops_the_viewer_quietly_with_status_0(tmp_path, stop_signal):
    """SIGTERM used to kill `view` with glog's native stack dump (pycolmap's failure handler), Ctrl-C
    with exit 130 and a "rerun to resume" line. Now either stops the server cleanly: exit 0 within
    seconds, nothing on stderr after the signal, at most viser's one "Server stopped" line."""
    from helpers.ar_runs import ligament_scene, make_run, scene_poses

    model, _ = ligament_scene()
    paths = make_run(tmp_path / "run", model, scene_poses())
    stderr_path = tmp_path / "stderr.txt"
    with open(stderr_path, "w") as stderr:
        process = subprocess.Popen([sys.executable, "-m", "arthrosplat", "view", str(paths.root), "--port", "0"],
                                   stdout=subprocess.PIPE, stderr=stderr, text=True)
    try:
        url = None
        while url is None:
            line = process.stdout.readline()
            assert line or process.poll() is None, "view exited before printing its URL"
            url = line.split()[2] if line.startswith("arthrosplat viewer: ") else None
        with urllib.request.urlopen(url, timeout=30) as response:  # a client has been served
            assert response.status == 200
        before_signal = stderr_path.stat().st_size  # the start-up log lines
        started = time.monotonic()
        process.send_signal(stop_signal)
        stdout_after, _ = process.communicate(timeout=60)
        seconds = time.monotonic() - started
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()
    stderr_after = stderr_path.read_bytes()[before_signal:].decode()
    for marker in ("Traceback", "Fatal Python error", "Current thread", "stack trace", "Aborted at"):
        assert marker not in stderr_after, stderr_after
    assert process.returncode == 0, (process.returncode, stderr_after)
    assert stderr_after == "" and len(stdout_after.splitlines()) <= 1, (stderr_after, stdout_after)
    assert seconds < 15.0
