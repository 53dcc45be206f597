"""A Dobot Nova 2 controller simulator that speaks the real TCP/IP protocol on loopback.

It serves the dashboard port (one client at a time; V4: every command, V3: motion commands on
their own port) and the real-time feedback port (one 1440-byte packet every 8 ms to every
client), with the reference's command grammar and error codes, robot modes, the 64-deep motion
queue with CurrentCommandId, a joint model that honours position and speed limits, and the tool
pose from :class:`app.control.kinematics.Nova2Kinematics`. Faults are injected through the
methods under "Fault injection" (the tests call them; ``nova-uad mock`` exposes some as flags).
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin

from app.config import MIN_SERVO_PERIOD_S, urdf_joint_limits
from app.control.kinematics import Nova2Kinematics
from drivers.dobot import protocol as p

QUEUE_DEPTH = 64
# In an error or E-stop state only these are accepted (reference).
ALLOWED_IN_ERROR = {"clearerror", "geterrorid", "emergencystop", "stop", "robotmode"}
MOTION_COMMANDS = {"servoj", "movj"}
IDLE_AFTER_S = 0.1  # RUNNING falls back to ENABLE this long after the queue empties
COLLISION_ALARM = 117


@dataclass
class MockSettings:
    host: str = "127.0.0.1"
    dashboard_port: int = 0  # 0: any free port
    feedback_port: int = 0
    motion_port: int = 0  # V3 only
    firmware: str = "v4.6"
    tcp_mode: bool = True
    feedback_period_s: float = 0.008
    max_velocity_rad_s: tuple = (3.14,) * 6  # the arm's own speed limit, above the app's
    initial_joints_rad: tuple = (0.0, 0.0, -math.pi / 2, 0.0, math.pi / 2, 0.0)
    powered_on: bool = True
    joint_limits_rad: list = field(default_factory=urdf_joint_limits)


@dataclass
class _Motion:
    id: int
    target: np.ndarray
    duration_s: float
    speed_fraction: float = 1.0
    elapsed_s: float = 0.0


class MockController:
    def __init__(self, settings: MockSettings | None = None):
        self.settings = settings or MockSettings()
        s = self.settings
        self.kinematics = Nova2Kinematics()
        self.limits = np.asarray(s.joint_limits_rad, dtype=float)
        self.vmax = np.asarray(s.max_velocity_rad_s, dtype=float)
        self._lock = threading.RLock()
        self.q = np.asarray(s.initial_joints_rad, dtype=float).copy()
        self.qd = np.zeros(6)
        self.q_target = self.q.copy()
        self.mode = p.MODE_DISABLED if s.powered_on else p.MODE_POWEROFF
        self.error_ids: list[int] = []
        self.estop = False
        self.collision = False
        self.enabled_load: tuple = ()
        self.tool_do: dict[int, int] = {}
        self.speed_factor = 100
        self.queue: deque[_Motion] = deque()
        self.next_command_id = 0
        self.current_command_id = 0
        self.commands_received: list[str] = []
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
        self._reply_delay_s = 0.0
        self._queue_full = False
        self._queue_lag = False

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

    def snapshot(self, commands: int = 50) -> dict:
        """What the tests look at: mode, joints, speed and the last commands received."""
        with self._lock:
            return {
                "mode": self.mode,
                "q": self.q.tolist(),
                "speed_rad_s": float(np.abs(self.qd).max()),
                "queue": len(self.queue),
                "commands": list(self.commands_received[-commands:]),
            }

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

    def delay_replies(self, seconds: float) -> None:
        self._reply_delay_s = seconds

    def set_queue_full(self, full: bool = True) -> None:
        """Every queued motion command is answered -1."""
        self._queue_full = full

    def set_queue_lag(self, lagging: bool = True) -> None:
        """The queue stops advancing (CurrentCommandId falls behind)."""
        self._queue_lag = lagging

    def enter_error(self, alarm_id: int = 22) -> None:
        with self._lock:
            self.error_ids.append(alarm_id)
            self.mode = p.MODE_ERROR
            self._halt()

    def enter_collision(self) -> None:
        with self._lock:
            self.collision = True
            self.error_ids.append(COLLISION_ALARM)
            self.mode = p.MODE_COLLISION
            self._halt()

    def press_estop(self, pressed: bool = True) -> None:
        with self._lock:
            self.estop = pressed
            if pressed:
                self.mode = p.MODE_ERROR
                self._halt()

    def set_tcp_mode(self, tcp: bool) -> None:
        self.settings.tcp_mode = tcp

    def set_joints(self, q_rad) -> None:
        """Place the arm (as if moved by hand while disabled)."""
        with self._lock:
            self.q = np.asarray(q_rad, dtype=float).copy()
            self.q_target = self.q.copy()

    # ---------------------------------------------------------------- dashboard
    def _accept_dashboard(self, name: str) -> None:
        srv = self._servers[name]
        while not self._stop.is_set():
            try:
                conn, _ = srv.accept()
            except (TimeoutError, OSError):
                continue
            if self._dashboard_clients.get(name) is not None:
                _close(conn)  # one client at a time
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._dashboard_clients[name] = conn
            self._spawn(self._serve_dashboard, name, conn)

    def _serve_dashboard(self, name: str, conn: socket.socket) -> None:
        buffer = ""
        conn.settimeout(0.2)
        try:
            while not self._stop.is_set():
                try:
                    data = conn.recv(4096)
                except TimeoutError:
                    continue
                if not data:
                    break
                buffer += data.decode("ascii", errors="replace")
                while True:
                    end = _command_end(buffer)
                    if end < 0:
                        break
                    command, buffer = buffer[: end + 1].strip(), buffer[end + 1 :].lstrip(" ;\r\n")
                    reply = self.handle(command, port=name)
                    if self._reply_delay_s:
                        time.sleep(self._reply_delay_s)
                    conn.sendall(reply.encode("ascii"))
        except OSError:
            pass
        finally:
            if self._dashboard_clients.get(name) is conn:
                self._dashboard_clients[name] = None
            _close(conn)

    def handle(self, command: str, port: str = "dashboard") -> str:
        """The reply text to one command."""
        if not self.settings.tcp_mode:
            return p.NOT_TCP_MODE_TEXT
        self.commands_received.append(command)
        del self.commands_received[:-1000]  # bounded: a long stream keeps only the recent history
        try:
            name, args, kwargs = p.parse_command(command)
        except p.ProtocolError:
            return f"-10000,{{}},{command};"
        key = name.lower()
        with self._lock:
            code, values = self._dispatch(key, args, kwargs, port)
        return f"{code},{{{values}}},{command};"

    def _dispatch(self, key: str, args: list, kwargs: dict, port: str) -> tuple[int, str]:
        if self.estop and key not in ALLOWED_IN_ERROR:
            return -3, ""
        if self.mode in (p.MODE_ERROR, p.MODE_COLLISION) and key not in ALLOWED_IN_ERROR:
            return -2, ""
        v3 = self.settings.firmware == "v3"
        if key in MOTION_COMMANDS and v3 and port != "motion":
            return -10000, ""  # V3 takes motion commands on their own port only
        handler = getattr(self, f"_cmd_{key}", None)
        if handler is None:
            return -10000, ""
        return handler(args, kwargs)

    def _cmd_robotmode(self, args, kwargs):
        return 0, str(self.mode)

    def _cmd_enablerobot(self, args, kwargs):
        if len(args) > 5:
            return -20000, ""
        if self.mode == p.MODE_POWEROFF:
            return -4, ""
        numbers = _numbers(args)
        if numbers is None:
            return -30001, ""
        self.enabled_load = tuple(numbers)
        if self.mode in (p.MODE_DISABLED, p.MODE_ENABLE):
            self.mode = p.MODE_ENABLE
        return 0, ""

    def _cmd_disablerobot(self, args, kwargs):
        self._halt()
        self.mode = p.MODE_DISABLED
        return 0, ""

    def _cmd_poweron(self, args, kwargs):
        if self.mode == p.MODE_POWEROFF:
            self.mode = p.MODE_DISABLED
        return 0, ""

    def _cmd_clearerror(self, args, kwargs):
        if self.estop:
            return -3, ""
        self.error_ids.clear()
        self.collision = False
        if self.mode in (p.MODE_ERROR, p.MODE_COLLISION):
            self.mode = p.MODE_DISABLED
        return 0, ""

    def _cmd_geterrorid(self, args, kwargs):
        controller = ",".join(str(i) for i in self.error_ids)
        return 0, "[[" + controller + "]," + ",".join("[]" for _ in range(6)) + "]"

    def _cmd_emergencystop(self, args, kwargs):
        if len(args) != 1 or args[0] not in ("0", "1"):
            return -40001 if len(args) == 1 else -20000, ""
        pressed = args[0] == "1"
        self.estop = pressed
        if pressed:
            self._halt()
            self.mode = p.MODE_ERROR
        return 0, ""

    def _cmd_stop(self, args, kwargs):
        self._halt()
        if self.mode in (p.MODE_RUNNING, p.MODE_PAUSE):
            self.mode = p.MODE_ENABLE
        return 0, ""

    def _cmd_pause(self, args, kwargs):
        if self.mode == p.MODE_RUNNING:
            self.mode = p.MODE_PAUSE
        return 0, ""

    def _cmd_continue(self, args, kwargs):
        if self.mode == p.MODE_PAUSE:
            self.mode = p.MODE_RUNNING
        return 0, ""

    def _cmd_speedfactor(self, args, kwargs):
        if len(args) != 1:
            return -20000, ""
        n = _numbers(args)
        if n is None:
            return -30001, ""
        if not 1 <= n[0] <= 100:
            return -40001, ""
        self.speed_factor = int(n[0])
        return 0, ""

    def _cmd_getangle(self, args, kwargs):
        return 0, ",".join(f"{math.degrees(v):.4f}" for v in self.q)

    def _cmd_getpose(self, args, kwargs):
        return 0, ",".join(f"{v:.4f}" for v in self._tool_vector(self.q))

    def _cmd_getcurrentcommandid(self, args, kwargs):
        return 0, str(self.current_command_id)

    def _cmd_tooldo(self, args, kwargs):
        if len(args) != 2:
            return -20000, ""
        n = _numbers(args)
        if n is None:
            return -30001, ""
        if n[0] not in (1, 2) or n[1] not in (0, 1):
            return -40001 if n[0] not in (1, 2) else -40002, ""
        self.tool_do[int(n[0])] = int(n[1])
        return 0, ""

    _cmd_tooldoinstant = _cmd_tooldo

    def _cmd_startdrag(self, args, kwargs):
        if self.mode != p.MODE_ENABLE:
            return -1, ""
        self.mode = p.MODE_BACKDRIVE
        return 0, ""

    def _cmd_stopdrag(self, args, kwargs):
        if self.mode == p.MODE_BACKDRIVE:
            self.mode = p.MODE_ENABLE
        return 0, ""

    def _cmd_servoj(self, args, kwargs):
        if len(args) != 6:
            return -20000, ""
        q_deg = _numbers(args)
        if q_deg is None:
            bad = next(i for i, a in enumerate(args) if _numbers([a]) is None)
            return -30001 - bad, ""
        v3 = self.settings.firmware == "v3"
        ahead_key = "lookahead_time" if v3 else "aheadtime"
        optional = [("t", 0.1, MIN_SERVO_PERIOD_S[self.settings.firmware], 3600.0), (ahead_key, 50.0, 20.0, 100.0),
                    ("gain", 500.0, 200.0, 1000.0)]  # fmt: skip
        for key in kwargs:
            if key not in {k for k, *_ in optional}:
                return -50001, ""
        values = []
        for i, (key, default, lo, hi) in enumerate(optional):
            raw = kwargs.get(key)
            n = _numbers([raw]) if raw is not None else [default]
            if n is None:
                return -50001 - i, ""
            if not lo <= n[0] <= hi:
                return -60001 - i, ""
            values.append(n[0])
        q = np.radians(q_deg)
        for j in range(6):
            if not self.limits[j, 0] <= q[j] <= self.limits[j, 1]:
                return -40001 - j, ""
        return self._enqueue(q, duration_s=values[0])

    def _cmd_movj(self, args, kwargs):
        joint = kwargs.get("joint")
        if joint is None or args:
            return -20000, ""
        q_deg = _numbers(joint.strip("{}").split(","))
        if q_deg is None or len(q_deg) != 6:
            return -30001, ""
        v = _numbers([kwargs.get("v", "50")])
        if v is None or not 1 <= v[0] <= 100:
            return -60002, ""
        q = np.radians(q_deg)
        for j in range(6):
            if not self.limits[j, 0] <= q[j] <= self.limits[j, 1]:
                return -40001, ""
        return self._enqueue(q, duration_s=0.0, speed_fraction=v[0] / 100.0 * self.speed_factor / 100.0)

    def _enqueue(self, q: np.ndarray, duration_s: float, speed_fraction: float = 1.0):
        if self.mode not in (p.MODE_ENABLE, p.MODE_RUNNING, p.MODE_PAUSE):
            return -1, ""
        if self._queue_full or len(self.queue) >= QUEUE_DEPTH:
            return -1, ""
        self.next_command_id += 1
        self.queue.append(_Motion(self.next_command_id, q, duration_s, speed_fraction))
        if self.mode == p.MODE_ENABLE:
            self.mode = p.MODE_RUNNING
        return 0, str(self.next_command_id)

    def _halt(self) -> None:
        self.queue.clear()
        self.q_target = self.q.copy()
        self.qd = np.zeros(6)

    # ---------------------------------------------------------------- joint model and feedback
    def _step(self, dt: float) -> None:
        with self._lock:
            q_prev = self.q.copy()
            if self.mode == p.MODE_RUNNING and self.queue and not self._queue_lag:
                motion = self.queue[0]
                self.q_target = motion.target
                motion.elapsed_s += dt
                limit = self.vmax * motion.speed_fraction * dt
                remaining_time = max(motion.duration_s - motion.elapsed_s + dt, dt)
                wanted = (motion.target - self.q) * min(1.0, dt / remaining_time)
                self.q = np.clip(self.q + np.clip(wanted, -limit, limit), self.limits[:, 0], self.limits[:, 1])
                if motion.duration_s == 0:  # MovJ: done on arrival
                    done = bool(np.allclose(self.q, motion.target, atol=1e-9))
                else:  # ServoJ: done when its t has elapsed
                    done = motion.elapsed_s >= motion.duration_s - 1e-9
                if done:
                    self.current_command_id = motion.id
                    self.queue.popleft()
                self._idle_since = None
            elif self.mode == p.MODE_RUNNING and not self.queue:
                now = time.monotonic()
                self._idle_since = self._idle_since or now
                if now - self._idle_since > IDLE_AFTER_S:
                    self.mode = p.MODE_ENABLE
            self.qd = (self.q - q_prev) / dt

    def _tool_vector(self, q: np.ndarray) -> list[float]:
        pose = self.kinematics.fk(q)
        rpy = pin.rpy.matrixToRpy(pose.rotation)
        return [*(pose.translation * 1000.0), *np.degrees(rpy)]

    def build_packet(self) -> bytes:
        with self._lock:
            packet = p.empty_packet()
            now_ms = int(time.time() * 1000)
            packet["RobotMode"] = self.mode
            packet["TimeStamp"] = now_ms
            packet["QActual"] = np.degrees(self.q)
            packet["QDActual"] = np.degrees(self.qd)
            packet["QTarget"] = np.degrees(self.q_target)
            packet["ToolVectorActual"] = self._tool_vector(self.q)
            packet["ErrorStatus"] = int(bool(self.error_ids) or self.mode in (p.MODE_ERROR, p.MODE_COLLISION))
            packet["CollisionState"] = int(self.collision)
            packet["EnableStatus"] = int(self.mode in (p.MODE_ENABLE, p.MODE_RUNNING, p.MODE_BACKDRIVE, p.MODE_PAUSE))
            packet["DragStatus"] = int(self.mode == p.MODE_BACKDRIVE)
            packet["RunningStatus"] = int(self.mode == p.MODE_RUNNING)
            packet["CurrentCommandId"] = self.current_command_id
            packet["SpeedScaling"] = self.speed_factor
            safety = 0xFF
            if self.estop:
                safety &= ~(1 << p.SAFETY_ESTOP_BIT)
            packet["SafetyState"] = safety
            data = bytearray(packet.tobytes())
        if self._corrupt_packets > 0:
            self._corrupt_packets -= 1
            data[48] ^= 0xFF
        if self._truncate_packets > 0:
            self._truncate_packets -= 1
            data = data[: p.PACKET_SIZE // 2]
        return bytes(data)

    def _accept_feedback(self) -> None:
        srv = self._servers["feedback"]
        while not self._stop.is_set():
            try:
                conn, _ = srv.accept()
            except (TimeoutError, OSError):
                continue
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self._feedback_clients.append(conn)

    def _physics_and_feedback(self) -> None:
        period = self.settings.feedback_period_s
        next_tick = time.monotonic()
        while not self._stop.is_set():
            self._step(period)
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


def _numbers(items) -> list[float] | None:
    out = []
    for item in items:
        try:
            value = float(str(item).strip())
        except ValueError:
            return None
        if not math.isfinite(value):
            return None
        out.append(value)
    return out


def _command_end(text: str) -> int:
    """Index of the ')' closing a command's first '(' (commands may arrive split or merged)."""
    depth, opened = 0, False
    for i, ch in enumerate(text):
        if ch == "(":
            depth += 1
            opened = True
        elif ch == ")":
            depth -= 1
            if opened and depth == 0:
                return i
    return -1


def _close(conn: socket.socket) -> None:
    try:
        conn.shutdown(socket.SHUT_RDWR)
    except OSError:
        pass
    conn.close()
