import re
import signal
import subprocess
import sys

from app.config import CONFIG_DIR
from tests.cli import run_cli


def test_standalone_mock_serves_doctor_and_stops_on_ctrl_c():
    mock = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "mock", "--dashboard-port", "0", "--feedback-port", "0"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        line = mock.stdout.readline()
        m = re.search(r"dashboard 127\.0\.0\.1:(\d+) feedback 127\.0\.0\.1:(\d+)", line)
        assert m, line
        dash, fb = m.groups()
        # the doctor in-process: the standalone mock is the executable under test here
        doctor = run_cli("doctor", "--config", CONFIG_DIR / "sim.yaml", "--set", f"robot.dashboard_port={dash}",
                         "--set", f"robot.feedback_port={fb}")  # fmt: skip
        assert f"PASS  robot dashboard: 127.0.0.1:{dash} answers RobotMode()" in doctor.stdout
        assert f"PASS  robot feedback: 127.0.0.1:{fb}: valid packet, robot type 101" in doctor.stdout
    finally:
        mock.send_signal(signal.SIGINT)
        out, _ = mock.communicate(timeout=10)
    assert mock.returncode == 0 and "mock stopped" in out


def test_mock_on_a_taken_port_says_so_in_one_line():
    import socket

    with socket.create_server(("127.0.0.1", 0)) as taken:
        port = taken.getsockname()[1]
        proc = subprocess.run(
            [sys.executable, "-m", "app.cli", "mock", "--dashboard-port", str(port), "--feedback-port", "0"],
            capture_output=True,
            text=True,
            timeout=30,
        )
    assert proc.returncode == 2 and proc.stderr.startswith("error: cannot serve") and "Traceback" not in proc.stderr
