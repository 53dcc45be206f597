"""`nova-uad doctor`: the robot checks speak the protocol; the other checks name what is missing."""

import dataclasses
import socket
import subprocess
import sys
import threading
import time

from app.commands.doctor import check_dashboard, check_feedback
from app.config import CONFIG_DIR, load_config
from drivers.dobot.dashboard import DashboardClient
from drivers.mock.controller import MockController
from tests.cli import run_cli


def run_doctor(config, *args):
    """The doctor's logic in-process (the README's `doctor --mock` line runs as printed in test_readme_commands)."""
    return run_cli("doctor", "--config", CONFIG_DIR / config, *args)


def accept_anything():
    """A port that accepts every connection and never says a word (as some networks do)."""
    server = socket.create_server(("127.0.0.1", 0))
    server.settimeout(0.2)
    stop = threading.Event()
    held = []

    def accept():
        while not stop.is_set():
            try:
                held.append(server.accept()[0])
            except OSError:
                pass

    threading.Thread(target=accept, daemon=True).start()

    def close():
        stop.set()
        for conn in held:
            conn.close()
        server.close()

    return server.getsockname()[1], close


def test_a_port_that_accepts_any_connection_is_not_a_robot():
    port, close = accept_anything()
    try:
        proc = run_doctor("sim.yaml", "--set", f"robot.dashboard_port={port}", "--set", f"robot.feedback_port={port}",
                          "--timeout-s", "0.5")  # fmt: skip
    finally:
        close()
    assert proc.returncode == 1, proc.stdout
    assert f"FAIL  robot dashboard: 127.0.0.1:{port} accepted the connection but did not answer RobotMode()" in (
        proc.stdout
    )
    assert f"FAIL  robot feedback: 127.0.0.1:{port} connected but sent no valid 1440-byte packet" in proc.stdout
    assert "Traceback" not in proc.stderr


def test_doctor_mock_starts_the_simulator_and_reads_mode_errors_and_feedback(tiny_dir):
    proc = run_doctor("sim.yaml", "--mock", "--set", f"policy.checkpoint_dir={tiny_dir}",
                      "--set", f"policy.tokenizer_dir={tiny_dir}/tokenizer")  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "answers RobotMode() -> 4 DISABLED" in proc.stdout
    assert "PASS  robot error state: mode DISABLED, no alarms" in proc.stdout
    assert "valid packet, robot type 101 (Nova 2)" in proc.stdout
    for name in ("checkpoint", "tokenizer", "CAN interface", "camera front", "camera wrist", "disk", "calibration"):
        assert f"PASS  {name}: " in proc.stdout
    assert "delivers 224x224 as configured" in proc.stdout


def test_real_config_names_every_missing_piece_and_the_closed_robot_quickly(closed_port):
    start = time.monotonic()
    proc = run_doctor("real.yaml", "--set", "robot.address=127.0.0.1", "--set", f"robot.dashboard_port={closed_port}",
                      "--set", f"robot.feedback_port={closed_port}", "--timeout-s", "0.5")  # fmt: skip
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    out = proc.stdout
    assert "FAIL  checkpoint: /opt/nova-uad/checkpoints/pi05-nova2: no such directory (policy.checkpoint_dir)" in out
    assert "FAIL  tokenizer: /opt/nova-uad/tokenizers/paligemma" in out
    assert "FAIL  CAN interface: python-can socketcan channel can0 does not open" in out
    assert "FAIL  camera front: /dev/v4l/by-id/usb-Intel_R__RealSense_TM__Depth_Camera_455_SERIAL" in out
    assert f"FAIL  robot dashboard: dashboard 127.0.0.1:{closed_port}: cannot connect" in out
    assert "nova-uad doctor --mock" in out  # the loopback hint
    assert "FAIL  calibration: safety.require_calibration: robot.tool_offset" in out
    assert time.monotonic() - start < 60  # no check waits for an OS-level timeout


def checks_once_free(robot, timeout_s: float = 5.0):
    """check_dashboard once the mock has noticed that the previous client (the other one, or the last check)
    left: until then it turns a new client away, as the real controller does."""
    deadline = time.monotonic() + timeout_s
    checks = check_dashboard(robot, 0.5)
    while len(checks) == 1 and "one client at a time" in checks[0].detail and time.monotonic() < deadline:
        time.sleep(0.05)
        checks = check_dashboard(robot, 0.5)
    return checks


def test_a_dashboard_held_by_another_client_is_said_plainly():
    cfg = load_config(CONFIG_DIR / "sim.yaml")
    with MockController() as mock:
        robot = dataclasses.replace(cfg.robot, dashboard_port=mock.dashboard_port, feedback_port=mock.feedback_port)
        other = DashboardClient("127.0.0.1", mock.dashboard_port)
        other.connect()
        other.request("RobotMode()")  # the other client is in
        try:
            (taken,) = check_dashboard(robot, 0.5)
        finally:
            other.close()
        assert not taken.ok and "one client at a time" in taken.detail
        ok, errors = checks_once_free(robot)
        assert ok.ok and errors.ok
        mock.enter_error(22)
        _, errors = checks_once_free(robot)
        assert not errors.ok and "22" in errors.detail
        mock.press_estop(True)
        feedback = check_feedback(robot, 0.5)
        assert feedback.ok and "E-stop ACTIVE" in feedback.detail


def test_top_level_help_says_when_to_use_doctor_mock():
    proc = subprocess.run([sys.executable, "-m", "app.cli", "--help"], capture_output=True, text=True, timeout=60)
    assert "doctor --mock" in proc.stdout and "bringup" in proc.stdout
