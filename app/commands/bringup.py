"""`nova-uad bringup`: a guided first session on a new arm, settling what the reference leaves unverified.

One step at a time, each confirmed by the operator before it starts, at reduced speed:

1. identity: the robot type from the feedback packet (101 = Nova 2) and ``RobotMode()`` read back;
2. E-stop: the operator presses it and releases it, and the app must see both through
   SafetyState bit 0 (active-low in the reference): that settles the bit's polarity;
3. drag button: pressed and released, seen in the feedback's DragButtonSignal (byte 1032); how
   long it stays high tells a level from a pulse;
4. joints: a ServoJ move of JOINT_STEP_DEG on each joint in turn through ``move_to_joints`` at
   BRINGUP_SPEED_FRACTION of the configured limits, the measured joints against the commanded;
5. ServoJ ``t``: SERVOJ_T_CANDIDATES_S from the documented range downward, each sent once as a
   hold at the measured joints; the smallest one the controller accepts is kept;
6. gripper: open and close, with the status frames it answers.

The result is the bring-up record ``<calibration dir>/<robot.id>.bringup.yaml``, written
atomically; ``run`` on a real arm warns while there is none (or it did not pass). With ``--mock``
the simulator plays the operator (it presses the E-stop and the drag button) and nothing is asked.
"""

from __future__ import annotations

import contextlib
import threading
import time
from datetime import UTC, datetime
from importlib.metadata import version
from pathlib import Path

import numpy as np
import yaml

from app.config import CONFIG_DIR, MIN_SERVO_PERIOD_S, Config
from app.errors import UserError

JOINT_STEP_DEG = 2.0
JOINT_TOLERANCE_DEG = 0.2  # measured against commanded after settling
BRINGUP_SPEED_FRACTION = 0.1  # of the configured velocity, acceleration and jerk limits
SETTLE_S = 0.5
SERVOJ_T_CANDIDATES_S = (0.1, 0.05, 0.03, 0.02, 0.016, 0.012, 0.008, 0.004)  # reference: [0.02 | 0.004, 3600]
OPERATOR_TIMEOUT_S = 60.0  # for a press the operator was asked to make
MOCK_TIMEOUT_S = 5.0
MOCK_BUTTON_HOLD_S = 1.0  # the simulated hand holds the drag button as the instruction asks
GRIPPER_TIMEOUT_S = 5.0


def bringup_record_path(robot_id: str, calibration_dir: str | Path | None = None) -> Path:
    """Where the bring-up record of a robot lives: beside its calibration overlay."""
    return Path(calibration_dir or CONFIG_DIR / "calibration") / f"{robot_id}.bringup.yaml"


def bringup_passed(robot_id: str, calibration_dir: str | Path | None = None) -> bool:
    path = bringup_record_path(robot_id, calibration_dir)
    if not path.exists():
        return False
    with contextlib.suppress(yaml.YAMLError, AttributeError):
        return bool(yaml.safe_load(path.read_text()).get("passed"))
    return False


class StepFailed(Exception):
    """A bring-up step saw something other than what the app relies on."""


class Guide:
    """The operator's side: a prompt before each step and each physical action; the mock's hands with --mock."""

    def __init__(self, mock_process=None, say=print):
        self.mock = mock_process
        self.say = say
        self.timeout_s = MOCK_TIMEOUT_S if mock_process is not None else OPERATOR_TIMEOUT_S
        if mock_process is None:
            from app.commands.console import Operator

            self._operator = Operator(interactive=True)

    def confirm(self, text: str) -> None:
        self.say(text)
        if self.mock is None:
            answer = self._operator.ask("  Enter to go on, q to stop here: ")
            if answer.lower() == "q":
                raise UserError("bring-up stopped by the operator; no record written")

    def act(self, instruction: str, on_mock) -> None:
        """Ask the operator to do something physical; on the mock, do it."""
        self.say(f"  -> {instruction}")
        if self.mock is not None:
            on_mock()


def _record(arm):
    record, _ = arm.feedback.latest()
    if record is None:
        raise StepFailed("no feedback packet")
    return record


def _wait_for(arm, predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        record = _record(arm)
        if predicate(record):
            return record
        time.sleep(0.01)
    raise StepFailed(f"did not see {what} within {timeout_s:.0f} s")


def _estop_active(record) -> bool:
    from drivers.dobot import protocol as p

    return not (int(record["SafetyState"]) >> p.SAFETY_ESTOP_BIT) & 1  # active-low, as the driver reads it


def _ready(arm, cfg: Config) -> None:
    """Alarms cleared and the arm enabled with its payload (after an E-stop, a drag)."""
    from drivers.dobot import protocol as p

    try:
        arm.clear_error()
    except p.EmergencyStopError:
        arm.emergency_stop(False)
        arm.clear_error()
    arm.enable(cfg.robot.payload.mass_kg, cfg.robot.payload.center_of_mass_m)
    _wait_for(arm, lambda r: bool(r["EnableStatus"]) and not r["ErrorStatus"], MOCK_TIMEOUT_S, "the arm enabled")


def step_identity(arm, cfg: Config, guide: Guide) -> dict:
    from drivers.dobot import protocol as p

    robot_type = int(_record(arm)["CRRobotType"])
    mode = arm.robot_mode()
    guide.say(f"  robot type {robot_type} ({'Nova 2' if robot_type == p.NOVA2_ROBOT_TYPE else 'NOT a Nova 2'}), "
              f"RobotMode() {mode} {p.MODE_NAMES.get(mode, '?')}")  # fmt: skip
    if robot_type != p.NOVA2_ROBOT_TYPE:
        raise StepFailed(f"robot type {robot_type}, expected {p.NOVA2_ROBOT_TYPE}")
    return {"robot_type": robot_type, "robot_mode": mode, "robot_mode_name": p.MODE_NAMES.get(mode, "?")}


def step_estop(arm, cfg: Config, guide: Guide) -> dict:
    before = _record(arm)
    if _estop_active(before):
        raise StepFailed(f"the E-stop reads active before the press (SafetyState {int(before['SafetyState']):#04x}): "
                         "release it, or the bit's polarity is the other way round")  # fmt: skip
    guide.act("press the E-stop now", lambda: guide.mock.call("press_estop", True))
    pressed = _wait_for(arm, _estop_active, guide.timeout_s, "the E-stop pressed (SafetyState bit 0 cleared)")
    guide.act("release the E-stop now", lambda: guide.mock.call("press_estop", False))
    released = _wait_for(arm, lambda r: not _estop_active(r), guide.timeout_s, "the E-stop released")
    _ready(arm, cfg)
    result = {"seen_pressed": True, "seen_released": True, "polarity": "active-low (bit 0 cleared while pressed)",
              "safety_state_pressed": int(pressed["SafetyState"]),
              "safety_state_released": int(released["SafetyState"]),
              "mode_while_pressed": int(pressed["RobotMode"])}  # fmt: skip
    guide.say(f"  seen pressed (SafetyState {result['safety_state_pressed']:#04x}) and released "
              f"({result['safety_state_released']:#04x}): bit 0 is active-low as the app reads it")  # fmt: skip
    return result


def step_drag_button(arm, cfg: Config, guide: Guide) -> dict:
    if guide.mock is not None:
        from drivers.mock.controller import MockController

        if not hasattr(MockController, "set_button"):
            guide.say("  not checked: this mock has no arm buttons")
            return {"checked": False, "why": "the mock has no arm buttons"}

    def hold_and_release():  # the simulated hand, in the background: a real one holds while the app watches
        guide.mock.call("set_button", "drag", True)
        time.sleep(MOCK_BUTTON_HOLD_S)
        guide.mock.call("set_button", "drag", False)

    hand = threading.Thread(target=hold_and_release, name="mock-hand", daemon=True)
    guide.act("press the drag button on the arm's end, hold it about a second, release it (hold the arm: it may "
              "become hand-guided)", hand.start)  # fmt: skip
    try:
        _wait_for(arm, lambda r: int(r["DragButtonSignal"]) == 1, guide.timeout_s,
                  "the drag button pressed (byte 1032)")  # fmt: skip
        high_since = time.monotonic()
        drag_mode = False
        deadline = high_since + guide.timeout_s
        while int((record := _record(arm))["DragButtonSignal"]) == 1:
            drag_mode |= bool(record["DragStatus"])
            if time.monotonic() > deadline:
                raise StepFailed("the drag button signal did not go back to 0")
            time.sleep(0.005)
        high_s = time.monotonic() - high_since
    finally:
        if hand.ident is not None:
            hand.join()  # the mock's connection is free again before anything else calls it
    kind = "a level (high while held)" if high_s > 0.1 else "a pulse"
    if drag_mode or bool(_record(arm)["DragStatus"]):
        arm.stop_drag()
    _ready(arm, cfg)
    guide.say(f"  seen pressed and released; the signal stayed high {high_s:.2f} s: {kind}")
    return {"checked": True, "seen_pressed": True, "seen_released": True, "high_s": round(high_s, 3),
            "signal": "level" if high_s > 0.1 else "pulse", "entered_drag_mode": drag_mode}  # fmt: skip


def step_joint_moves(arm, cfg: Config, guide: Guide) -> dict:
    from app.control.kinematics import Nova2Kinematics
    from app.control.safety import SafetyViolation
    from app.control.setup_moves import move_paced

    r = cfg.robot
    kinematics = Nova2Kinematics(r.tool_offset, r.joint_limits_rad)
    lag = TrackingLag(r.servo_period_s)

    def move(goal):
        lag.restart()
        try:
            move_paced(cfg, arm, kinematics, goal, BRINGUP_SPEED_FRACTION, lambda q: lag.sample(q, arm.state().q_rad))
        except (SafetyViolation, RuntimeError, ConnectionError) as exc:  # also a refused ServoJ or a lagging queue
            with contextlib.suppress(Exception):
                arm.stop()
            raise StepFailed(f"move stopped: {exc}") from None
        time.sleep(SETTLE_S)

    moves = []
    start = arm.state().q_rad
    for joint in range(6):
        goal = start.copy()
        goal[joint] += np.radians(JOINT_STEP_DEG)
        move(goal)
        measured = arm.state().q_rad
        error_deg = float(np.max(np.abs(np.degrees(measured - goal))))
        moved_deg = float(np.degrees(measured[joint] - start[joint]))
        move(start)
        moves.append({"joint": joint + 1, "commanded_deg": JOINT_STEP_DEG, "measured_deg": round(moved_deg, 4),
                      "max_error_deg": round(error_deg, 4)})  # fmt: skip
        guide.say(f"  J{joint + 1}: commanded +{JOINT_STEP_DEG:.1f} deg, measured {moved_deg:+.3f} deg, "
                  f"largest joint error {error_deg:.3f} deg")  # fmt: skip
    worst = max(m["max_error_deg"] for m in moves)
    if worst > JOINT_TOLERANCE_DEG:
        raise StepFailed(f"a joint ended {worst:.3f} deg from its command (tolerance {JOINT_TOLERANCE_DEG} deg)")
    measured = lag.seconds()
    configured = cfg.safety.tracking_lag_s
    guide.say(f"  tracking lag: the measured joints trail the last ServoJ sent by {measured * 1e3:.1f} ms times the "
              f"commanded speed (safety.tracking_lag_s {configured} s)")  # fmt: skip
    if measured > configured:
        guide.say(f"  set safety.tracking_lag_s: {measured:.3f} in your config: the tracking limit grows with it")
    return {"speed_fraction": BRINGUP_SPEED_FRACTION, "moves": moves, "tracking_lag_s": round(measured, 4),
            "configured_tracking_lag_s": configured}  # fmt: skip


class TrackingLag:
    """How long the measured joints trail the commands: the least-squares fit of e = lag x v over every joint of
    every ServoJ, e the measured joints' distance behind the last command sent, v that command's velocity, as
    the servo loop's tracking check sees them just before it sends the next one."""

    MOVING_RAD_S = 0.01  # slower joints say nothing about the lag

    def __init__(self, servo_period_s: float):
        self.servo_period_s = servo_period_s
        self._error_velocity = self._velocity_squared = 0.0
        self.restart()

    def restart(self) -> None:
        """A new move: its first ServoJ has no velocity to compare with."""
        self._last = self._before = None

    def sample(self, q_next: np.ndarray, q_measured: np.ndarray) -> None:
        if self._last is not None and self._before is not None:
            velocity = (self._last - self._before) / self.servo_period_s
            moving = np.abs(velocity) > self.MOVING_RAD_S
            error = (self._last - np.asarray(q_measured))[moving]
            self._error_velocity += float(error @ velocity[moving])
            self._velocity_squared += float(velocity[moving] @ velocity[moving])
        self._last, self._before = np.asarray(q_next, dtype=float), self._last

    def seconds(self) -> float:
        if self._velocity_squared == 0.0:
            raise StepFailed("no joint moved: the tracking lag cannot be measured")
        return max(0.0, self._error_velocity / self._velocity_squared)


def step_servoj_t(arm, cfg: Config, guide: Guide) -> dict:
    from drivers.dobot import protocol as p

    r = cfg.robot
    tried, smallest = {}, None
    for t in SERVOJ_T_CANDIDATES_S:
        q = arm.state().q_rad  # a hold at the measured joints: nothing moves
        try:
            arm.motion.request(p.servo_j(q, t, r.servoj_aheadtime, r.servoj_gain, r.firmware))
        except p.DobotError as exc:
            tried[t] = f"refused ({exc.code})"
            break
        tried[t] = "accepted"
        smallest = t
        time.sleep(t + 0.05)  # let the queued hold finish before the next one
    guide.say("  " + ", ".join(f"t={t:g} s {what}" for t, what in tried.items()))
    if smallest is None:
        raise StepFailed(f"the controller refused ServoJ even at t={SERVOJ_T_CANDIDATES_S[0]} s")
    result = {"smallest_t_s": smallest, "tried": {str(t): what for t, what in tried.items()},
              "configured_servo_period_s": r.servo_period_s, "configured_firmware": r.firmware,
              "firmware_minimum_s": MIN_SERVO_PERIOD_S[r.firmware]}  # fmt: skip
    if r.servo_period_s < smallest:
        raise StepFailed(f"robot.servo_period_s {r.servo_period_s} s is below the smallest ServoJ t the controller "
                         f"accepts ({smallest} s): set robot.firmware to match the controller")  # fmt: skip
    guide.say(f"  smallest accepted t: {smallest} s (robot.servo_period_s {r.servo_period_s} s fits)")
    return result


def step_gripper(arm, cfg: Config, guide: Guide) -> dict:
    g = cfg.gripper
    if g.kind == "none":
        guide.say("  no gripper configured (gripper.kind none)")
        return {"checked": False, "why": "gripper.kind none"}
    if g.kind == "tool_do":
        from drivers.gripper.tool_do import ToolDoGripper

        gripper = ToolDoGripper(arm, g.tool_do_index)
        for position, word in ((1.0, "open"), (0.0, "close"), (1.0, "open")):
            gripper.move(position)
            time.sleep(1.0)
            guide.confirm(f"  the gripper should {word} now (tool DO {g.tool_do_index}; no status frames on tool DO)")
        return {"checked": True, "kind": "tool_do", "status_frames": False}
    from app.runtime.gripper_factory import start_simulated_node
    from drivers.gripper.base import GripperFault, GripperSetupError, GripperTimeout
    from drivers.gripper.cia402 import Cia402Gripper

    simulated = start_simulated_node(g) if g.can_interface == "virtual" else None
    try:
        try:
            gripper = Cia402Gripper(g)
        except (GripperSetupError, GripperTimeout, GripperFault) as exc:
            raise StepFailed(str(exc)) from None
        try:
            gripper.enable()
            frames = []
            for target, word in ((1.0, "open"), (0.0, "close"), (1.0, "open")):
                gripper.move(target)
                deadline = time.monotonic() + GRIPPER_TIMEOUT_S
                while (status := gripper.status()).moving and time.monotonic() < deadline:
                    frames.append(status)
                    time.sleep(0.05)
                frames.append(status)
                guide.say(f"  {word}: status position {status.position:.2f}, force {status.force:.2f}, "
                          f"{status.state}, {'still moving' if status.moving else 'at rest'}")  # fmt: skip
                if status.moving or abs(status.position - target) > 0.05:
                    raise StepFailed(f"the gripper did not {word}: status position {status.position:.2f}")
        except (GripperTimeout, GripperFault, GripperSetupError) as exc:
            raise StepFailed(str(exc)) from None
        finally:
            gripper.close()
    finally:
        if simulated is not None:
            simulated.stop()
    return {"checked": True, "kind": "canopen", "node_id": g.node_id, "status_updates": len(frames)}


STEPS = (
    ("identity", "Read back the robot type and mode.", step_identity),
    ("estop", "E-stop: you will press it, then release it; the app must see both.", step_estop),
    ("drag_button", "Drag button: you will press and release it.", step_drag_button),
    ("joint_moves", f"Joints: each moves +{JOINT_STEP_DEG:g} deg and back at {BRINGUP_SPEED_FRACTION:.0%} speed; keep "
                    "clear, a hand on the E-stop.", step_joint_moves),
    ("servoj_t", "ServoJ t: holds at the current joints with t from 0.1 s down; nothing moves.", step_servoj_t),
    ("gripper", "Gripper: it opens, closes and opens again.", step_gripper),
)  # fmt: skip


def run_bringup(cfg: Config, args, say=print) -> int:
    from app.commands.doctor import robot_under_check
    from drivers.dobot.arm import NovaArm

    record = {"robot_id": cfg.robot.id, "date": datetime.now(UTC).isoformat(timespec="seconds"),
              "version": version("nova-uad"), "mock": bool(args.mock), "steps": {}}  # fmt: skip
    with robot_under_check(cfg, args.mock) as (run_cfg, mock_process):
        guide = Guide(mock_process, say)
        record["address"] = run_cfg.robot.address
        arm = NovaArm(run_cfg.robot, cfg.safety.feedback_stale_s, cfg.safety.max_queue_lag)
        arm.connect()
        try:
            _ready(arm, run_cfg)
            for number, (name, text, step) in enumerate(STEPS, 1):
                guide.confirm(f"\nstep {number}/{len(STEPS)}: {text}")
                try:
                    record["steps"][name] = {"passed": True, **step(arm, run_cfg, guide)}
                except StepFailed as exc:  # later steps rely on this one (no motion before the E-stop is seen)
                    say(f"  FAILED: {exc}; the remaining steps are not run")
                    record["steps"][name] = {"passed": False, "why": str(exc)}
                    break
        finally:
            with contextlib.suppress(Exception):
                arm.stop()
            arm.close()
    record["passed"] = len(record["steps"]) == len(STEPS) and all(s["passed"] for s in record["steps"].values())
    path = bringup_record_path(cfg.robot.id, args.calibration_dir)
    _write(path, record)
    failed = [name for name, s in record["steps"].items() if not s["passed"]]
    say(f"\nbring-up {'passed' if record['passed'] else 'FAILED at ' + ', '.join(failed)}; wrote {path}")
    return 0 if record["passed"] else 1


def _write(path: Path, record: dict) -> None:
    from app.logging.records import write_atomic

    path.parent.mkdir(parents=True, exist_ok=True)
    header = f"# written by nova-uad bringup for robot {record['robot_id']}; `run` warns on a real arm without it\n"
    write_atomic(path, header + yaml.safe_dump(record, sort_keys=False))
