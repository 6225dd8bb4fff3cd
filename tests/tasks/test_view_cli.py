"""``aiflow view`` end to end: the command checks its config, serves its page and ends cleanly on Ctrl-C."""

import os
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path

import pytest

pytest.importorskip("viser", reason="needs the view extra: pip install 'aiflow[view]'")

ROOT = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _read_lines(stream, lines: list[str], ready: threading.Event, marker: str) -> None:
    for line in stream:
        lines.append(line)
        if marker in line:
            ready.set()


def test_aiflow_view_serves_its_page_until_interrupted(tmp_path, takes_ctrl_c):
    port = _free_port()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    command = [sys.executable, "-c", "import sys; from tasks.cli import main; sys.exit(main())", "view", "omni-push",
               "--port", str(port), "--paused", "num_samples=16", "horizon=4"]  # fmt: skip
    process = subprocess.Popen(command, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               preexec_fn=takes_ctrl_c,
                               text=True)  # fmt: skip
    # viser serves its page as soon as its server starts, before the scene is built: the "open" line, printed once
    # the view is complete, says when the command is ready (the interrupt then lands in the control loop)
    lines, ready = [], threading.Event()
    reader = threading.Thread(target=_read_lines, args=(process.stdout, lines, ready, "open http://"), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not ready.wait(0.5):
            assert process.poll() is None, "".join(lines)
        assert ready.is_set(), "".join(lines)
        page = urllib.request.urlopen(f"http://127.0.0.1:{port}", timeout=10).read().decode()
        assert "<html" in page.lower()
    finally:
        process.send_signal(signal.SIGINT)
        process.wait(timeout=30)
        reader.join(timeout=10)
    output = "".join(lines)
    assert process.returncode == 0, output
    assert f"open http://127.0.0.1:{port}" in output and "Traceback" not in output


def test_a_view_whose_page_fails_to_build_stops_its_server(tmp_path):
    """A Ctrl-C (or any error) while the scene is built reaches the caller, and the server it had started is stopped:
    its port can be bound again."""
    from tasks import omni_push
    from tasks._view import adapters
    from tasks._view.server import LiveView

    adapter = adapters.for_task(omni_push, omni_push.Config(trials=1, num_samples=16, horizon=4, cases="box_A"))

    def interrupted(_rollouts):
        raise KeyboardInterrupt

    adapter.snapshot = interrupted
    port = _free_port()
    with pytest.raises(KeyboardInterrupt):
        LiveView(adapter, port=port, save_path=tmp_path / "view.conf")
    deadline = time.monotonic() + 10
    while True:
        try:
            with socket.socket() as probe:
                probe.bind(("127.0.0.1", port))
            break
        except OSError:
            assert time.monotonic() < deadline, f"port {port} still held after the failed view"
            time.sleep(0.2)


def test_ctrl_c_before_the_page_is_ready_ends_the_command_cleanly(tmp_path, monkeypatch, capsys):
    from tasks import cli
    from tasks._view import server

    def interrupted(*_args, **_kwargs):
        raise KeyboardInterrupt

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(server, "LiveView", interrupted)
    assert cli.main(["view", "omni-push", "--port", str(_free_port()), "num_samples=16", "horizon=4"]) == 0
    assert "stopped before the page was ready" in capsys.readouterr().out
