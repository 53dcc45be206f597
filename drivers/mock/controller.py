"""A Dobot Nova 2 controller simulator that speaks the real TCP/IP protocol on loopback.

An independent model of the controller, built from ../shared/reference/dobot-nova2.md through the
mock's own tables (:mod:`drivers.mock.nova2_model`); it shares only the feedback packet's byte
layout with the application. It serves the dashboard port (one client at a time; V4: every
command, V3: motion commands on their own port) and the real-time feedback port (one 1440-byte
packet every 8 ms to every client), with the reference's grammar, error codes and robot modes, the
64-deep motion queue with CurrentCommandId, and a joint model:

- ServoJ targets are followed as the controller's "dynamic following" does: the reference moves
  linearly to each queued target over its ``t``; the joints follow the reference with a
  first-order tracking lag under joint speed and acceleration limits (a second-order model), so
  measured joints lag the commanded ones as on a real arm.
- A queued ServoJ whose implied joint speed (distance to the previous target over ``t``) exceeds
  the joint speed limit raises an alarm when it reaches the head of the queue, after its reply:
  mode 9 in the feedback, the arm brakes to rest, motion is refused until ClearError and
  EnableRobot. The target is never executed as commanded. ``alarms()`` counts them.
- Stop(), an alarm, an E-stop or a protective stop brake the joints at the acceleration limit.

The speed and acceleration limits and the tracking lag are the mock's own settings; the reference
marks the arm's speed limits unverified and gives no acceleration limits, so the defaults in
:class:`MockSettings` are stand-ins, and nothing in the application reads them. Every command's
arrival is timestamped (``time.monotonic_ns()`` in the mock's process) for tests and benches.
Faults are injected through the methods under "Fault injection".
"""

from __future__ import annotations

import socket
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field, fields

import numpy as np

from drivers.dobot.protocol import FEEDBACK_DTYPE
from drivers.mock import nova2_model as m

PACKET_SIZE = FEEDBACK_DTYPE.itemsize
QUEUE_DEPTH = 64
# In an error or E-stop state only these are accepted (reference).
ALLOWED_IN_ERROR = {"clearerror", "geterrorid", "emergencystop", "stop", "robotmode"}
MOTION_COMMANDS = {"servoj", "movj"}
IDLE_AFTER_S = 0.1  # RUNNING falls back to ENABLE this long after the queue empties
COLLISION_ALARM = 117
OVERSPEED_ALARM = 25  # the mock's id for "joint speed over limit"; Dobot's own number is not in the reference
PHYSICS_SUBSTEP_S = 0.002
MAX_PHYSICS_STEP_S = 0.05  # longer stalls of the mock process itself are not caught up
# Linux's SO_TIMESTAMPNS (= its SCM_TIMESTAMPNS; Python does not name it): the kernel stamps each
# received segment, so arrival times do not carry this process's own scheduling and GIL delays.
SO_TIMESTAMPNS = 35
ARRIVALS_KEPT = 200_000  # ~25 minutes of ServoJ at 8 ms
MOTION_LOG_KEPT = 30_000  # the joints at every physics step, ~4 minutes at 8 ms


@dataclass
class MockSettings:
    host: str = "127.0.0.1"
    dashboard_port: int = 0  # 0: any free port
    feedback_port: int = 0
    motion_port: int = 0  # V3 only
    firmware: str = "v4.6"
    tcp_mode: bool = True
    feedback_period_s: float = 0.008
    # The arm's own limits. Unverified: the reference marks Dobot's joint speeds unverified and gives
    # no acceleration limits; these stand-ins sit above the app's conservative defaults.
    max_velocity_rad_s: tuple = (3.14,) * 6
    max_acceleration_rad_s2: tuple = (30.0,) * 6
    tracking_lag_s: float = 0.01  # first-order lag of the joints behind the controller's reference
    initial_joints_rad: tuple = (0.0, 0.0, -1.5707963267948966, 0.0, 1.5707963267948966, 0.0)
    powered_on: bool = True
    # SCHED_FIFO priority of the mock's process (MockProcess) in benches, so that a real controller's
    # timely replies are what the app is measured against; 0: normal scheduling, as in tests.
    realtime_priority: int = 0
    joint_limits_rad: list = field(default_factory=lambda: m.JOINT_LIMITS_RAD.tolist())
    # A scripted hand that moves the arm each time it enters drag mode (None: nobody touches the arm).
    hand: HandScript | None = None


@dataclass
class HandScript:
    """A demonstrator's hand, played each time the arm enters drag mode (StartDrag or the drag button).

    After ``delay_s`` the tool moves by ``translation_m`` along the base axes and turns by
    ``rotation_rad`` about its own z axis, over ``duration_s`` on a minimum-jerk profile (the tool
    is ``tool_offset_m`` from the flange, in the flange frame); the joints follow a path the mock
    computes from its own DH model. The jaw button is held for ``press_hold_s`` at each time in
    ``jaw_presses_s`` (seconds since drag mode began).
    """

    translation_m: tuple = (0.10, 0.0, 0.0)
    rotation_rad: float = 0.2
    duration_s: float = 2.0
    delay_s: float = 0.3
    jaw_presses_s: tuple = ()
    press_hold_s: float = 0.15
    tool_offset_m: tuple = (0.0, 0.0, 0.0)


# The demonstrator of `nova-uad mock --scripted-hand` and `nova-uad record --mock`: the tool +0.10 m along base x
# and +0.2 rad about its z axis, the jaw button pressed twice (the gripper closes, then opens again).
DEMONSTRATOR = HandScript(translation_m=(0.10, 0.0, 0.0), rotation_rad=0.2, duration_s=4.0, delay_s=0.3,
                          jaw_presses_s=(0.5, 3.5))  # fmt: skip


@dataclass
class _Motion:
    id: int
    target: np.ndarray
    duration_s: float  # ServoJ: its t; MovJ: 0 (done on arrival)
    speed_fraction: float = 1.0
    elapsed_s: float = 0.0
    start: np.ndarray | None = None  # the reference when it reached the head of the queue


class MockController:
    def __init__(self, settings: MockSettings | None = None):
        self.settings = settings or MockSettings()
        s = self.settings
        self.limits = np.asarray(s.joint_limits_rad, dtype=float)
        self.vmax = np.asarray(s.max_velocity_rad_s, dtype=float)
        self.amax = np.asarray(s.max_acceleration_rad_s2, dtype=float)
        self._lock = threading.RLock()
        self.q = np.asarray(s.initial_joints_rad, dtype=float).copy()
        self.qd = np.zeros(6)
        self.reference = self.q.copy()  # the controller's interpolated target (QTarget)
        self.braking = False
        self.mode = m.DISABLED if s.powered_on else m.POWEROFF
        self.error_ids: list[int] = []
        self.estop = False
        self.protective_stop = False
        self.collision = False
        self.buttons = dict.fromkeys(m.BUTTONS, 0)
        self.enabled_load: tuple = ()
        self.tool_do: dict[int, int] = {}
        self.speed_factor = 100
        self.queue: deque[_Motion] = deque()
        self.next_command_id = 0
        self.current_command_id = 0
        self.commands_received: list[str] = []
        self._arrivals: deque[tuple[int, str]] = deque(maxlen=ARRIVALS_KEPT)
        self._motion_log: deque[tuple[int, list, list]] = deque(maxlen=MOTION_LOG_KEPT)
        self._alarms: list[dict] = []
        self._idle_since: float | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._servers: dict[str, socket.socket] = {}
        self._dashboard_clients: dict[str, socket.socket | None] = {"dashboard": None, "motion": None}
        self._feedback_clients: list[socket.socket] = []
        # fault state
        self._stall_feedback = False
        self._corrupt_packets = 0
        self._truncate_packets = 0
        self._wrong_size_packets = 0
        self._reply_delay_s = 0.0
        self._duplicate_replies = 0
        self._queue_full = False
        self._queue_lag = False
        self._not_running = False
        self._down_until = 0.0
        # the scripted hand (drag mode)
        self._hand_started: float | None = None  # monotonic time drag mode began
        self._hand_path: tuple[np.ndarray, np.ndarray] | None = None  # (s, joints) planned from the start joints
        self._hand_moves_at = 0.0
        self._hand_generation = 0

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> MockController:
        s = self.settings
        self._servers["dashboard"] = self._listen(s.dashboard_port)
        self._servers["feedback"] = self._listen(s.feedback_port)
        if s.firmware == "v3":
            self._servers["motion"] = self._listen(s.motion_port)
        for name in ("dashboard", "motion"):
            if name in self._servers:
                self._spawn(self._accept_dashboard, name)
        self._spawn(self._accept_feedback)
        self._spawn(self._physics_and_feedback)
        return self

    def _listen(self, port: int) -> socket.socket:
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind((self.settings.host, port))
        srv.listen(4)
        srv.settimeout(0.1)
        return srv

    def _spawn(self, target, *args) -> None:
        t = threading.Thread(target=target, args=args, daemon=True, name=f"mock-{target.__name__}")
        t.start()
        self._threads.append(t)

    def stop(self) -> None:
        self._stop.set()
        for srv in self._servers.values():
            srv.close()
        self.drop_dashboard()
        self.drop_feedback()
        for t in self._threads:
            t.join(timeout=2)

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    @property
    def dashboard_port(self) -> int:
        return self._servers["dashboard"].getsockname()[1]

    @property
    def feedback_port(self) -> int:
        return self._servers["feedback"].getsockname()[1]

    @property
    def motion_port(self) -> int:
        return self._servers["motion"].getsockname()[1] if "motion" in self._servers else 0

    # ---------------------------------------------------------------- what tests and benches read
    def snapshot(self, commands: int = 50) -> dict:
        """Mode, joints, reference, speed, queue, alarms and the last commands received."""
        with self._lock:
            return {
                "mode": self.mode,
                "q": self.q.tolist(),
                "reference": self.reference.tolist(),
                "speed_rad_s": float(np.abs(self.qd).max()),
                "queue": len(self.queue),
                "overspeed_alarms": sum(a["alarm"] == OVERSPEED_ALARM for a in self._alarms),
                "commands": list(self.commands_received[-commands:]),
            }

    def arrivals(self, name: str = "servoj", since_ns: int = 0) -> list[int]:
        """Arrival times (monotonic ns, this process) of every command ``name`` received since ``since_ns``."""
        key = name.lower()
        with self._lock:
            return [t for t, n in self._arrivals if n == key and t >= since_ns]

    def motion(self, since_ns: int = 0) -> list[tuple[int, list, list]]:
        """(time ns, joints rad, joint speeds rad/s) of the arm at each physics step since ``since_ns``."""
        with self._lock:
            return [entry for entry in self._motion_log if entry[0] >= since_ns]

    def alarms(self) -> list[dict]:
        """Every alarm the mock raised by itself (overspeed), with time, joint and implied speed."""
        with self._lock:
            return [dict(a) for a in self._alarms]

    # ---------------------------------------------------------------- fault injection
    def drop_dashboard(self) -> None:
        """Close the dashboard (and V3 motion) connection."""
        for name, conn in list(self._dashboard_clients.items()):
            if conn is not None:
                _close(conn)
                self._dashboard_clients[name] = None

    def drop_feedback(self) -> None:
        for conn in list(self._feedback_clients):
            _close(conn)
        self._feedback_clients.clear()

    def stall_feedback(self, stalled: bool = True) -> None:
        self._stall_feedback = stalled

    def corrupt_packets(self, count: int = 1) -> None:
        """The next ``count`` packets carry a wrong TestValue."""
        self._corrupt_packets = count

    def truncate_packets(self, count: int = 1) -> None:
        """The next ``count`` packets are cut short (the client must resynchronise)."""
        self._truncate_packets = count

    def wrong_message_size(self, count: int = 1) -> None:
        """The next ``count`` packets are 1440 bytes long but say another MessageSize."""
        self._wrong_size_packets = count

    def delay_replies(self, seconds: float) -> None:
        self._reply_delay_s = seconds

    def duplicate_replies(self, count: int = 1) -> None:
        """The next ``count`` replies are sent twice."""
        self._duplicate_replies = count

    def send_unsolicited_reply(self, text: str = "0,{},RobotMode();") -> None:
        """A reply line nobody asked for, on the dashboard connection now."""
        conn = self._dashboard_clients.get("dashboard")
        if conn is not None:
            try:
                conn.sendall(text.encode("ascii"))
            except OSError:
                pass

    def set_queue_full(self, full: bool = True) -> None:
        """Every queued motion command is answered -1."""
        self._queue_full = full

    @staticmethod
    def process_cpu_s() -> float:
        """CPU seconds of the process the mock runs in (the benches set the mock's share beside the app's)."""
        return time.process_time()

    def set_queue_lag(self, lagging: bool = True) -> None:
        """The queue stops advancing (CurrentCommandId falls behind)."""
        self._queue_lag = lagging

    def set_not_running(self, stuck: bool = True) -> None:
        """Enabled and without error, but the queue never starts: the mode stays ENABLE, nothing moves."""
        with self._lock:
            self._not_running = stuck
            if stuck and self.mode == m.RUNNING:
                self.mode = m.ENABLE

    def enter_error(self, alarm_id: int = 22) -> None:
        with self._lock:
            self.error_ids.append(alarm_id)
            self.mode = m.ERROR
            self._halt()

    def enter_collision(self) -> None:
        with self._lock:
            self.collision = True
            self.error_ids.append(COLLISION_ALARM)
            self.mode = m.COLLISION
            self._halt()

    def press_estop(self, pressed: bool = True) -> None:
        with self._lock:
            self.estop = pressed
            if pressed:
                self.mode = m.ERROR
                self._halt()

    def set_protective_stop(self, active: bool = True) -> None:
        """A protective stop (SafetyState bit 1 cleared): the arm brakes and motion is refused while it lasts."""
        with self._lock:
            self.protective_stop = active
            if active:
                self._halt()
                if self.mode == m.RUNNING:
                    self.mode = m.ENABLE

    def set_button(self, name: str, pressed: bool = True) -> None:
        """An end button (drag, enable, record, reappear, jaw) held or released; the drag button held
        while the arm is enabled and not in alarm puts it in drag mode, released takes it out."""
        if name not in self.buttons:
            raise ValueError(f"unknown button {name!r}; the arm has {', '.join(m.BUTTONS)}")
        with self._lock:
            self.buttons[name] = int(pressed)
            if name != "drag":
                return
            if pressed and self.mode in (m.ENABLE, m.RUNNING, m.PAUSE) and not self.estop:
                self._halt()
                self.mode = m.BACKDRIVE
                self._begin_drag()
            elif not pressed and self.mode == m.BACKDRIVE:
                self.mode = m.ENABLE
                self._end_drag()

    def reboot(self, down_s: float = 0.5) -> None:
        """A controller reboot: every connection dropped, nothing accepted for ``down_s``, then back
        disabled with command ids from zero and the queue empty."""
        with self._lock:
            self._down_until = time.monotonic() + down_s
            self.queue.clear()
            self.qd = np.zeros(6)
            self.reference = self.q.copy()
            self.braking = False
            self.mode = m.DISABLED
            self.error_ids.clear()
            self.collision = self.estop = self.protective_stop = False
            self.next_command_id = self.current_command_id = 0
        self.drop_dashboard()
        self.drop_feedback()

    def set_tcp_mode(self, tcp: bool) -> None:
        self.settings.tcp_mode = tcp

    def set_joints(self, q_rad) -> None:
        """Move the arm by hand. Disabled or in drag mode it stays where it is put. While the servo holds it
        (enabled, running, paused) it is a shove: the joints move, the controller's reference (QTarget) does
        not, and the servo pulls them back within its limits; a queued ServoJ still starts from the reference."""
        with self._lock:
            self.q = np.asarray(q_rad, dtype=float).copy()
            self.qd = np.zeros(6)
            if self.mode not in (m.ENABLE, m.RUNNING, m.PAUSE):
                self.reference = self.q.copy()

    def script_hand(self, script: HandScript | dict | None = None) -> None:
        """Let a scripted hand move the arm whenever it enters drag mode (None: no hand)."""
        if isinstance(script, dict):
            known = {f.name for f in fields(HandScript)}
            unknown = set(script) - known
            if unknown:
                raise ValueError(f"unknown hand script keys {sorted(unknown)}; known: {sorted(known)}")
            script = HandScript(**script)
        with self._lock:
            self.settings.hand = script
            if self.mode == m.BACKDRIVE:
                self._begin_drag()

    def _begin_drag(self) -> None:
        """Drag mode begins: no servo holds the joints; the scripted hand, if any, plans its path from here."""
        self._hand_generation += 1
        self._hand_started, self._hand_path = time.monotonic(), None
        if self.settings.hand is not None:
            threading.Thread(target=self._plan_hand, args=(self.q.copy(), self.settings.hand, self._hand_generation),
                             daemon=True, name="mock-hand-plan").start()  # fmt: skip

    def _end_drag(self) -> None:
        self._hand_generation += 1  # a path still being planned is dropped
        self._hand_started, self._hand_path = None, None
        self.buttons["jaw"] = 0
        self.reference = self.q.copy()  # the servo holds the arm where the hand left it
        self.qd = np.zeros(6)

    def _plan_hand(self, q0: np.ndarray, script: HandScript, generation: int) -> None:
        path = m.hand_path(q0, np.asarray(script.translation_m, dtype=float), script.rotation_rad,
                           np.asarray(script.tool_offset_m, dtype=float), self.limits)  # fmt: skip
        with self._lock:
            if generation == self._hand_generation:
                self._hand_path = path
                # the hand starts after its delay, and never before its path is ready (planning takes a moment)
                self._hand_moves_at = max(self._hand_started + script.delay_s, time.monotonic())

    def _hand_step(self, h: float) -> None:
        """In drag mode: the joints where the scripted hand has them now, the jaw button as the script holds it."""
        script = self.settings.hand
        if script is None or self._hand_started is None:
            self.qd = np.zeros(6)
            return
        elapsed = time.monotonic() - self._hand_started
        self.buttons["jaw"] = int(any(t <= elapsed < t + script.press_hold_s for t in script.jaw_presses_s))
        if self._hand_path is None:
            self.qd = np.zeros(6)
            return
        s_grid, q_grid = self._hand_path
        s = m.minimum_jerk((time.monotonic() - self._hand_moves_at) / script.duration_s)
        q = np.array([np.interp(s, s_grid, q_grid[:, j]) for j in range(6)])
        self.qd = (q - self.q) / h if h > 0 else np.zeros(6)
        self.q = q

    # ---------------------------------------------------------------- dashboard
    def _accept_dashboard(self, name: str) -> None:
        srv = self._servers[name]
        while not self._stop.is_set():
            try:
                conn, _ = srv.accept()
            except (TimeoutError, OSError):
                continue
            if self._dashboard_clients.get(name) is not None or time.monotonic() < self._down_until:
                _close(conn)  # one client at a time; nobody while rebooting
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._dashboard_clients[name] = conn
            self._spawn(self._serve_dashboard, name, conn)

    def _serve_dashboard(self, name: str, conn: socket.socket) -> None:
        buffer = ""
        conn.settimeout(0.2)
        try:
            kernel_stamps = True
            conn.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        except OSError:
            kernel_stamps = False
        try:
            while not self._stop.is_set():
                try:
                    data, arrived_ns = _receive(conn, kernel_stamps)
                except TimeoutError:
                    continue
                if not data:
                    break
                buffer += data.decode("ascii", errors="replace")
                while True:
                    end = m.command_end(buffer)
                    if end < 0:
                        break
                    command, buffer = buffer[: end + 1].strip(), buffer[end + 1 :].lstrip(" ;\r\n")
                    reply = self.handle(command, port=name, arrived_ns=arrived_ns).encode("ascii")
                    if self._reply_delay_s:
                        time.sleep(self._reply_delay_s)
                    if self._duplicate_replies > 0:
                        self._duplicate_replies -= 1
                        reply += reply
                    conn.sendall(reply)
        except OSError:
            pass
        finally:
            if self._dashboard_clients.get(name) is conn:
                self._dashboard_clients[name] = None
            _close(conn)

    def handle(self, command: str, port: str = "dashboard", arrived_ns: int | None = None) -> str:
        """The reply text to one command (``arrived_ns``: when it reached the socket, else now)."""
        arrived = arrived_ns or time.monotonic_ns()
        if not self.settings.tcp_mode:
            return m.NOT_TCP_MODE_TEXT
        try:
            name, args, kwargs = m.split_command(command)
        except m.MalformedCommand:
            return f"{m.UNKNOWN_COMMAND},{{}},{command};"
        key = name.lower()
        with self._lock:
            self._arrivals.append((arrived, key))
            self.commands_received.append(command)
            del self.commands_received[:-1000]  # bounded: a long stream keeps only the recent history
            code, values = self._dispatch(key, args, kwargs, port)
        return f"{code},{{{values}}},{command};"

    def _dispatch(self, key: str, args: list, kwargs: dict, port: str) -> tuple[int, str]:
        if self.estop and key not in ALLOWED_IN_ERROR:
            return m.ESTOP_ACTIVE, ""
        if self.mode in (m.ERROR, m.COLLISION) and key not in ALLOWED_IN_ERROR:
            return m.IN_ALARM, ""
        v3 = self.settings.firmware == "v3"
        if key in MOTION_COMMANDS and v3 and port != "motion":
            return m.UNKNOWN_COMMAND, ""  # V3 takes motion commands on their own port only
        handler = getattr(self, f"_cmd_{key}", None)
        if handler is None:
            return m.UNKNOWN_COMMAND, ""
        return handler(args, kwargs)

    def _cmd_robotmode(self, args, kwargs):
        return m.OK, str(self.mode)

    def _cmd_enablerobot(self, args, kwargs):
        if len(args) > 5:
            return m.WRONG_PARAMETER_COUNT, ""
        if self.mode == m.POWEROFF:
            return m.POWERED_OFF, ""
        values = m.numbers(args)
        if values is None:
            return m.REQUIRED_WRONG_TYPE - 1, ""
        self.enabled_load = tuple(values)
        if self.mode in (m.DISABLED, m.ENABLE):
            self.mode = m.ENABLE
        return m.OK, ""

    def _cmd_disablerobot(self, args, kwargs):
        self._halt()
        self.mode = m.DISABLED
        return m.OK, ""

    def _cmd_poweron(self, args, kwargs):
        if self.mode == m.POWEROFF:
            self.mode = m.DISABLED
        return m.OK, ""

    def _cmd_clearerror(self, args, kwargs):
        if self.estop:
            return m.ESTOP_ACTIVE, ""
        self.error_ids.clear()
        self.collision = False
        if self.mode in (m.ERROR, m.COLLISION):
            self.mode = m.DISABLED
        return m.OK, ""

    def _cmd_geterrorid(self, args, kwargs):
        controller = ",".join(str(i) for i in self.error_ids)
        return m.OK, "[[" + controller + "]," + ",".join("[]" for _ in range(6)) + "]"

    def _cmd_emergencystop(self, args, kwargs):
        if len(args) != 1 or args[0] not in ("0", "1"):
            return (m.REQUIRED_OUT_OF_RANGE - 1) if len(args) == 1 else m.WRONG_PARAMETER_COUNT, ""
        self.estop = args[0] == "1"
        if self.estop:
            self._halt()
            self.mode = m.ERROR
        return m.OK, ""

    def _cmd_stop(self, args, kwargs):
        self._halt()
        if self.mode in (m.RUNNING, m.PAUSE):
            self.mode = m.ENABLE
        return m.OK, ""

    def _cmd_pause(self, args, kwargs):
        if self.mode == m.RUNNING:
            self.mode = m.PAUSE
        return m.OK, ""

    def _cmd_continue(self, args, kwargs):
        if self.mode == m.PAUSE:
            self.mode = m.RUNNING
        return m.OK, ""

    def _cmd_speedfactor(self, args, kwargs):
        if len(args) != 1:
            return m.WRONG_PARAMETER_COUNT, ""
        n = m.numbers(args)
        if n is None:
            return m.REQUIRED_WRONG_TYPE - 1, ""
        if not 1 <= n[0] <= 100:
            return m.REQUIRED_OUT_OF_RANGE - 1, ""
        self.speed_factor = int(n[0])
        return m.OK, ""

    def _cmd_getangle(self, args, kwargs):
        return m.OK, ",".join(f"{np.degrees(v):.4f}" for v in self.q)

    def _cmd_getpose(self, args, kwargs):
        return m.OK, ",".join(f"{v:.4f}" for v in m.tool_vector(self.q))

    def _cmd_getcurrentcommandid(self, args, kwargs):
        return m.OK, str(self.current_command_id)

    def _cmd_tooldo(self, args, kwargs):
        if len(args) != 2:
            return m.WRONG_PARAMETER_COUNT, ""
        n = m.numbers(args)
        if n is None:
            return m.REQUIRED_WRONG_TYPE - 1, ""
        if n[0] not in (1, 2):
            return m.REQUIRED_OUT_OF_RANGE - 1, ""
        if n[1] not in (0, 1):
            return m.REQUIRED_OUT_OF_RANGE - 2, ""
        self.tool_do[int(n[0])] = int(n[1])
        return m.OK, ""

    _cmd_tooldoinstant = _cmd_tooldo

    def _cmd_startdrag(self, args, kwargs):
        if self.mode != m.ENABLE:
            return m.FAILED, ""
        self.mode = m.BACKDRIVE
        self._begin_drag()
        return m.OK, ""

    def _cmd_stopdrag(self, args, kwargs):
        if self.mode == m.BACKDRIVE:
            self.mode = m.ENABLE
            self._end_drag()
        return m.OK, ""

    def _cmd_servoj(self, args, kwargs):
        if len(args) != 6:
            return m.WRONG_PARAMETER_COUNT, ""
        q_deg = m.numbers(args)
        if q_deg is None:
            bad = next(i for i, a in enumerate(args) if m.numbers([a]) is None)
            return m.REQUIRED_WRONG_TYPE - 1 - bad, ""
        fw = self.settings.firmware
        optional = [("t", 0.1, m.SERVOJ_MIN_T_S[fw], m.SERVOJ_MAX_T_S),
                    ("lookahead_time" if fw == "v3" else "aheadtime", 50.0, *m.AHEADTIME_RANGE),
                    ("gain", 500.0, *m.GAIN_RANGE)]  # fmt: skip
        if any(key not in {k for k, *_ in optional} for key in kwargs):
            return m.OPTIONAL_WRONG_TYPE - 1, ""
        values = []
        for i, (key, default, lo, hi) in enumerate(optional):
            raw = kwargs.get(key)
            n = m.numbers([raw]) if raw is not None else [default]
            if n is None:
                return m.OPTIONAL_WRONG_TYPE - 1 - i, ""
            if not lo <= n[0] <= hi:
                return m.OPTIONAL_OUT_OF_RANGE - 1 - i, ""
            values.append(n[0])
        q = np.radians(q_deg)
        for j in range(6):
            if not self.limits[j, 0] <= q[j] <= self.limits[j, 1]:
                return m.REQUIRED_OUT_OF_RANGE - 1 - j, ""
        return self._enqueue(q, duration_s=values[0])

    def _cmd_movj(self, args, kwargs):
        joint = kwargs.get("joint")
        if joint is None or args:
            return m.WRONG_PARAMETER_COUNT, ""
        q_deg = m.numbers(joint.strip("{}").split(","))
        if q_deg is None or len(q_deg) != 6:
            return m.REQUIRED_WRONG_TYPE - 1, ""
        v = m.numbers([kwargs.get("v", "50")])
        if v is None or not 1 <= v[0] <= 100:
            return m.OPTIONAL_OUT_OF_RANGE - 2, ""
        q = np.radians(q_deg)
        if np.any(q < self.limits[:, 0]) or np.any(q > self.limits[:, 1]):
            return m.REQUIRED_OUT_OF_RANGE - 1, ""
        return self._enqueue(q, duration_s=0.0, speed_fraction=v[0] / 100.0 * self.speed_factor / 100.0)

    def _enqueue(self, q: np.ndarray, duration_s: float, speed_fraction: float = 1.0):
        if self.mode not in (m.ENABLE, m.RUNNING, m.PAUSE) or self.protective_stop:
            return m.FAILED, ""
        if self._queue_full or len(self.queue) >= QUEUE_DEPTH:
            return m.FAILED, ""
        self.next_command_id += 1
        self.queue.append(_Motion(self.next_command_id, q, duration_s, speed_fraction))
        if self.mode == m.ENABLE and not self._not_running:
            self.mode = m.RUNNING
        return m.OK, str(self.next_command_id)

    def _halt(self) -> None:
        """Drop queued motion and brake the joints to rest at the acceleration limit."""
        self.queue.clear()
        self.braking = True

    # ---------------------------------------------------------------- joint model and feedback
    def _advance_queue(self, h: float) -> None:
        """Run the queue for ``h`` seconds: a ServoJ that ends inside the step hands the rest of the step to
        the next one, so the queue drains at exactly one ServoJ per ``t`` whatever the step length."""
        while h > 1e-12 and self.queue and not self.braking:
            motion = self.queue[0]
            if motion.start is None and not self._head_is_feasible(motion):
                return
            if motion.duration_s == 0:  # MovJ: the reference runs to the target at a fraction of the speed limit
                step = self.vmax * motion.speed_fraction * h
                self.reference = self.reference + np.clip(motion.target - self.reference, -step, step)
                if np.allclose(self.reference, motion.target, atol=1e-9) and np.allclose(self.q, motion.target,
                                                                                          atol=1e-4):  # fmt: skip
                    self.current_command_id = motion.id
                    self.queue.popleft()
                return
            used = min(h, motion.duration_s - motion.elapsed_s)
            motion.elapsed_s += used
            h -= used
            fraction = min(1.0, motion.elapsed_s / motion.duration_s)
            self.reference = motion.start + fraction * (motion.target - motion.start)
            if motion.elapsed_s < motion.duration_s - 1e-12:
                return
            self.current_command_id = motion.id  # its t has elapsed: the reference is at its target
            self.queue.popleft()

    def _head_is_feasible(self, motion: _Motion) -> bool:
        """A motion reaching the head of the queue: the controller checks the joint speed it implies."""
        motion.start = self.reference.copy()
        if motion.duration_s <= 0:
            return True
        speed = np.abs(motion.target - motion.start) / motion.duration_s
        over = np.flatnonzero(speed > self.vmax + 1e-9)
        if not over.size:
            return True
        j = int(over[0])
        self._alarms.append({"alarm": OVERSPEED_ALARM, "time_ns": time.monotonic_ns(), "joint": j + 1,
                             "implied_rad_s": float(speed[j]), "limit_rad_s": float(self.vmax[j])})  # fmt: skip
        self.error_ids.append(OVERSPEED_ALARM)
        self.mode = m.ERROR
        self._halt()
        return False

    def _follow(self, h: float) -> None:
        """The joints: first-order lag behind the reference, speed and acceleration limited."""
        if self.braking:
            wanted = np.zeros(6)
        else:
            wanted = np.clip((self.reference - self.q) / self.settings.tracking_lag_s, -self.vmax, self.vmax)
        self.qd = self.qd + np.clip(wanted - self.qd, -self.amax * h, self.amax * h)
        self.q = np.clip(self.q + self.qd * h, self.limits[:, 0], self.limits[:, 1])
        if self.braking and not np.any(self.qd):
            self.braking = False
            self.reference = self.q.copy()  # at rest where the brake stopped it

    def _step(self, dt: float) -> None:
        with self._lock:
            steps = max(1, round(dt / PHYSICS_SUBSTEP_S))
            h = dt / steps
            for _ in range(steps):
                moving_queue = self.mode == m.RUNNING and self.queue and not self._queue_lag
                if moving_queue and not self.braking:
                    self._advance_queue(h)
                if self.mode in (m.ENABLE, m.RUNNING, m.PAUSE, m.ERROR, m.COLLISION):
                    self._follow(h)
                elif self.mode == m.BACKDRIVE:  # hand-guided: the hand moves the joints (below, once per step)
                    self.braking = False
                else:  # disabled, powered off or hand-guided: no servo holds the joints
                    self.qd = np.zeros(6)
                    self.braking = False
            if self.mode == m.BACKDRIVE:
                self._hand_step(dt)
            self._motion_log.append((time.monotonic_ns(), self.q.tolist(), self.qd.tolist()))
            if self.mode == m.RUNNING and not self.queue:
                now = time.monotonic()
                self._idle_since = self._idle_since or now
                if now - self._idle_since > IDLE_AFTER_S:
                    self.mode = m.ENABLE
            else:
                self._idle_since = None

    def build_packet(self) -> bytes:
        with self._lock:
            packet = np.zeros(1, dtype=FEEDBACK_DTYPE)
            packet["MessageSize"] = PACKET_SIZE
            packet["TestValue"] = m.TEST_VALUE
            packet["CRRobotType"] = m.NOVA2_ROBOT_TYPE
            packet["RobotMode"] = self.mode
            packet["TimeStamp"] = int(time.time() * 1000)
            packet["QActual"] = np.degrees(self.q)
            packet["QDActual"] = np.degrees(self.qd)
            packet["QTarget"] = np.degrees(self.reference)
            packet["ToolVectorActual"] = m.tool_vector(self.q)
            packet["ErrorStatus"] = int(bool(self.error_ids) or self.mode in (m.ERROR, m.COLLISION))
            packet["CollisionState"] = int(self.collision)
            packet["EnableStatus"] = int(self.mode in (m.ENABLE, m.RUNNING, m.BACKDRIVE, m.PAUSE))
            packet["DragStatus"] = int(self.mode == m.BACKDRIVE)
            packet["RunningStatus"] = int(self.mode == m.RUNNING)
            packet["CurrentCommandId"] = self.current_command_id
            packet["SpeedScaling"] = self.speed_factor
            for name in m.BUTTONS:
                packet[f"{name.capitalize()}ButtonSignal"] = self.buttons[name]
            safety = 0xFF  # active-low: every bit set means no stop condition
            if self.estop:
                safety &= ~(1 << m.SAFETY_BIT_ESTOP)
            if self.protective_stop:
                safety &= ~(1 << m.SAFETY_BIT_PROTECTIVE_STOP)
            packet["SafetyState"] = safety
            if self._wrong_size_packets > 0:
                self._wrong_size_packets -= 1
                packet["MessageSize"] = PACKET_SIZE - 1
            data = bytearray(packet.tobytes())
        if self._corrupt_packets > 0:
            self._corrupt_packets -= 1
            data[48] ^= 0xFF
        if self._truncate_packets > 0:
            self._truncate_packets -= 1
            data = data[: PACKET_SIZE // 2]
        return bytes(data)

    def _accept_feedback(self) -> None:
        srv = self._servers["feedback"]
        while not self._stop.is_set():
            try:
                conn, _ = srv.accept()
            except (TimeoutError, OSError):
                continue
            if time.monotonic() < self._down_until:
                _close(conn)
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._feedback_clients.append(conn)

    def _physics_and_feedback(self) -> None:
        period = self.settings.feedback_period_s
        next_tick = last = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            # the arm's time is wall time: a late step (loaded machine) covers the time that passed
            self._step(min(max(now - last, 0.0), MAX_PHYSICS_STEP_S))
            last = now
            if not self._stall_feedback and self._feedback_clients:
                data = self.build_packet()
                for conn in list(self._feedback_clients):
                    try:
                        conn.sendall(data)
                    except OSError:
                        _close(conn)
                        if conn in self._feedback_clients:
                            self._feedback_clients.remove(conn)
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_tick = time.monotonic()  # fell behind (loaded machine): do not burst


def _receive(conn: socket.socket, kernel_stamps: bool) -> tuple[bytes, int]:
    """(data, its arrival time on the monotonic clock): the kernel's receive stamp where it gives one."""
    if not kernel_stamps:
        return conn.recv(4096), time.monotonic_ns()
    data, ancillary, _, _ = conn.recvmsg(4096, socket.CMSG_SPACE(16))
    for level, kind, payload in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(payload) >= 16:
            seconds, nanoseconds = struct.unpack("qq", payload[:16])
            return data, seconds * 1_000_000_000 + nanoseconds - (time.time_ns() - time.monotonic_ns())
    return data, time.monotonic_ns()


def _close(conn: socket.socket) -> None:
    try:
        conn.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    conn.close()
