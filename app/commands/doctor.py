"""`nova-uad doctor`: one pass/fail line per thing the application needs.

The robot checks speak the controller's protocol with read-only commands only: ``RobotMode()``
and ``GetErrorID()`` on the dashboard (their replies must parse) and one valid 1440-byte packet
on the feedback port with the Nova 2's robot type. An open TCP port proves nothing: some
networks accept any connection. A check with ``required=False`` prints WARN and does not fail
the run (real-time scheduling: the controller runs without it, with more jitter).
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.metadata
import json
import os
import shutil
import socket
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.config import Config, GripperConfig, PolicyConfig, RobotConfig, calibration_refusal
from app.logging.records import DOCTOR_FREE_DISK_BYTES

LEROBOT_VERSION = "0.6.1"
RT_PRIORITY = 1  # the lowest SCHED_FIFO priority: enough to learn whether any is granted


@dataclass(frozen=True)
class Check:
    name: str
    ok: bool
    detail: str
    required: bool = True  # False: a failure is a warning and does not fail doctor


def check_python() -> Check:
    v = sys.version_info
    return Check("python", v[:2] == (3, 12), f"{v.major}.{v.minor}.{v.micro} (needs 3.12)")


def check_torch(device: str) -> Check:
    try:
        import torch
    except ImportError as exc:
        return Check("torch", False, f"not importable: {exc}")
    cuda = torch.cuda.is_available()
    detail = f"{torch.__version__}, CUDA {'available' if cuda else 'not available'}"
    if device.startswith("cuda") and not cuda:
        return Check("torch", False, f"{detail}, but policy.device is {device}")
    return Check("torch", True, f"{detail} (policy.device {device})")


def check_lerobot() -> Check:
    try:
        version = importlib.metadata.version("lerobot")
    except importlib.metadata.PackageNotFoundError:
        return Check("lerobot", False, "not installed")
    return Check("lerobot", version == LEROBOT_VERSION, f"{version} (needs {LEROBOT_VERSION})")


def check_checkpoint(policy: PolicyConfig) -> Check:
    """The checkpoint's files are there, its config loads and matches the feature mapping, its weights index."""
    from app.policy.loading import REQUIRED_FILES, PolicyLoadError, check_feature_mapping, resolve

    if policy.remote:
        return Check("checkpoint", True, f"served by {policy.remote} (run doctor on that host for its checkpoint)")
    ckpt = resolve(policy.checkpoint_dir)
    if not ckpt.is_dir():
        hint = ""
        if ckpt.name == "tiny-pi05":  # most likely the sim's tiny model, not made yet
            hint = f"; for the simulation model run `nova-uad make-tiny-policy {ckpt}`"
        return Check("checkpoint", False, f"{ckpt}: no such directory (policy.checkpoint_dir{hint})")
    missing = [name for name in REQUIRED_FILES if not (ckpt / name).is_file()]
    if missing:
        return Check("checkpoint", False, f"{ckpt}: missing {', '.join(missing)}")
    try:
        kind = json.loads((ckpt / "config.json").read_text()).get("type")
        if kind != "pi05":
            return Check("checkpoint", False, f"{ckpt / 'config.json'}: policy type {kind!r}, expected 'pi05'")
        from lerobot.configs.policies import PreTrainedConfig
        from safetensors import safe_open

        check_feature_mapping(PreTrainedConfig.from_pretrained(str(ckpt), local_files_only=True), policy,
                              ckpt / "config.json")  # fmt: skip
        with safe_open(str(ckpt / "model.safetensors"), framework="pt") as weights:
            tensors = len(list(weights.keys()))
    except (PolicyLoadError, ValueError, OSError) as exc:
        return Check("checkpoint", False, f"{ckpt}: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}")
    return Check("checkpoint", True, f"{ckpt}: pi05 config loads, features match, {tensors} weight tensors")


def check_tokenizer(policy: PolicyConfig) -> Check:
    from app.policy.loading import PolicyLoadError, load_tokenizer, resolve

    if policy.remote:
        return Check("tokenizer", True, f"used by {policy.remote}")
    try:
        tokenizer = load_tokenizer(resolve(policy.tokenizer_dir))
    except PolicyLoadError as exc:
        return Check("tokenizer", False, str(exc))
    return Check("tokenizer", True, f"{resolve(policy.tokenizer_dir)}: {tokenizer.vocab_size} tokens")


def check_can(gripper: GripperConfig) -> Check:
    if gripper.kind != "canopen":
        return Check("CAN interface", True, f"not used (gripper.kind {gripper.kind})")
    import can

    where = f"python-can {gripper.can_interface} channel {gripper.can_channel}"
    try:
        bus = can.Bus(interface=gripper.can_interface, channel=gripper.can_channel, bitrate=gripper.can_bitrate)
    except Exception as exc:  # python-can raises CanError, OSError or ValueError depending on the interface
        return Check("CAN interface", False, f"{where} does not open: {exc}")
    bus.shutdown()
    return Check("CAN interface", True, f"{where} opens")


# The CANopen gripper: doctor only listens and reads by SDO, it changes nothing.
HEARTBEAT_PERIODS_TO_WAIT = 3


def state_of(statusword: int) -> str:
    from canopen.profiles.p402 import State402

    for state, (mask, bits) in State402.SW_MASK.items():
        if statusword & mask == bits:
            return state
    return "UNKNOWN"


def check_canopen_gripper(cfg: GripperConfig, timeout_s: float) -> list:
    """Checks of the node: it answers SDO, its heartbeat and NMT state, its statusword, its error register."""
    if cfg.kind != "canopen":
        return []
    from canopen import RemoteNode
    from canopen.nmt import NMT_STATES
    from canopen.sdo import SdoAbortedError, SdoCommunicationError

    from app.runtime.gripper_factory import start_simulated_node
    from drivers.gripper.base import GripperSetupError
    from drivers.gripper.cia402 import describe_error, load_object_dictionary, open_network

    label = f"gripper node {cfg.node_id}"
    where = f"{cfg.can_interface}:{cfg.can_channel}"
    try:
        od = load_object_dictionary(cfg)
        network = open_network(cfg)
    except GripperSetupError as exc:
        return [Check(label, False, str(exc))]
    simulated = start_simulated_node(cfg) if cfg.can_interface == "virtual" else None
    if simulated is not None:
        where += " (the mock's node)"
    heartbeats: list[tuple[float, int]] = []
    node = RemoteNode(cfg.node_id, od)
    node.sdo.RESPONSE_TIMEOUT = timeout_s
    network.add_node(node)
    node.nmt.add_heartbeat_callback(lambda state: heartbeats.append((time.monotonic(), state)))
    checks = []
    try:
        try:
            device_type = node.sdo[0x1000].raw
            period_ms = node.sdo[0x1017].raw
            statusword = node.sdo[0x6041].raw
            error_register = node.sdo[0x1001].raw
            error_code = node.sdo[0x603F].raw
        except (SdoCommunicationError, SdoAbortedError) as exc:
            return [Check(label, False, f"{where}: no SDO answer ({exc}); check power, node id and bitrate")]
        profile = device_type & 0xFFFF
        checks.append(Check(label, profile == 402, f"{where}: device type 0x{device_type:08X} (profile {profile})"))
        if period_ms == 0:
            checks.append(Check(f"{label} heartbeat", True, "off (0x1017 = 0); the app sets it at start"))
        else:
            deadline = time.monotonic() + HEARTBEAT_PERIODS_TO_WAIT * period_ms / 1000
            while len(heartbeats) < 2 and time.monotonic() < deadline:
                time.sleep(0.005)
            if not heartbeats:
                checks.append(Check(f"{label} heartbeat", False, f"none within {HEARTBEAT_PERIODS_TO_WAIT} periods of "
                                                               f"{period_ms} ms (0x1017)"))  # fmt: skip
            else:
                nmt = NMT_STATES.get(heartbeats[-1][1], f"unknown {heartbeats[-1][1]}")
                ok = nmt in ("PRE-OPERATIONAL", "OPERATIONAL")
                checks.append(Check(f"{label} heartbeat", ok, f"every {period_ms} ms, NMT state {nmt}"))
        state = state_of(statusword)
        detail = f"0x{statusword:04X}, {state}"
        if state == "FAULT":
            detail += f", error code {describe_error(error_code)}"
        checks.append(Check(f"{label} statusword", state != "FAULT", detail))
        checks.append(Check(f"{label} error register", error_register == 0, f"0x{error_register:02X} (0x1001)"))
        return checks
    finally:
        network.disconnect()
        if simulated is not None:
            simulated.stop()


def check_camera(name: str, source: str, width: int, height: int, fps: int, home_rad) -> Check:
    label = f"camera {name}"
    if source == "synthetic":
        from app.control.kinematics import Nova2Kinematics
        from drivers.mock.cameras import SyntheticCamera, SyntheticCameraConfig

        view = "wrist" if name == "wrist" else "front"
        camera = SyntheticCamera(SyntheticCameraConfig(fps=fps, width=width, height=height, view=view),
                                 lambda: np.asarray(home_rad), Nova2Kinematics())  # fmt: skip
        frame, what = camera.read(), "synthetic (rendered as the mock renders it)"
    else:
        if source.startswith("/dev/") and not os.path.exists(source):
            return Check(label, False, f"{source} does not exist")
        import cv2

        cap = cv2.VideoCapture(source)
        try:
            if not cap.isOpened():
                return Check(label, False, f"{source} does not open")
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
            cap.set(cv2.CAP_PROP_FPS, fps)
            ok, frame = cap.read()
        finally:
            cap.release()
        if not ok or frame is None:
            return Check(label, False, f"{source} opens but delivers no frame")
        what = source
    got_w, got_h = frame.shape[1], frame.shape[0]
    if (got_w, got_h) != (width, height):
        return Check(label, False, f"{what} delivers {got_w}x{got_h}, the config says {width}x{height}")
    return Check(label, True, f"{what} delivers {got_w}x{got_h} as configured")


def _no_robot_hint(r: RobotConfig) -> str:
    if r.address in ("127.0.0.1", "localhost"):
        return " (nothing runs there: start `nova-uad mock` in another terminal, or use `nova-uad doctor --mock`)"
    return ""


def check_dashboard(r: RobotConfig, timeout_s: float) -> list[Check]:
    """RobotMode() and GetErrorID(): the robot mode and its alarms, or why the dashboard does not answer."""
    from drivers.dobot import protocol as p
    from drivers.dobot.dashboard import ConnectionLostError, DashboardClient, ReplyTimeoutError

    label, where = "robot dashboard", f"{r.address}:{r.dashboard_port}"
    client = DashboardClient(r.address, r.dashboard_port, timeout_s, timeout_s)
    try:
        client.connect()
    except ConnectionLostError as exc:
        return [Check(label, False, f"{exc}{_no_robot_hint(r)}")]
    try:
        mode = int(client.request("RobotMode()").values[0])
        alarms = client.request("GetErrorID()").values[0]
    except ConnectionLostError:
        return [Check(label, False, f"{where} accepted the connection, then closed it without replying: the "
                      "dashboard takes one client at a time; is DobotStudio, another nova-uad or a script "
                      "connected?")]  # fmt: skip
    except ReplyTimeoutError:
        return [Check(label, False, f"{where} accepted the connection but did not answer RobotMode() within "
                      f"{timeout_s} s: not a Dobot dashboard, or the port is held by another client")]  # fmt: skip
    except p.NotTcpModeError:
        return [Check(label, False, f"{where}: the controller is not in TCP/IP mode (switch it in DobotStudio)")]
    except (p.ProtocolError, p.DobotError, IndexError, TypeError, ValueError) as exc:
        return [Check(label, False, f"{where}: the reply to RobotMode() or GetErrorID() does not parse: {exc}")]
    finally:
        client.close()
    name = p.MODE_NAMES.get(mode, f"UNKNOWN({mode})")
    controller = [a for a in (alarms[0] if alarms and isinstance(alarms[0], list) else [])]
    servos = [f"J{i}: {a}" for i, a in enumerate(alarms[1:], 1) if isinstance(a, list) and a]
    in_error = mode in (p.MODE_ERROR, p.MODE_COLLISION) or bool(controller) or bool(servos)
    error_detail = (f"alarms: controller {controller}, {', '.join(servos) or 'servos none'}" if in_error
                    else "no alarms")  # fmt: skip
    return [
        Check(label, True, f"{where} answers RobotMode() -> {mode} {name}; firmware not readable read-only "
                           f"(robot.firmware {r.firmware}; `nova-uad bringup` measures the smallest ServoJ t)"),
        Check("robot error state", not in_error, f"mode {name}, {error_detail}" + (
            "; clear it on the teach pendant or with ClearError()" if in_error else "")),
    ]  # fmt: skip


def check_feedback(r: RobotConfig, timeout_s: float) -> Check:
    """One valid packet (size, test value) from a Nova 2 (robot type 101), with its mode and E-stop state."""
    from drivers.dobot import protocol as p
    from drivers.dobot.arm import state_from_packet
    from drivers.dobot.feedback import FeedbackClient

    label, where = "robot feedback", f"{r.address}:{r.feedback_port}"
    client = FeedbackClient(r.address, r.feedback_port, connect_timeout_s=timeout_s)
    try:
        client.start()
    except ConnectionError as exc:
        return Check(label, False, f"{exc}{_no_robot_hint(r)}")
    try:
        record = client.wait_for_packet(timeout_s)
    except (TimeoutError, ConnectionError) as exc:
        invalid = f" ({client.invalid_packets} invalid packets)" if client.invalid_packets else ""
        return Check(label, False, f"{where} connected but sent no valid 1440-byte packet: {exc}{invalid}")
    finally:
        client.stop()
    robot_type = int(record["CRRobotType"])
    if robot_type != p.NOVA2_ROBOT_TYPE:
        return Check(label, False, f"{where}: valid packet, robot type {robot_type}, expected "
                     f"Nova 2 ({p.NOVA2_ROBOT_TYPE})")  # fmt: skip
    state = state_from_packet(record, time.monotonic_ns())
    return Check(label, True, f"{where}: valid packet, robot type {robot_type} (Nova 2), mode {state.mode_name}, "
                              f"{'enabled' if state.enabled else 'not enabled'}, "
                              f"E-stop {'ACTIVE' if state.estop else 'released'}")  # fmt: skip


def check_port(label: str, host: str, port: int, timeout_s: float) -> Check:
    """A TCP connect only (the V3 motion port, to which doctor sends nothing)."""
    start = time.monotonic()
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:
        reason = "timed out" if isinstance(exc, TimeoutError) else (exc.strerror or str(exc))
        return Check(label, False, f"{host}:{port} {reason} after {time.monotonic() - start:.2f} s")
    return Check(label, True, f"{host}:{port} accepts a connection (nothing is sent to the motion port)")


def check_disk(path: Path) -> Check:
    probe = path
    while not probe.exists():
        probe = probe.parent
    free = shutil.disk_usage(probe).free
    ok = free >= DOCTOR_FREE_DISK_BYTES
    return Check(
        "disk", ok, f"{free / 1024**3:.1f} GiB free under {path} (needs {DOCTOR_FREE_DISK_BYTES / 1024**3:.0f} GiB)"
    )


def check_realtime() -> Check:
    """Whether SCHED_FIFO would be granted, tried on a throw-away thread (Linux applies it per thread)."""
    result: list[str] = []

    def attempt():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(RT_PRIORITY))
            result.append("")
        except (PermissionError, OSError, AttributeError) as exc:
            result.append(str(exc) or type(exc).__name__)

    thread = threading.Thread(target=attempt, name="doctor-rt-probe")
    thread.start()
    thread.join()
    if result and not result[0]:
        return Check("real-time scheduling", True, "SCHED_FIFO granted", required=False)
    return Check("real-time scheduling", False, f"SCHED_FIFO not granted ({result[0] if result else 'no result'}): "
                 "the controller runs without it, with more jitter; deploy/robot-pc/README.md sets the limits",
                 required=False)  # fmt: skip


def check_calibration(cfg: Config) -> Check:
    reason = calibration_refusal(cfg)
    if reason:
        return Check("calibration", False, reason)
    s = cfg.safety
    needed = "required, from this arm's calibration" if s.require_calibration else "not required by this config"
    return Check("calibration", True, f"tool offset and workspace box {needed}; speed_scale {s.speed_scale}")


def run_checks(cfg: Config, timeout_s: float = 1.0) -> list[Check]:
    r = cfg.robot
    checks = [check_python(), check_torch(cfg.policy.device), check_lerobot()]
    checks += [check_checkpoint(cfg.policy), check_tokenizer(cfg.policy), check_can(cfg.gripper)]
    checks += [check_camera(c.name, c.source, c.width, c.height, c.fps, r.home_joints_rad) for c in cfg.cameras]
    checks += check_dashboard(r, timeout_s)
    checks.append(check_feedback(r, timeout_s))
    if r.firmware == "v3":
        checks.append(check_port("robot motion (V3)", r.address, r.motion_port, timeout_s))
    checks += check_canopen_gripper(cfg.gripper, timeout_s)
    checks.append(check_disk(cfg.logging.runs_path()))
    checks.append(check_realtime())
    checks.append(check_calibration(cfg))
    return checks


@contextlib.contextmanager
def robot_under_check(cfg: Config, mock: bool):
    """(config, None) as given, or (config pointed at a mock controller started for the check, its process)."""
    if not mock:
        yield cfg, None
        return
    from drivers.mock.controller import MockSettings
    from drivers.mock.process import MockProcess

    settings = MockSettings(firmware=cfg.robot.firmware, initial_joints_rad=tuple(cfg.robot.home_joints_rad))
    with MockProcess(settings) as m:
        robot = dataclasses.replace(
            cfg.robot,
            address="127.0.0.1",
            dashboard_port=m.dashboard_port,
            feedback_port=m.feedback_port,
            motion_port=m.motion_port or cfg.robot.motion_port,
        )
        yield dataclasses.replace(cfg, robot=robot), m  # fmt: skip


def run_doctor(cfg: Config, mock: bool, timeout_s: float, out=print) -> int:
    failed = 0
    with robot_under_check(cfg, mock) as (checked, _):
        if mock:
            out(f"mock controller started on 127.0.0.1:{checked.robot.dashboard_port} (dashboard) and "
                f":{checked.robot.feedback_port} (feedback)")  # fmt: skip
        for check in run_checks(checked, timeout_s):
            word = "PASS" if check.ok else ("FAIL" if check.required else "WARN")
            out(f"{word}  {check.name}: {check.detail}")
            failed += not check.ok and check.required
    out(f"{failed} check(s) failed" if failed else "all checks passed")
    return 1 if failed else 0
