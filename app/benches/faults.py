"""`nova-uad bench faults`: every fault on the mock, in a fresh episode, while the arm moves fast.

Each row is one episode of its own process (``python -m app.benches.faults episode ...``)
against a mock controller the bench starts (a child process). The stand-in policy sweeps joint 1
back and forth at 80% of its velocity limit (or of the tool-speed limit, where that is stricter),
so braking is real. 1.5 s into the motion (from the first ServoJ the mock receives, or the first action the
episode executes), the fault is injected: by the mock (``MockController`` fault injection), inside the
episode's process (a camera, the gripper, the disk, the policy, the operator), or from outside (signals, killing the
main or the controller process). Then, per row:

- detected after: from the first evidence of the fault reaching the app to the first command of the
  controlled stop the mock received (its kernel receive stamp of the first braking ServoJ or of
  Stop()). The evidence: for a fault seen in a packet, the first feedback packet after the injection
  that shows it (a packet log the bench keeps on the mock's feedback port beside the app's); for a
  lagging queue, the first packet whose CurrentCommandId is more than ``safety.max_queue_lag`` behind
  the ServoJ received (the fault is defined by that limit); for a refused ServoJ or a silent reply,
  the mock's receive stamp of the first ServoJ after the injection; for a camera or the gripper falling
  silent, the last frame or status PDO the app received; for a SIGKILL, the moment the killed process
  had exited as the survivor sees it (its pidfd turns readable once every thread is gone; the kernel
  frees a large process's memory first, which takes a while on a loaded machine); for a policy fault (a NaN, an
  unreachable or out-of-box target, a failing inference), the release of the first actions carrying it
  (urgent or tail: an out-of-box target is first released with the tail; a stalled chunk: its request);
  for a CAN bus-off, python-can's receive thread failing on it (a send fails at once, but the app sends
  only when the gripper's target changes); for a hung controller process, its last ServoJ the mock received;
  otherwise the injection. Where
  no command of the stop reached the mock within a servo period of the app's decision (the link was
  down or blocked), the controller process's own stamp of its decision is shown, marked ``*``;
- arm at rest after: from the injection to the first moment the mock's own joints stay below
  1 mrad/s (the mock's physics log, not the app's bookkeeping);
- braking distance: how far the mock's joints went from the start of the controlled stop (rad, and
  mm at the tool by the app's kinematics), beside the distance the configured limits allow: per
  joint, the time-optimal jerk-limited stop (``robot.max_acceleration_rad_s2``,
  ``robot.max_jerk_rad_s3``) from the COMMANDED velocity and acceleration at the stop's start (finite
  differences, at the servo period, of the ServoJ targets the mock received), which is what the
  streamer brakes from, plus the arm's known lag behind its command (the mock's tracking lag and the
  commands in flight, two servo periods, at the commanded speed);
- Stop() delivered: the mock received Stop() after the injection (and no ServoJ after it);
- record kept, recording readable (`rerun rrd verify`; after SIGKILL, `rerun rrd stats`), exit code.

Targets: detection within 2 servo periods of the first evidence for faults seen in a packet, reply
or signal, within the configured timeout + 2 servo periods for faults defined by silence; at rest
within the allowed distance (each joint; 10% + 1 mrad for the finite differences); Stop() whenever
a link is up; every record kept but after SIGKILL of the main process (n.a. there: the process is
gone); every recording readable. The README's "What happens when something goes
wrong" table is generated from :data:`FAULTS` (``nova-uad bench faults --markdown``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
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
START_UP_S = 3.0  # the most an episode's start (controller process, first chunk) takes on a loaded machine
SWEEP_SPEED_FRACTION = 0.8
MOCK_LAG_S = 0.01  # the mock's tracking lag (MockSettings.tracking_lag_s): the arm's own share of braking
REST_SPEED_RAD_S = 1e-3
REST_HOLD_S = 0.05


@dataclass(frozen=True)
class FaultCase:
    name: str
    where: str  # mock | episode | signal | kill
    # mock: (method, *args); episode: (what,); signal: (signal name, count); kill: (whom, signal[, seconds until
    # SIGCONT]), whom: main | controller | both (the episode's process group)
    inject: tuple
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
    # A slow reply is a fault defined by silence: the ServoJ reply deadline (an overrun run may end it sooner).
    FaultCase("reply delay 20 ms", "mock", ("delay_replies", 0.02), "silence", "stop: servo loop overran ... ticks",
              BRAKE, "robot.servoj_reply_timeout_s"),
    FaultCase("reply delay 200 ms", "mock", ("delay_replies", 0.2), "silence", "stop: no reply to ServoJ within ...",
              BRAKE, "robot.servoj_reply_timeout_s"),
    FaultCase("reply delay 2000 ms", "mock", ("delay_replies", 2.0), "silence", "stop: no reply to ServoJ within ...",
              BRAKE, "robot.servoj_reply_timeout_s"),
    FaultCase("unsolicited reply", "mock", ("send_unsolicited_reply", "0,{},GetErrorID();"), "none",
              "nothing: the stray line is skipped", "keeps moving"),
    FaultCase("duplicated reply", "mock", ("duplicate_replies", 1), "none", "nothing: the duplicate is skipped",
              "keeps moving"),
    FaultCase("camera vanishes", "episode", ("camera",), "silence", "stop: camera front: no frame for ...", BRAKE,
              "safety.camera_stale_s"),
    FaultCase("gripper silent", "episode", ("gripper silent",), "silence", "stop: gripper: ...", BRAKE,
              "gripper.reply_timeout_s"),
    FaultCase("CAN bus-off", "episode", ("bus-off",), "packet", "stop: gripper: ... CAN receive stopped", BRAKE),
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
    FaultCase("SIGTSTP", "signal", ("SIGTSTP", 1), "packet", "stop: SIGTSTP received; suspended, exit 148 after fg",
              BRAKE),
    FaultCase("main process killed", "kill", ("main", "SIGKILL"), "packet", "nothing: the process is gone",
              "the controller process brakes it, sends Stop() and exits", record=False),
    FaultCase("controller process killed", "kill", ("controller", "SIGKILL"), "packet",
              "stop: the controller process died", "the main process sends Stop()"),
    FaultCase("controller process hangs", "kill", ("controller", "SIGSTOP"), "silence",
              "stop: the controller process hung ...; killed", "the main process kills it and sends Stop()",
              "controller.stall_periods"),
    FaultCase("controller process stalls 50 ms", "kill", ("controller", "SIGSTOP", 0.05), "none",
              "nothing: the stream goes on from the arm's state", "slows on its last ServoJ, then goes on from there"),
    FaultCase("both processes stopped 0.5 s", "kill", ("both", "SIGSTOP", 0.5), "packet",
              "stop: servo loop gap ... (or: the controller process hung ...; killed)", "Stop() where it is"),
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
    from app.benches.sleeping_engine import SleepingEngine
    from app.control.kinematics import Nova2Kinematics
    from app.control.safety import SafetyLimits
    from app.policy.engine import EngineSettings

    tool = Nova2Kinematics(cfg.robot.tool_offset, cfg.robot.joint_limits_rad).fk(np.asarray(cfg.robot.home_joints_rad))
    radius = max(float(np.hypot(*tool.translation[:2])), 1e-3)
    lim = SafetyLimits.from_config(cfg)
    speed = SWEEP_SPEED_FRACTION * min(lim.max_velocity_rad_s[0], lim.max_tool_speed_m_s / radius)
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
                if fail["ik"]:  # inside the sim's box, 1.2 m from the shoulder: out of reach
                    actions[:, :3] = [0.34, 0.8, 0.48]
                if fail["box"]:
                    actions[:, 2] = -0.05 * steps  # the executed actions go down through the box floor
                    # the sweep keeps the tool's height: the first action below the floor carries the fault
                    below = tool.translation[2] + actions[:, 2] < lim.workspace_min_m[2]
                    fail["box_first_action"] = int(np.argmax(below))
            if fail["nan"]:
                actions[:, 0] = np.nan
            actions[:, -1] = 0.5 + 0.4 * sign
            return actions

        def _compute(self, handle) -> None:
            faulty = any(fail[k] for k in ("nan", "ik", "box", "fails", "stalls"))
            if fail["stalls"]:  # a stalled chunk never returns: its request is the evidence
                fail.setdefault("evidence_ns", time.monotonic_ns())
            try:
                super()._compute(handle)
            finally:
                if faulty and "evidence_ns" not in fail:  # the first faulty actions reached the app, or its failure
                    times = handle.times
                    in_tail = fail["box"] and fail["box_first_action"] >= handle.num_urgent
                    released = times.tail_release_ns if in_tail else times.urgent_release_ns
                    fail["evidence_ns"] = released or time.monotonic_ns()

    engine = SweepEngine(cfg, EngineSettings.from_config(cfg), 0.03, 0.005)
    return engine, fail


def run_fault_episode(args) -> int:
    """One episode with the fault injected in this process at INJECT_AT_S (the bench does the rest)."""
    from app.runtime.episode import EpisodeRunner, connect_hardware
    from app.runtime.session import SimWorld

    case = next(c for c in FAULTS if c.name == args.fault)
    cfg = _episode_config(Path(args.config), case, args.dashboard_port, args.feedback_port)
    out = Path(args.out)
    engine, fail = _sweep_engine(cfg, case)
    hw = connect_hardware(cfg, SimWorld.synthetic_factory)
    disk_full = threading.Event()

    def free_disk_bytes(path: Path) -> int:  # the episode's disk-space probe: 1 byte free once injected
        return 1 if disk_full.is_set() else shutil.disk_usage(path).free

    runner = EpisodeRunner(cfg, engine, hw, "sweep", out, {"mode": cfg.uad.mode, "policy": "sweep"}, free_disk_bytes)
    (out / "controller.pid").write_text(str(hw.arm.pid))

    def inject() -> None:
        (out / "injected_ns").write_text(str(time.monotonic_ns()))
        what = case.inject[0]
        if what == "camera":
            hw.cameras["front"].camera.stalled = True
        elif what == "gripper silent":
            hw.simulated_gripper.silent = True
        elif what == "bus-off":  # the app's CAN controller leaves the bus: python-can refuses to send or receive
            hw.gripper.gripper.on_bus_error(lambda: fail.setdefault("evidence_ns", time.monotonic_ns()))
            hw.gripper.gripper.network.bus.shutdown()
        elif what == "disk":
            disk_full.set()
        elif what in ("nan", "ik", "box"):
            fail[what] = True
        elif what == "inference fails":
            fail["fails"] = True
        elif what == "inference stalls":
            fail["stalls"] = True
        elif what == "operator":
            runner.request_stop("operator stop")

    moving = threading.Event()

    def on_status(chunks: int, executed: int, aal_ms, warning) -> None:
        # INJECT_AT_S into the motion, as the bench times the faults it injects from outside (not into a start-up
        # that a loaded machine makes longer: the fault would hit the first chunk, before the arm moves)
        if executed and case.where == "episode" and not moving.is_set():
            moving.set()
            threading.Timer(INJECT_AT_S, inject).start()

    try:  # long enough for a fault defined by silence to be seen (inference_stall_s may exceed EPISODE_S)
        # + START_UP_S: the injection counts from the first action, the episode's time from its start
        result = runner.run(max(EPISODE_S, INJECT_AT_S + _budget_s(cfg, case) + 1.0) + START_UP_S, on_status=on_status)
    finally:
        engine.close()
        hw.close()
        # a silence begins at the last sign of life (a read under way at the injection may still deliver)
        if case.inject[0] == "camera":
            (out / "silence_from_ns").write_text(str(hw.cameras["front"].last_frame_ns))
        elif case.inject[0] == "gripper silent":
            (out / "silence_from_ns").write_text(str(hw.gripper.gripper.last_status_ns))
        elif "evidence_ns" in fail:  # a policy fault: its first chunk (a stall: its request); a bus-off: its error
            (out / "evidence_ns").write_text(str(fail["evidence_ns"]))
    print(json.dumps({"stop_reason": result.stop_reason, "faulted": result.faulted}), flush=True)
    return 1 if result.faulted else 0


# ==================================================================================== the bench


def controller_children(pid: int) -> list[int]:
    """The controller processes of the main process ``pid``: the children of its fork server."""
    servers = [child for child, cmdline in child_processes(pid) if b"multiprocessing.forkserver" in cmdline]
    return [child for server in servers for child, _ in child_processes(server)]


def child_processes(pid: int) -> list[tuple[int, bytes]]:
    """The processes whose parent is ``pid``, with their command lines."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            cmdline = (entry / "cmdline").read_bytes()
        except (OSError, IndexError, ValueError):
            continue
        if ppid == pid:
            found.append((int(entry.name), cmdline))
    return found


def stop_distance(v0, a0, a_max, j_max) -> np.ndarray:
    """Per joint, the farthest a time-optimal jerk-limited stop (to zero velocity and acceleration) from
    velocity ``v0`` and acceleration ``a0`` takes the joint from where it starts, either way (|a| <= a_max,
    |jerk| <= j_max; rad, >= 0): jerk to the peak deceleration (a_max, or less when the speed is low),
    hold it, jerk back to zero at rest. An acceleration against the motion that would stop it by itself
    overshoots zero velocity (the acceleration cannot vanish at once): the stop then runs the other way."""
    out = []
    for v, a, amax, jmax in zip(*np.broadcast_arrays(*(np.atleast_1d(x) for x in (v0, a0, a_max, j_max)))):
        v, a, amax, jmax = float(v), float(a), float(amax), float(jmax)
        sign = 1.0 if v + a * abs(a) / (2 * jmax) >= 0 else -1.0  # the velocity left once a is brought to 0
        v, a = sign * v, sign * a
        peak_sq = jmax * v + a * a / 2
        peak = amax if peak_sq >= amax**2 else np.sqrt(max(peak_sq, 0.0))
        hold = (v + a * a / (2 * jmax) - peak**2 / jmax) / peak if peak_sq >= amax**2 else 0.0
        p, farthest = 0.0, 0.0
        for jerk, t in ((-jmax, (a + peak) / jmax), (0.0, hold), (jmax, peak / jmax)):
            for dt in np.linspace(0.0, max(t, 0.0), 50)[1:]:  # the extremes inside a phase too
                farthest = max(farthest, abs(p + v * dt + a * dt * dt / 2 + jerk * dt**3 / 6))
            t = max(t, 0.0)
            p += v * t + a * t * t / 2 + jerk * t**3 / 6
            v += a * t + jerk * t * t / 2
            a += jerk * t
        out.append(max(farthest, abs(p)))
    return np.asarray(out)


def commanded_state(targets: np.ndarray, k: int, period_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(position, velocity, acceleration) of the command stream at command ``k``: the cubic through the last
    four ServoJ targets at the servo period (Ruckig's grid; its plans are cubic in time, so this is exact
    within one jerk phase), its derivatives taken at the command itself. A second difference alone is the
    acceleration a period earlier: under the jerk limit that is 0.3 rad/s^2 short, and a braking that starts
    while the arm accelerates hard would be judged against too short a distance."""
    c = targets[max(k - 3, 0) : k + 1]
    while len(c) < 4:
        c = np.vstack([c[:1], c])
    jerk = (c[3] - 3 * c[2] + 3 * c[1] - c[0]) / period_s**3
    a = (c[3] - 2 * c[2] + c[1]) / period_s**2 + jerk * period_s
    v = (c[3] - c[2]) / period_s + a * period_s / 2 - jerk * period_s**2 / 6
    return c[3], v, a


def allowed_distance(cfg: Config, v0: np.ndarray, a0: np.ndarray, measured_speed, extra_s: float = 0.0) -> np.ndarray:
    """Per joint, the braking the configured limits allow from the commanded (v0, a0): the arm's known lag
    behind its command (MOCK_LAG_S and the two commands in flight) at the commanded speed (or the measured
    one, where the arm still moves faster: a reversal of the command reaches it that lag later), ``extra_s`` more
    of motion at that speed (a stop whose start is not known: the detection budget), then the time-optimal
    jerk-limited stop."""
    from app.control.safety import SafetyLimits

    lim = SafetyLimits.from_config(cfg)  # the streamer's limits (safety.speed_scale applied)
    a_max, j_max = lim.max_acceleration_rad_s2, lim.max_jerk_rad_s3
    v, a = np.abs(v0), np.where(v0 >= 0, a0, -a0)  # in the direction of motion
    ahead = v * extra_s + np.maximum(a, 0) * extra_s**2 / 2
    v_then = np.minimum(v + np.maximum(a, 0) * extra_s, lim.max_velocity_rad_s)
    lag = np.maximum(v_then, np.abs(measured_speed)) * (MOCK_LAG_S + 2 * cfg.robot.servo_period_s)
    return ahead + lag + stop_distance(v_then, a, a_max, j_max)


def _budget_s(cfg: Config, case: FaultCase) -> float:
    two_periods = 2 * cfg.robot.servo_period_s
    if case.evidence != "silence" or case.timeout_key is None:
        return two_periods
    timeout = cfg
    for part in case.timeout_key.split("."):
        timeout = getattr(timeout, part)
    if case.timeout_key == "controller.stall_periods":  # the watcher's limit: a tick may wait out its ServoJ reply
        timeout = timeout * cfg.robot.servo_period_s + cfg.robot.servoj_reply_timeout_s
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


class PacketLog:
    """The mock's feedback stream as a second client receives it (the app's packets, same loop, same time):
    (receive ns, RobotMode, CurrentCommandId) per valid packet."""

    def __init__(self, port: int):
        from drivers.dobot.protocol import FEEDBACK_DTYPE

        self._dtype = FEEDBACK_DTYPE
        self.packets: list[tuple[int, int, int]] = []
        self._sock = socket.create_connection(("127.0.0.1", port), timeout=2.0)
        self._sock.settimeout(0.2)
        self._closed = False
        self._thread = threading.Thread(target=self._run, daemon=True, name="packet-log")
        self._thread.start()

    def _run(self) -> None:
        from drivers.dobot.protocol import TEST_VALUE

        size, buffer = self._dtype.itemsize, b""
        while not self._closed:
            try:
                data = self._sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            now = time.monotonic_ns()
            buffer += data
            while len(buffer) >= size:
                record = np.frombuffer(buffer[:size], dtype=self._dtype, count=1)[0]
                if int(record["MessageSize"]) != size or int(record["TestValue"]) != TEST_VALUE:
                    buffer = buffer[1:]  # resynchronise
                    continue
                buffer = buffer[size:]
                self.packets.append((now, int(record["RobotMode"]), int(record["CurrentCommandId"])))

    def close(self) -> None:
        self._closed = True
        self._sock.close()
        self._thread.join(1.0)


def _servoj_targets(commands: list[str], arrivals: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """(receive ns, targets rad) of the ServoJ commands the mock received, newest last: its command log (the
    last 1000 commands) beside its receive stamps (appended together, so the newest of each line up)."""
    targets = []
    for command in commands:
        if command[:7].lower() == "servoj(":
            targets.append(np.radians([float(v) for v in command[7:].split(",")[:6]]))
    n = min(len(targets), len(arrivals))
    return np.asarray(arrivals[len(arrivals) - n :], dtype=np.int64), np.asarray(targets[len(targets) - n :])


def _evidence_ns(case: FaultCase, cfg: Config, injected_ns: int, packets, servoj_ns: np.ndarray,
                 silence_from_ns: int | None = None, exited_ns: int = 0, stop_started_ns: int = 0) -> int:  # fmt: skip
    """When the first evidence of the fault reached the app (see the module's docstring)."""
    what = case.inject[0]
    if silence_from_ns:  # a camera or the gripper: the last frame or status PDO the app received
        return silence_from_ns
    if case.inject == ("controller", "SIGSTOP"):  # a hung controller: its last ServoJ (then its heartbeat) went out
        before = servoj_ns[servoj_ns <= max(stop_started_ns, injected_ns)]
        return int(before[-1]) if len(before) else injected_ns
    if exited_ns:  # a SIGKILL: the killed process's exit; a policy fault: its first chunk (a stall: requested)
        # a survivor that saw the death (its file descriptors close before the kernel makes it a zombie)
        # proves it was visible by then
        return min(exited_ns, stop_started_ns) if case.where == "kill" and stop_started_ns else exited_ns
    after = [p for p in packets if p[0] > injected_ns]
    if what in ("set_queue_lag", "set_not_running"):  # defined by the lag limit: the packet that shows it
        for t, _, current in after:  # queue ids are the count of motion commands received (a fresh mock)
            if int(np.searchsorted(servoj_ns, t, side="right")) - current > cfg.safety.max_queue_lag:
                return t
        return injected_ns
    if what in ("set_queue_full", "delay_replies"):  # the first refused / unanswered ServoJ
        later = servoj_ns[servoj_ns > injected_ns]
        return int(later[0]) if len(later) else injected_ns
    if case.where == "mock" and case.evidence == "packet" and what not in ("drop_feedback", "drop_dashboard",
                                                                            "reboot") and after:  # fmt: skip
        return after[0][0]  # the first packet after the injection carries it
    return injected_ns


def run_case(cfg_path: Path, case: FaultCase, workdir: Path) -> dict:
    from app.control.kinematics import Nova2Kinematics
    from drivers.mock.controller import MockSettings
    from drivers.mock.process import MockProcess

    cfg = load_config(cfg_path)
    period_ns = int(cfg.robot.servo_period_s * 1e9)
    out = workdir / case.name.replace(" ", "-").replace(",", "")
    out.mkdir(parents=True)
    with MockProcess(MockSettings(firmware=cfg.robot.firmware, initial_joints_rad=tuple(cfg.robot.home_joints_rad))) \
            as mock:  # fmt: skip
        args = [sys.executable, "-m", "app.benches.faults", "episode", "--fault", case.name, "--config",
                str(cfg_path), "--dashboard-port", str(mock.dashboard_port), "--feedback-port",
                str(mock.feedback_port), "--out", str(out)]  # fmt: skip
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=out,
                                start_new_session=True)  # fmt: skip
        packet_log = None
        try:
            deadline = time.monotonic() + 120
            while len(mock.call("arrivals", "servoj")) < INJECT_AT_S / cfg.robot.servo_period_s:
                if case.where == "episode" and (out / "injected_ns").exists():
                    break  # injected by the episode itself (its own clock): nothing more to wait for
                if proc.poll() is not None or time.monotonic() > deadline:
                    raise EpisodeDidNotStart(f"{case.name}: the episode ended before the injection: "
                                             f"{' '.join(proc.communicate()).strip()[-500:]}")  # fmt: skip
                if packet_log is None and mock.call("arrivals", "servoj"):
                    packet_log = PacketLog(mock.feedback_port)
                time.sleep(0.05)
            if case.where != "episode":
                _inject_outside(case, mock, proc, out, cfg)
            stdout, stderr = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait(10)
            if packet_log is not None:
                packet_log.close()
        if not (out / "injected_ns").exists():  # an episode that injects itself ended before the arm moved 1.5 s
            raise EpisodeDidNotStart(f"{case.name}: the episode ended before the injection: "
                                     f"{(stdout + stderr).strip()[-500:]}")  # fmt: skip
        injected_ns = int((out / "injected_ns").read_text())
        stops = mock.call("arrivals", "stop", injected_ns)
        all_servoj_ns = np.asarray(mock.call("arrivals", "servoj"), dtype=np.int64)  # every one: ids count from 1
        servoj_ns, targets = _servoj_targets(mock.call("snapshot", 1000)["commands"], all_servoj_ns.tolist())
        motion = mock.call("motion", injected_ns - int(0.05e9))
        alarms = mock.call("alarms")
    records = sorted(out.glob("episode-*.json"))
    record = json.loads(records[0].read_text()) if records else None
    stop_started = (record or {}).get("controller", {}).get("stop_started_ns") or 0
    # Braking is judged from where the stop began (the app's detection; the injection when no record
    # says): until then a fault defined by silence legitimately keeps the planned motion going.
    exited = out / "evidence_ns"  # a SIGKILL: when the survivor could first see it; a policy fault: its chunk
    exited_ns = int(exited.read_text()) if exited.exists() else 0
    brake_from = max(stop_started, injected_ns, exited_ns)
    before = [m for m in motion if m[0] <= brake_from] or motion[:1]
    q0, qd0 = np.asarray(before[-1][1]), np.asarray(before[-1][2])
    rest_ns = _rest_after(motion, brake_from)
    q_rest = np.asarray(next((m[1] for m in motion if rest_ns is not None and m[0] >= rest_ns), motion[-1][1]))
    braking_rad = np.abs(q_rest - q0)
    # The commanded state at the stop's start: the first ServoJ of the stop (the command computed the tick
    # before, which the braking plan starts from), or the last one sent when none followed.
    k = int(np.searchsorted(servoj_ns, brake_from))
    k = min(k, len(servoj_ns) - 1) if k < len(servoj_ns) and servoj_ns[k] - brake_from <= period_ns else k - 1
    _, v0, a0 = commanded_state(targets, max(k, 0), cfg.robot.servo_period_s)
    budget = _budget_s(cfg, case)
    allowed = allowed_distance(cfg, v0, a0, qd0, 0.0 if stop_started else 2 * cfg.robot.servo_period_s)
    kin = Nova2Kinematics(cfg.robot.tool_offset, cfg.robot.joint_limits_rad)
    braking_mm = 1000.0 * float(np.linalg.norm(kin.fk(q_rest).translation - kin.fk(q0).translation))
    allowed_mm = 1000.0 * float(np.linalg.norm(kin.fk(q0 + np.sign(v0) * allowed).translation
                                               - kin.fk(q0).translation))  # fmt: skip
    # Detection on the mock's side: the first command of the stop it received (a braking ServoJ, or Stop()).
    silence_from = out / "silence_from_ns"
    evidence_ns = _evidence_ns(case, cfg, injected_ns, packet_log.packets if packet_log else [], all_servoj_ns,
                               int(silence_from.read_text()) if silence_from.exists() else None,
                               exited_ns, stop_started)  # fmt: skip
    detected_on, detected_ms = None, None
    if stop_started and case.evidence != "none":
        first = [int(t) for t in servoj_ns if t >= stop_started][:1] + [t for t in stops if t >= stop_started][:1]
        seen = min(first) if first else None
        detected_on = "mock" if seen is not None and seen - stop_started <= period_ns else "app"
        detected_ms = ((seen if detected_on == "mock" else stop_started) - evidence_ns) / 1e6
    stop_delivered = bool(stops) and all(t <= stops[0] for t in servoj_ns if t >= injected_ns)
    killed_main = case.where == "kill" and case.inject[0] == "main"
    row = {
        "fault": case.name, "injected_at_s": INJECT_AT_S, "evidence_after_ms": (evidence_ns - injected_ns) / 1e6,
        "detected_ms": detected_ms, "detected_on": detected_on, "budget_ms": 1e3 * budget,
        "at_rest_ms": (rest_ns - injected_ns) / 1e6 if rest_ns else None,
        "commanded_speed_rad_s": float(np.abs(v0).max()), "commanded_accel_rad_s2": float(np.abs(a0).max()),
        "braking_rad": float(braking_rad.max()), "braking_mm": braking_mm,
        "allowed_rad": float(allowed.max()), "allowed_mm": allowed_mm,
        "braking_within": bool(np.all(braking_rad <= 1.1 * allowed + 1e-3)), "stop_delivered": stop_delivered,
        "record_kept": None if not case.record else record is not None, "recording_readable": _recording_readable(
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
        if name == "SIGTSTP":  # after its controlled stop it suspends itself: `fg`, as the operator would
            threading.Thread(target=_continue_when_stopped, args=(proc,), daemon=True).start()
    else:
        whom, sig, *pause = case.inject
        children = controller_children(proc.pid)
        target = proc.pid if whom in ("main", "both") else children[0]
        from app.servo.controller_process import ExitWatch

        exit_watch = ExitWatch(target)  # what the survivor watches the killed one through
        (out / "injected_ns").write_text(now)
        if whom == "both":  # every process of the episode at once (its own session: the mock is not in it)
            os.killpg(proc.pid, getattr(signal, sig))
        else:
            os.kill(target, getattr(signal, sig))
        if pause:  # stopped for that long, then continued: what the loop does after the gap is what counts
            time.sleep(pause[0])
            if whom == "both":
                os.killpg(proc.pid, signal.SIGCONT)
            else:
                os.kill(target, signal.SIGCONT)
            (out / "evidence_ns").write_text(str(time.monotonic_ns()))  # the gap is seen once they run again
        if sig == "SIGKILL":  # the evidence a survivor can see: the killed process's exit, as its pidfd reports it
            exit_watch.exited(5.0)
            (out / "evidence_ns").write_text(str(time.monotonic_ns()))
        exit_watch.close()
        if whom == "main":  # the orphaned controller brakes, sends Stop() and exits: judge the arm after that
            deadline = time.monotonic() + 10.0
            while Path(f"/proc/{children[0]}").exists() and time.monotonic() < deadline:
                time.sleep(0.05)


def _continue_when_stopped(proc, timeout_s: float = 30.0) -> None:
    """SIGCONT ``proc`` once it has stopped itself (its /proc state ``T``), within ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while proc.poll() is None and time.monotonic() < deadline:
        try:
            state = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (OSError, IndexError):
            return
        if state == "T":
            proc.send_signal(signal.SIGCONT)
            return
        time.sleep(0.01)


def _meets_target(case: FaultCase, row: dict, budget_s: float) -> bool:
    if case.evidence == "none":
        return row["exit_code"] == 0 and row["overspeed_alarms"] == 0
    ok = row["overspeed_alarms"] == 0 and row["at_rest_ms"] is not None
    ok &= not row["message"].startswith("time limit")  # the episode ended before the fault was seen
    if row["detected_ms"] is not None:
        ok &= row["detected_ms"] <= 1e3 * budget_s
    elif case.record:
        ok = False  # no record says when the stop began (n.a. only where the main process is gone)
    ok &= row["braking_within"]
    if case.link_up:
        ok &= row["stop_delivered"]
    if case.record:
        ok &= row["record_kept"] is True
    ok &= row["recording_readable"] is True  # verify; after SIGKILL of the main process, stats
    return bool(ok)


RETRIES_BEFORE_INJECTION = 1  # an episode that faulted before its fault was injected (a loaded machine) runs again


class EpisodeDidNotStart(RuntimeError):
    """The row's episode ended (or never streamed) before the fault could be injected."""


ROW_KEYS = ("fault", "injected_at_s", "evidence_after_ms", "detected_ms", "detected_on", "budget_ms", "at_rest_ms",
            "commanded_speed_rad_s", "commanded_accel_rad_s2", "braking_rad", "braking_mm", "allowed_rad", "allowed_mm",
            "braking_within", "stop_delivered", "record_kept", "recording_readable", "exit_code", "message",
            "overspeed_alarms", "meets_target")  # fmt: skip


def run_fault_bench(cfg_path: Path, only: list[str] | None = None) -> dict:
    cases = [c for c in FAULTS if not only or c.name in only]
    with tempfile.TemporaryDirectory(prefix="nova-uad-faults-") as work:
        rows = []
        for case in cases:
            for attempt in range(RETRIES_BEFORE_INJECTION + 1):
                try:
                    row = run_case(cfg_path, case, Path(work) / str(attempt))
                except EpisodeDidNotStart as exc:  # faulted before the injection: says so, and runs it again
                    row = dict.fromkeys(ROW_KEYS) | {"fault": case.name, "message": f"bench: {exc}"[:300],
                                                     "meets_target": False}  # fmt: skip
                    continue
                except Exception as exc:  # one row that could not run does not end the bench
                    row = dict.fromkeys(ROW_KEYS) | {"fault": case.name, "message": f"bench: {exc}"[:300],
                                                     "meets_target": False}  # fmt: skip
                if attempt:
                    row["message"] = f"(run {attempt + 1}: the first faulted before the injection) {row['message']}"
                break
            rows.append(row)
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


def format_table(result: dict) -> str:
    """The rows as the bench prints them, with the targets under them."""
    lines = [f"bench faults: {len(result['rows'])} faults, injected {INJECT_AT_S} s into an episode sweeping joint 1 "
             f"at {SWEEP_SPEED_FRACTION:.0%} of its velocity limit",
             f"{'fault':<30}{'detect ms':>10}{'budget':>7}{'rest ms':>8}{'brake rad':>10}{'allowed':>8}{'mm':>7}"
             f"{'allowed':>8}{'Stop()':>7}{'record':>7}{'rrd':>4}{'exit':>5}{'ok':>3}  message"]  # fmt: skip
    for r in result["rows"]:
        detect = _fmt(r["detected_ms"], ".1f") + ("*" if r["detected_on"] == "app" else "")
        lines.append(f"{r['fault'][:29]:<30}{detect:>10}{_fmt(r['budget_ms'], '.0f'):>7}"
                     f"{_fmt(r['at_rest_ms'], '.0f'):>8}{_fmt(r['braking_rad'], '.3f'):>10}"
                     f"{_fmt(r['allowed_rad'], '.3f'):>8}{_fmt(r['braking_mm'], '.1f'):>7}"
                     f"{_fmt(r['allowed_mm'], '.1f'):>8}{_fmt(r['stop_delivered'], ''):>7}"
                     f"{_fmt(r['record_kept'], ''):>7}{_fmt(r['recording_readable'], ''):>4}"
                     f"{_fmt(r['exit_code'], ''):>5}{_fmt(r['meets_target'], ''):>3}  {r['message'][:80]}")  # fmt: skip
    met = sum(r["meets_target"] for r in result["rows"])
    lines.append(f"targets met: {met} of {len(result['rows'])}: detection (from the first evidence reaching the app "
                 "to the first command of the stop the mock received; * the controller's own stamp, no command reached "
                 "the mock within a servo period) within the budget: 2 servo periods for a fault seen in a packet, "
                 "reply or signal, the configured timeout + 2 periods for one defined by silence; each joint at rest "
                 "within the allowed braking (time-optimal jerk-limited stop from the commanded velocity and "
                 "acceleration at the stop's start, plus the arm's lag behind its command); Stop() whenever a link is "
                 "up; records kept (- n.a.: the main process was killed) and recordings readable (rrd verify; rrd "
                 "stats after SIGKILL); no overspeed alarm")  # fmt: skip
    return "\n".join(lines)


def main_fault_bench(args, cfg_path: Path) -> int:
    if args.markdown:
        print(markdown_table())
        return 0
    result = run_fault_bench(cfg_path, args.only)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(format_table(result))
    return 0


def _episode_main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m app.benches.faults episode")
    p.add_argument("--fault", required=True)
    p.add_argument("--config", default=str(CONFIG_DIR / "sim.yaml"))
    p.add_argument("--dashboard-port", type=int, required=True)
    p.add_argument("--feedback-port", type=int, required=True)
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    from app.errors import StopSignal, raise_stop_signal, suspend_if_asked

    for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGTSTP):  # as the CLI's commands that move the arm
        signal.signal(sig, raise_stop_signal)
    # Ctrl-C as in a terminal, however the bench was started (a background job inherits SIGINT ignored)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return run_fault_episode(args)
    except StopSignal as exc:
        suspend_if_asked(exc)
        return 128 + exc.signum


if __name__ == "__main__" and sys.argv[1:2] == ["episode"]:
    sys.exit(_episode_main(sys.argv[2:]))
elif __name__ == "__main__":
    sys.exit(f"usage: {sys.argv[0]} episode ... (the bench's own episodes; run `nova-uad bench faults`)")
