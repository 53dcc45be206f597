import socket
import subprocess
import sys
import threading
import time

from app.config import CONFIG_DIR


def run_doctor(*args):
    return subprocess.run(
        [sys.executable, "-m", "app.cli", "doctor", "--config", str(CONFIG_DIR / "sim.yaml"), *args],
        capture_output=True,
        text=True,
        timeout=60,
    )


def test_doctor_reports_closed_robot_port_quickly_and_fails(closed_port):
    start = time.monotonic()
    proc = run_doctor(
        "--set",
        "robot.address=127.0.0.1",
        "--set",
        f"robot.dashboard_port={closed_port}",
        "--set",
        f"robot.feedback_port={closed_port}",
        "--timeout-s",
        "0.5",
    )
    elapsed = time.monotonic() - start
    assert proc.returncode == 1
    assert f"FAIL  robot dashboard: 127.0.0.1:{closed_port}" in proc.stdout
    assert "PASS  python" in proc.stdout
    assert "Traceback" not in proc.stderr
    assert elapsed < 30  # generous: the point is that no check waits for an OS-level timeout


def test_doctor_passes_robot_checks_when_ports_answer():
    servers = [socket.create_server(("127.0.0.1", 0)) for _ in range(2)]
    stop = threading.Event()

    def accept(srv):
        srv.settimeout(0.2)
        while not stop.is_set():
            try:
                conn, _ = srv.accept()
                conn.close()
            except OSError:
                pass

    threads = [threading.Thread(target=accept, args=(s,), daemon=True) for s in servers]
    for t in threads:
        t.start()
    try:
        d, f = (s.getsockname()[1] for s in servers)
        proc = run_doctor("--set", f"robot.dashboard_port={d}", "--set", f"robot.feedback_port={f}")
    finally:
        stop.set()
        for s in servers:
            s.close()
    assert f"PASS  robot dashboard: 127.0.0.1:{d} answers" in proc.stdout
    assert f"PASS  robot feedback: 127.0.0.1:{f} answers" in proc.stdout
