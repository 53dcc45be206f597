"""`nova-uad bench faults`: every fault on the mock, in a fresh episode, while the arm moves fast.

Each row is one episode of its own process (``python -m app.runtime.fault_bench episode ...``)
against a mock controller the bench starts (a child process). The stand-in policy sweeps joint 1
back and forth at 80% of its velocity limit (or of the tool-speed limit, where that is stricter),
so braking is real. About 1.5 s in, the fault is
injected: by the mock (``MockController`` fault injection), inside the episode's process (a
camera, the gripper, the disk, the policy, the operator), or from outside (signals, killing the
main or the controller process). Then, per row:

- detected after: from the injection to the tick at which the controller process started its
  controlled stop (its own clock, the system's monotonic one);
- arm at rest after: from the injection to the first moment the mock's own joints stay below
  1 mrad/s (the mock's physics log, not the app's bookkeeping);
- braking distance: how far the mock's joints went after the injection (rad, and mm at the tool by
  the app's kinematics), beside the distance the configured limits allow from the speed the arm had
  (detection budget x speed + v^2 / 2a + v a / 2j + the arm's own lag x speed);
- Stop() delivered: the mock received Stop() after the injection (and no ServoJ after it);
- record kept, recording readable (`rerun rrd verify`; after SIGKILL, `rerun rrd stats`), exit code.

Targets: detection within 2 servo periods of the first evidence for faults seen in a packet, reply
or signal, within the configured timeout + 2 servo periods for faults defined by silence; at rest
within the allowed distance; Stop() whenever a link is up; every record kept but after SIGKILL of
the main process; every recording readable. The README's "What happens when something goes
wrong" table is generated from :data:`FAULTS` (``nova-uad bench faults --markdown``).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.config import CONFIG_DIR, Config, load_config

INJECT_AT_S = 1.5
EPISODE_S = 6.0
SWEEP_SPEED_FRACTION = 0.8
MOCK_LAG_S = 0.01  # the mock's tracking lag (MockSettings.tracking_lag_s): the arm's own share of braking
REST_SPEED_RAD_S = 1e-3
REST_HOLD_S = 0.05


@dataclass(frozen=True)
class FaultCase:
    name: str
    where: str  # mock | episode | signal | kill
    inject: tuple  # mock: (method, *args); episode: (what,); signal: (signal name, count); kill: (whom, signal)
    evidence: str  # packet (seen in a packet, reply or signal) | silence (defined by a timeout) | none (handled)
    operator_sees: str
    arm_does: str
    timeout_key: str | None = None  # the config key whose timeout a silence fault waits out
    link_up: bool = True  # a link to the controller is up afterwards, so Stop() must arrive
    record: bool = True  # the episode record is kept
    representation: str = "joint"  # joint: the sweep; ee: tool-space actions (IK faults)


BRAKE = "brakes within its limits while streaming, then Stop()"
HALTED = "the controller halts it itself; the app stops streaming and sends Stop()"
FAULTS: tuple[FaultCase, ...] = (
    FaultCase("stale feedback", "mock", ("stall_feedback", True), "silence", "stop: no valid feedback for ...", BRAKE,
              "safety.feedback_stale_s"),
    FaultCase("dropped feedback connection", "mock", ("drop_feedback",), "packet", "stop: feedback connection lost",
              BRAKE),
    FaultCase("corrupt packets", "mock", ("corrupt_packets", 200), "silence", "stop: no valid feedback for ...", BRAKE,
              "safety.feedback_stale_s"),
    FaultCase("truncated packets", "mock", ("truncate_packets", 200), "silence", "stop: no valid feedback for ...",
              BRAKE, "safety.feedback_stale_s"),
    FaultCase("wrong MessageSize", "mock", ("wrong_message_size", 200), "silence", "stop: no valid feedback for ...",
              BRAKE, "safety.feedback_stale_s"),
    FaultCase("robot error", "mock", ("enter_error", 22), "packet", "stop: robot error (mode ERROR)", HALTED),
    FaultCase("collision", "mock", ("enter_collision",), "packet", "stop: collision detected by the controller",
              HALTED),
    FaultCase("E-stop", "mock", ("press_estop", True), "packet", "stop: emergency stop active on the controller",
              HALTED),
    FaultCase("protective stop", "mock", ("set_protective_stop", True), "packet", "stop: protective stop", HALTED),
    FaultCase("drag button", "mock", ("set_button", "drag", True), "packet", "stop: robot mode BACKDRIVE", HALTED),
    FaultCase("enabled, not running", "mock", ("set_not_running", True), "packet", "stop: motion queue ... behind",
              BRAKE),
    FaultCase("queue full", "mock", ("set_queue_full", True), "packet", "stop: ServoJ refused (queue full)", BRAKE),
    FaultCase("queue lag", "mock", ("set_queue_lag", True), "packet", "stop: motion queue ... behind", BRAKE),
    FaultCase("tracking error", "mock", ("set_joints", "offset"), "packet", "stop: tracking error: joint ...", BRAKE),
    FaultCase("dropped dashboard", "mock", ("drop_dashboard",), "packet",
              "stop: connection lost; Stop() after one reconnect", "cannot be streamed to; Stop() after a reconnect"),
    FaultCase("controller reboot", "mock", ("reboot", 0.3), "packet", "stop: connection lost",
              "the controller drops every link and comes back disabled", link_up=False),
    FaultCase("reply delay 20 ms", "mock", ("delay_replies", 0.02), "packet", "stop: servo loop overran ... ticks",
              BRAKE),
    FaultCase("reply delay 200 ms", "mock", ("delay_replies", 0.2), "packet", "stop: no reply to ServoJ within ...",
              BRAKE, "robot.servoj_reply_timeout_s"),
    FaultCase("reply delay 2000 ms", "mock", ("delay_replies", 2.0), "packet", "stop: no reply to ServoJ within ...",
              BRAKE, "robot.servoj_reply_timeout_s"),
    FaultCase("unsolicited reply", "mock", ("send_unsolicited_reply", "0,{},GetErrorID();"), "none",
              "nothing: the stray line is skipped", "keeps moving"),
    FaultCase("duplicated reply", "mock", ("duplicate_replies", 1), "none", "nothing: the duplicate is skipped",
              "keeps moving"),
    FaultCase("camera vanishes", "episode", ("camera",), "silence", "stop: camera front: no frame for ...", BRAKE,
              "safety.camera_stale_s"),
    FaultCase("gripper silent", "episode", ("gripper silent",), "silence", "stop: gripper: ...", BRAKE,
              "gripper.reply_timeout_s"),
    FaultCase("CAN bus-off", "episode", ("bus-off",), "packet", "stop: gripper: ... bus-off", BRAKE),
    FaultCase("full disk", "episode", ("disk",), "packet", "stop: disk almost full", BRAKE),
    FaultCase("NaN action", "episode", ("nan",), "packet", "stop: inference failed / a non-finite action", BRAKE),
    FaultCase("chunk leaves the workspace box", "episode", ("box",), "packet", "stop: ... outside the workspace box",
              BRAKE, representation="ee"),
    FaultCase("unreachable IK target", "episode", ("ik",), "packet", "stop: IKError: ...", BRAKE,
              representation="ee"),
    FaultCase("inference fails", "episode", ("inference fails",), "packet", "stop: inference failed: ...", BRAKE),
    FaultCase("inference stalls", "episode", ("inference stalls",), "silence", "stop: inference stalled ...", BRAKE,
              "safety.inference_stall_s"),
    FaultCase("operator stop", "episode", ("operator",), "packet", "stop: operator stop", BRAKE),
    FaultCase("SIGINT", "signal", ("SIGINT", 1), "packet", "stop: operator stop (Ctrl-C)", BRAKE),
    FaultCase("second SIGINT while braking", "signal", ("SIGINT", 2), "packet",
              "stop: operator stop (Ctrl-C); braking cut short", "Stop() at once on the second Ctrl-C"),
    FaultCase("SIGTERM", "signal", ("SIGTERM", 1), "packet", "stop: SIGTERM received; exit 143", BRAKE),
    FaultCase("SIGHUP", "signal", ("SIGHUP", 1), "packet", "stop: SIGHUP received; exit 129", BRAKE),
    FaultCase("main process killed", "kill", ("main", "SIGKILL"), "packet", "nothing: the process is gone",
              "the controller process brakes it, sends Stop() and exits", record=False),
    FaultCase("controller process killed", "kill", ("controller", "SIGKILL"), "packet",
              "stop: the controller process died", "the main process sends Stop()"),
    FaultCase("controller process hangs", "kill", ("controller", "SIGSTOP"), "silence",
              "stop: the controller process hung ...; killed", "the main process kills it and sends Stop()",
              "controller.stall_periods"),
)  # fmt: skip


# ==================================================================================== the episode's process


def _episode_config(cfg_path: Path, case: FaultCase, dashboard_port: int, feedback_port: int) -> Config:
    sets = [f"robot.dashboard_port={dashboard_port}", f"robot.feedback_port={feedback_port}", "uad.mode=uad",
            "uad.num_urgent=2"]  # fmt: skip
    if case.representation == "joint":
        sets += ["policy.action_representation=joint_chunk_relative",
                 "policy.features.action_layout={translation: [], rotation: [], joints: [0, 1, 2, 3, 4, 5], "
                 "gripper: [6]}"]  # fmt: skip
    return load_config(cfg_path, sets)


def _sweep_engine(cfg: Config, case: FaultCase):
    """The sleeping stand-in with actions that sweep joint 1 at 80% of its velocity limit."""
    # 80% of joint 1's limit, or of the tool-speed limit at the tool's distance from joint 1's axis
    # (at the home pose the tool-speed limit is the stricter one).
    from app.control.kinematics import Nova2Kinematics
    from app.policy.engine import EngineSettings
    from app.runtime.sleeping_engine import SleepingEngine

    tool = Nova2Kinematics(cfg.robot.tool_offset, cfg.robot.joint_limits_rad).fk(np.asarray(cfg.robot.home_joints_rad))
    radius = max(float(np.hypot(*tool.translation[:2])), 1e-3)
    speed = SWEEP_SPEED_FRACTION * min(cfg.robot.max_velocity_rad_s[0], cfg.safety.max_tool_speed_m_s / radius)
    t_act = 1.0 / cfg.policy.action_rate_hz
    fail = {"nan": False, "fails": False, "stalls": False, "ik": False, "box": False}

    class SweepEngine(SleepingEngine):
        def _chunk(self, chunk_id: int) -> np.ndarray:
            if fail["stalls"]:
                time.sleep(3600)
            if fail["fails"]:
                raise RuntimeError("CUDA error: an illegal memory access (injected)")
            p = self.cfg.policy
            actions = np.zeros((p.chunk_size, p.features.action_dim))
            sign = 1.0 if chunk_id % 2 == 0 else -1.0
            steps = np.arange(1, p.chunk_size + 1)
            if case.representation == "joint":
                actions[:, 0] = sign * speed * t_act * np.minimum(steps, p.executed_actions)
            else:
                actions[:, 0] = sign * 0.001 * steps
                if fail["ik"]:
                    actions[:, 0] = 1.5  # 1.5 m away: out of reach
                if fail["box"]:
                    actions[:, 2] = -0.02 * steps  # down through the table plane, out of the box
            if fail["nan"]:
                actions[:, 0] = np.nan
            actions[:, -1] = 0.5 + 0.4 * sign
            return actions

    engine = SweepEngine(cfg, EngineSettings.from_config(cfg), 0.03, 0.005)
    return engine, fail


def run_fault_episode(args) -> int:
    """One episode with the fault injected in this process at INJECT_AT_S (the bench does the rest)."""
    from app.runtime import episode as episode_module
    from app.runtime.episode import EpisodeRunner, connect_hardware
    from app.runtime.session import SimWorld

    case = next(c for c in FAULTS if c.name == args.fault)
    cfg = _episode_config(Path(args.config), case, args.dashboard_port, args.feedback_port)
    out = Path(args.out)
    engine, fail = _sweep_engine(cfg, case)
    hw = connect_hardware(cfg, SimWorld.synthetic_factory)
    runner = EpisodeRunner(cfg, engine, hw, "sweep", out, {"mode": cfg.uad.mode, "policy": "sweep"})
    (out / "controller.pid").write_text(str(hw.arm.pid))

    def inject() -> None:
        (out / "injected_ns").write_text(str(time.monotonic_ns()))
        what = case.inject[0]
        if what == "camera":
            hw.cameras["front"].camera.stalled = True
        elif what == "gripper silent":
            hw.simulated_gripper.silent = True
        elif what == "bus-off":
            import can

            def bus_off(*_a, **_k):
                raise can.CanOperationError("bus-off (injected)")

            hw.gripper.gripper.move = hw.gripper.gripper.status = bus_off
        elif what == "disk":
            real = episode_module.shutil.disk_usage
            episode_module.shutil.disk_usage = lambda p: type(real(p))(real(p).total, real(p).total - 1, 1)
        elif what in ("nan", "ik", "box"):
            fail[what] = True
        elif what == "inference fails":
            fail["fails"] = True
        elif what == "inference stalls":
            fail["stalls"] = True
        elif what == "operator":
            runner.request_stop("operator stop")

    if case.where == "episode":
        threading.Timer(INJECT_AT_S, inject).start()
    try:
        result = runner.run(EPISODE_S)
    finally:
        engine.close()
        hw.close()
    print(json.dumps({"stop_reason": result.stop_reason, "faulted": result.faulted}), flush=True)
    return 1 if result.faulted else 0


# ==================================================================================== the bench


def controller_children(pid: int) -> list[int]:
    """The controller processes (spawned children) of the main process ``pid``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (entry / "cmdline").read_bytes()
        except (OSError, IndexError, ValueError):
            continue
        if ppid == pid and b"spawn_main" in cmdline:
            found.append(int(entry.name))
    return found


def _allowed_distance(cfg: Config, speed: np.ndarray, budget_s: float) -> np.ndarray:
    a = np.asarray(cfg.robot.max_acceleration_rad_s2)
    j = np.asarray(cfg.robot.max_jerk_rad_s3)
    return speed * (budget_s + MOCK_LAG_S) + speed**2 / (2 * a) + speed * a / (2 * j)


def _budget_s(cfg: Config, case: FaultCase) -> float:
    two_periods = 2 * cfg.robot.servo_period_s
    if case.evidence != "silence" or case.timeout_key is None:
        return two_periods
    timeout = cfg
    for part in case.timeout_key.split("."):
        timeout = getattr(timeout, part)
    if case.timeout_key == "controller.stall_periods":
        timeout *= cfg.robot.servo_period_s
    return timeout + two_periods


def _rest_after(motion, start_ns: int) -> int | None:
    """First time after ``start_ns`` from which every joint stays below REST_SPEED_RAD_S for REST_HOLD_S."""
    candidate = None
    for t, _, qd in motion:
        if t < start_ns:
            continue
        if max(abs(v) for v in qd) < REST_SPEED_RAD_S:
            candidate = candidate or t
            if t - candidate >= REST_HOLD_S * 1e9:
                return candidate
        else:
            candidate = None
    return None


def _recording_readable(recordings: list[Path], killed: bool) -> bool | None:
    if not recordings:
        return None
    rerun = str(Path(sys.executable).parent / "rerun")
    command = "stats" if killed else "verify"
    proc = subprocess.run([rerun, "rrd", command, str(recordings[0])], capture_output=True, timeout=120)
    return proc.returncode == 0


def run_case(cfg_path: Path, case: FaultCase, workdir: Path) -> dict:
    from app.control.kinematics import Nova2Kinematics
    from drivers.mock.controller import MockSettings
    from drivers.mock.process import MockProcess

    cfg = load_config(cfg_path)
    out = workdir / case.name.replace(" ", "-").replace(",", "")
    out.mkdir(parents=True)
    with MockProcess(MockSettings(firmware=cfg.robot.firmware, initial_joints_rad=tuple(cfg.robot.home_joints_rad))) \
            as mock:  # fmt: skip
        args = [sys.executable, "-m", "app.runtime.fault_bench", "episode", "--fault", case.name, "--config",
                str(cfg_path), "--dashboard-port", str(mock.dashboard_port), "--feedback-port",
                str(mock.feedback_port), "--out", str(out)]  # fmt: skip
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=out,
                                start_new_session=True)  # fmt: skip
        try:
            deadline = time.monotonic() + 120
            while len(mock.call("arrivals", "servoj")) < INJECT_AT_S / cfg.robot.servo_period_s:
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError(f"{case.name}: the episode did not start: {proc.communicate()[1][-500:]}")
                time.sleep(0.05)
            if case.where != "episode":
                _inject_outside(case, mock, proc, out, cfg)
            stdout, stderr = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
        injected_ns = int((out / "injected_ns").read_text()) if (out / "injected_ns").exists() else 0
        stops = mock.call("arrivals", "stop", injected_ns)
        servoj_after = mock.call("arrivals", "servoj", injected_ns)
        motion = mock.call("motion", injected_ns - int(0.05e9))
        alarms = mock.call("alarms")
    records = sorted(out.glob("episode-*.json"))
    record = json.loads(records[0].read_text()) if records else None
    stop_started = (record or {}).get("controller", {}).get("stop_started_ns") or 0
    # Braking is judged from where the stop began (the app's detection; the injection when no record
    # says): until then a fault defined by silence legitimately keeps the planned motion going.
    brake_from = max(stop_started, injected_ns)
    before = [m for m in motion if m[0] <= brake_from] or motion[:1]
    q0, qd0 = np.asarray(before[-1][1]), np.abs(np.asarray(before[-1][2]))
    rest_ns = _rest_after(motion, brake_from)
    q_rest = np.asarray(next((m[1] for m in motion if rest_ns is not None and m[0] >= rest_ns), motion[-1][1]))
    braking_rad = np.abs(q_rest - q0)
    kin = Nova2Kinematics(cfg.robot.tool_offset, cfg.robot.joint_limits_rad)
    braking_mm = 1000.0 * float(np.linalg.norm(kin.fk(q_rest).translation - kin.fk(q0).translation))
    budget = _budget_s(cfg, case)
    allowed = _allowed_distance(cfg, qd0, 2 * cfg.robot.servo_period_s if stop_started else budget)
    detected_ms = (stop_started - injected_ns) / 1e6 if stop_started and case.evidence != "none" else None
    stop_delivered = bool(stops) and all(t <= stops[0] for t in servoj_after)
    killed_main = case.where == "kill" and case.inject[0] == "main"
    row = {
        "fault": case.name, "injected_at_s": INJECT_AT_S, "detected_ms": detected_ms,
        "at_rest_ms": (rest_ns - injected_ns) / 1e6 if rest_ns else None,
        "speed_rad_s": float(qd0.max()), "braking_rad": float(braking_rad.max()), "braking_mm": braking_mm,
        "allowed_rad": float(allowed.max()), "stop_delivered": stop_delivered,
        "record_kept": record is not None, "recording_readable": _recording_readable(
            sorted(out.glob("episode-*.rrd")), killed_main), "exit_code": proc.returncode,
        "message": (record or {}).get("stop_reason") or (stderr.strip().splitlines() or [""])[-1],
        "overspeed_alarms": len(alarms),
    }  # fmt: skip
    row["meets_target"] = _meets_target(case, row, budget)
    return row


def _inject_outside(case: FaultCase, mock, proc, out: Path, cfg: Config) -> None:
    now = str(time.monotonic_ns())
    if case.where == "mock":
        method, *args = case.inject
        if method == "set_joints":  # the arm shoved by 0.3 rad on joint 2 (a hand, an obstacle)
            q = mock.call("snapshot", 1)["q"]
            args = [[q[0], q[1] + 0.3, *q[2:]]]
        (out / "injected_ns").write_text(now)
        mock.call(method, *args)
    elif case.where == "signal":
        name, count = case.inject
        (out / "injected_ns").write_text(now)
        for i in range(count):
            proc.send_signal(getattr(signal, name))
            if i + 1 < count:
                time.sleep(0.05)  # the second one arrives while the arm brakes
    else:
        whom, sig = case.inject
        children = controller_children(proc.pid)
        target = proc.pid if whom == "main" else children[0]
        (out / "injected_ns").write_text(now)
        os.kill(target, getattr(signal, sig))


def _meets_target(case: FaultCase, row: dict, budget_s: float) -> bool:
    if case.evidence == "none":
        return row["exit_code"] == 0 and row["overspeed_alarms"] == 0
    ok = row["overspeed_alarms"] == 0 and row["at_rest_ms"] is not None
    if row["detected_ms"] is not None:
        ok &= row["detected_ms"] <= 1e3 * budget_s
    elif case.record:
        ok = False
    ok &= row["braking_rad"] <= 1.1 * row["allowed_rad"] + 1e-3
    if case.link_up:
        ok &= row["stop_delivered"]
    if case.record:
        ok &= row["record_kept"] and row["recording_readable"] is True
    else:
        ok &= row["recording_readable"] in (True, None)
    return bool(ok)


def run_fault_bench(cfg_path: Path, only: list[str] | None = None) -> dict:
    cases = [c for c in FAULTS if not only or c.name in only]
    with tempfile.TemporaryDirectory(prefix="nova-uad-faults-") as work:
        rows = [run_case(cfg_path, case, Path(work)) for case in cases]
    return {"rows": rows}


def markdown_table() -> str:
    lines = ["| fault | what the operator sees | what the arm does |", "|---|---|---|"]
    lines += [f"| {c.name} | {c.operator_sees} | {c.arm_does} |" for c in FAULTS]
    return "\n".join(lines)


def _fmt(value, spec: str) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return "y" if value else "n"
    return format(value, spec)


def main_fault_bench(args, cfg_path: Path) -> int:
    if args.markdown:
        print(markdown_table())
        return 0
    result = run_fault_bench(cfg_path, args.only)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"bench faults: {len(result['rows'])} faults, injected {INJECT_AT_S} s into an episode sweeping joint 1 at "
          f"{SWEEP_SPEED_FRACTION:.0%} of its velocity limit")  # fmt: skip
    print(f"{'fault':<32}{'detect ms':>10}{'rest ms':>9}{'brake rad':>10}{'allowed':>9}{'mm':>7}{'Stop()':>7}"
          f"{'record':>7}{'rrd':>5}{'exit':>5}{'ok':>4}  message")  # fmt: skip
    for r in result["rows"]:
        print(f"{r['fault']:<32}{_fmt(r['detected_ms'], '.1f'):>10}{_fmt(r['at_rest_ms'], '.0f'):>9}"
              f"{r['braking_rad']:>10.3f}{r['allowed_rad']:>9.3f}{r['braking_mm']:>7.1f}"
              f"{_fmt(r['stop_delivered'], ''):>7}{_fmt(r['record_kept'], ''):>7}{_fmt(r['recording_readable'], ''):>5}"
              f"{r['exit_code']:>5}{_fmt(r['meets_target'], ''):>4}  {r['message'][:90]}")  # fmt: skip
    met = sum(r["meets_target"] for r in result["rows"])
    print(f"targets met: {met} of {len(result['rows'])} (detection within 2 servo periods of the evidence, or the "
          "timeout + 2 periods for silence; at rest within the allowed braking distance; Stop() whenever a link is "
          "up; records kept and recordings readable; no overspeed alarm)")  # fmt: skip
    return 0


def _episode_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m app.runtime.fault_bench episode")
    p.add_argument("--fault", required=True)
    p.add_argument("--config", default=str(CONFIG_DIR / "sim.yaml"))
    p.add_argument("--dashboard-port", type=int, required=True)
    p.add_argument("--feedback-port", type=int, required=True)
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    from app.errors import raise_stop_signal

    for sig in (signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, raise_stop_signal)
    from app.errors import StopSignal

    try:
        return run_fault_episode(args)
    except StopSignal as exc:
        return 128 + exc.signum


if __name__ == "__main__" and sys.argv[1:2] == ["episode"]:
    sys.exit(_episode_main(sys.argv[2:]))
elif __name__ == "__main__":
    sys.exit(f"usage: {sys.argv[0]} episode ... (the bench's own episodes; run `nova-uad bench faults`)")
