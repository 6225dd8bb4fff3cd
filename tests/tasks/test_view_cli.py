"""``aiflow view`` end to end: the command checks its config, serves its page and ends cleanly on Ctrl-C."""

import os
import signal
import socket
import subprocess
import sys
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


def test_aiflow_view_serves_its_page_until_interrupted(tmp_path, takes_ctrl_c):
    port = _free_port()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    command = [sys.executable, "-c", "import sys; from tasks.cli import main; sys.exit(main())", "view", "omni-push",
               "--port", str(port), "--paused", "num_samples=16", "horizon=4"]  # fmt: skip
    process = subprocess.Popen(command, cwd=tmp_path, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                               preexec_fn=takes_ctrl_c,
                               text=True)  # fmt: skip
    try:
        deadline, page = time.monotonic() + 120, None
        while time.monotonic() < deadline and page is None:
            assert process.poll() is None, process.stdout.read()
            try:
                page = urllib.request.urlopen(f"http://127.0.0.1:{port}", timeout=2).read().decode()
            except OSError:
                time.sleep(0.5)
        assert page is not None and "<html" in page.lower()
    finally:
        process.send_signal(signal.SIGINT)
        output, _ = process.communicate(timeout=30)
    assert process.returncode == 0, output
    assert f"open http://127.0.0.1:{port}" in output
