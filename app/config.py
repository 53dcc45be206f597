"""Typed application config, loaded from YAML.

A config file is a mapping with the sections below; it may name a parent with
``extends: other.yaml`` (resolved relative to the file).  After the file chain the loader
applies the per-robot calibration overlay ``configs/calibration/<robot.id>.yaml`` (when it
exists), then ``--set key.path=value`` overrides.  A relative path in a file (:data:`PATH_KEYS`,
a camera's file source) is taken relative to that file's directory, one given with ``--set`` (or
left at its code default) relative to the current directory: a loaded config holds absolute
paths only, so a run's written ``config.yaml`` loads the same from any directory.  Every
quantity is SI with the unit in the key's name.  Any problem raises :class:`ConfigError` whose
message is one line naming the source, the key path, the bad value and what is allowed.
Validation never touches the network.
"""

from __future__ import annotations

import dataclasses
import functools
import ipaddress
import json
import math
import os
import re
import types
import typing
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import ConfigDict, TypeAdapter, ValidationError

from drivers.config_fields import in_range as _check

# The drivers' config types, re-exported: the app names every config type through this module.
from drivers.dobot.config import MIN_SERVO_PERIOD_S as MIN_SERVO_PERIOD_S
from drivers.dobot.config import Payload as Payload
from drivers.dobot.config import RobotConfig as RobotConfig
from drivers.dobot.config import ToolOffset as ToolOffset
from drivers.dobot.config import Vec3 as Vec3
from drivers.dobot.config import Vec6 as Vec6
from drivers.gripper.config import CanopenGripperConfig as CanopenGripperConfig
from drivers.gripper.config import GripperConfig as GripperConfig

REPO_ROOT = Path(__file__).resolve().parent.parent
CONFIG_DIR = REPO_ROOT / "configs"
DEFAULT_CONFIG = CONFIG_DIR / "sim.yaml"
URDF_PATH = REPO_ROOT / "drivers" / "dobot" / "nova2.urdf"
JOINT_NAMES = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6")

# Keys a calibration overlay may set; anything else in such a file is refused.
CALIBRATION_KEYS = (
    "robot.home_joints_rad",
    "robot.tool_offset",
    "safety.workspace_box_m",
    "camera_calibration.*",
)
CALIBRATION_META_KEYS = ("calibration",)


# How pydantic validates a config (see _build): strict, no unknown keys, finite numbers, no empty strings.
STRICT_JSON = ConfigDict(strict=True, extra="forbid", allow_inf_nan=False, str_min_length=1)


class ConfigError(ValueError):
    """A config problem, with a one-line message for the operator."""


@dataclass(frozen=True)
class CameraConfig:
    name: str
    # "synthetic" (the mock renders it), a /dev/v4l/by-id/... path, a /dev/videoN path or a video file.
    source: str
    width: int = field(default=640, metadata=_check(16, 4096))
    height: int = field(default=480, metadata=_check(16, 4096))
    fps: int = field(default=30, metadata=_check(1, 240))


def _validate_gripper(g: GripperConfig, refuse) -> None:
    if g.kind != "canopen":
        return
    c = g.canopen
    if not g.eds_path().is_file():
        refuse("gripper.canopen.eds_file", f"{g.eds_path()} is not a file (the gripper's EDS or DCF)")
    if c.heartbeat_timeout_s <= c.heartbeat_period_s:
        refuse(
            "gripper.canopen.heartbeat_timeout_s",
            f"{c.heartbeat_timeout_s} s must exceed heartbeat_period_s {c.heartbeat_period_s} s",
        )
    if c.stroke_raw is not None and c.stroke_raw[0] == c.stroke_raw[1]:
        refuse("gripper.canopen.stroke_raw", f"closed and open positions are both {c.stroke_raw[0]}")


@dataclass(frozen=True)
class StateComponent:
    # What this slice of observation.state holds, e.g. joint_positions / tool_pose / gripper.
    name: Literal["joint_positions", "joint_velocities", "tool_position", "tool_rotation", "gripper"]
    size: int = field(metadata=_check(1, 32))
    unit: Literal["rad", "rad_s", "m", "axis_angle_rad", "fraction"]


@dataclass(frozen=True)
class ActionLayout:
    # Indices into the policy's action vector.
    translation: tuple[int, ...] = (0, 1, 2)
    rotation: tuple[int, ...] = (3, 4, 5)
    joints: tuple[int, ...] = ()
    gripper: tuple[int, ...] = (6,)


@dataclass(frozen=True)
class FeatureMapping:
    # observation.images.<key> -> camera name
    images: dict[str, str] = field(default_factory=dict)
    state: tuple[StateComponent, ...] = (
        StateComponent("tool_position", 3, "m"),
        StateComponent("tool_rotation", 3, "axis_angle_rad"),
        StateComponent("gripper", 1, "fraction"),
    )
    action_dim: int = field(default=7, metadata=_check(1, 32))
    action_layout: ActionLayout = ActionLayout()


ACTION_REPRESENTATIONS = (
    "ee_chunk_relative",
    "joint_chunk_relative",
    "joint_absolute",
    "ee_absolute",
    "ee_incremental",
)
INCREMENTAL_REPRESENTATIONS = ("ee_incremental",)


@dataclass(frozen=True)
class PolicyConfig:
    checkpoint_dir: str = "models/tiny-pi05"
    tokenizer_dir: str = "models/tiny-pi05/tokenizer"
    device: str = "cpu"
    dtype: Literal["float32", "bfloat16"] = "float32"
    torch_threads: int = field(default=0, metadata=_check(0, 256))  # 0: torch's default
    chunk_size: int = field(default=50, metadata=_check(1, 256))
    executed_actions: int = field(default=10, metadata=_check(1, 256))
    action_rate_hz: float = field(default=20.0, metadata=_check(1.0, 500.0))
    action_representation: Literal[
        "ee_chunk_relative", "joint_chunk_relative", "joint_absolute", "ee_absolute", "ee_incremental"
    ] = "ee_chunk_relative"
    # Frame the ee_* pose changes are expressed in.
    action_frame: Literal["base", "tool"] = "base"
    # Chunk-start reference: the measured pose (QActual) or the last commanded one.
    chunk_reference: Literal["measured", "commanded"] = "measured"
    features: FeatureMapping = FeatureMapping()
    # HOST:PORT of a `nova-uad serve` GPU host; unset: the policy runs in this process.
    remote: str | None = None


@dataclass(frozen=True)
class UADConfig:
    mode: Literal["uad", "vanilla", "n1", "rtc"] = "uad"
    num_steps: int = field(default=10, metadata=_check(1, 100))
    urgent_steps: int = field(default=1, metadata=_check(1, 100))
    num_urgent: int | Literal["auto"] = "auto"
    reconcile: bool = True  # TR; off: released urgent tokens stay frozen at t = 0 as context (the paper does not say)
    ghost_correction: bool = False


@dataclass(frozen=True)
class SafetyConfig:
    workspace_box_m: tuple[Vec3, Vec3] = ((-0.7, -0.7, 0.0), (0.7, 0.7, 1.0))
    joint_limit_margin_rad: float = field(default=0.05, metadata=_check(0.0, 0.5))
    max_tool_speed_m_s: float = field(default=0.5, metadata=_check(0.0, 2.0, lo_open=True))
    # The streamer time-scales every planned segment to keep the tool at or below this fraction of
    # max_tool_speed_m_s; the checker still fails a command above the limit itself.
    tool_speed_planning_margin: float = field(default=0.9, metadata=_check(0.0, 1.0, lo_open=True))
    feedback_stale_s: float = field(default=0.024, metadata=_check(0.0, 5.0, lo_open=True))
    inference_stall_s: float = field(default=2.0, metadata=_check(0.0, 60.0, lo_open=True))
    camera_stale_s: float = field(default=0.5, metadata=_check(0.0, 10.0, lo_open=True))
    max_queue_lag: int = field(default=8, metadata=_check(1, 64))
    # Measured joints further than this from the last ServoJ sent (any joint) is a fault. At full speed
    # the arm trails the command by about (two servo periods + its own lag) x speed: ~0.04 rad at 1.57 rad/s.
    max_tracking_error_rad: float = field(default=0.1, metadata=_check(0.0, 1.0, lo_open=True))
    # How long the measured joints trail the last ServoJ sent (queued ServoJ, feedback age, the servo's own lag):
    # each joint's tracking limit is this times its commanded speed plus max_tracking_error_rad (the at-rest
    # limit), capped at 0.2 rad. `nova-uad bringup` measures it on the arm; the mock's is 0.01 s.
    tracking_lag_s: float = field(default=0.01, metadata=_check(0.0, 0.2))
    # Multiplies every velocity, acceleration and jerk limit the streamer and the checker use (the joints'
    # and the tool speed): the controller's SpeedFactor does not scale ServoJ. real.yaml starts at 0.25.
    speed_scale: float = field(default=1.0, metadata=_check(0.0, 1.0, lo_open=True))
    # The table's surface (base-frame z) and how far above it the elbow, wrist and flange stay, wherever
    # braking would bring them to rest; the tool point stays in workspace_box_m.
    table_z_m: float = field(default=0.0, metadata=_check(-1.0, 1.0))
    link_clearance_m: float = field(default=0.05, metadata=_check(0.0, 0.5))
    # A policy runs only with robot.tool_offset and workspace_box_m set by `nova-uad calibrate` (real arms).
    require_calibration: bool = False


@dataclass(frozen=True)
class ControllerConfig:
    """The controller process: the servo loop's own process, with real-time scheduling where granted."""

    # SCHED_FIFO priority asked for (1-99); 0 asks for none. Refused: it runs without and says so.
    realtime_priority: int = field(default=80, metadata=_check(0, 99))
    cpu: int | None = None  # pin the controller process to this CPU; null: any
    # More late ticks in a row than this (a tick later than 1.5 servo periods) is a fault.
    max_consecutive_overruns: int = field(default=3, metadata=_check(1, 100))
    # The main process takes a controller whose heartbeat is older than this many servo periods as hung
    # (while the arm moves). Above the overrun tolerance (3 late ticks of 1.5 periods), so late is not hung;
    # a controller that dies is seen at once, whatever this is.
    stall_periods: float = field(default=6.0, metadata=_check(1.0, 1000.0))
    # A policy chunk whose observation is older than this when its first action would start is refused (a
    # controlled stop): the world it was computed for is gone. Above any chunk time measured on these machines.
    max_chunk_age_s: float = field(default=1.0, metadata=_check(0.05, 10.0))
    # A gap between two ServoJ sends (on CLOCK_BOOTTIME, which counts a suspend; cross-checked with the feedback
    # packets' own clock) longer than this ends the episode with Stop() where the arm is: its state is no longer
    # known well enough to brake along a plan. A shorter gap over 1.5 servo periods re-bases the stream instead.
    max_gap_s: float = field(default=0.1, metadata=_check(0.02, 1.0))


@dataclass(frozen=True)
class CameraExtrinsics:
    # wrist: the camera's pose in the tool (flange) frame, eye-in-hand; world: its pose in the base frame.
    mount: Literal["wrist", "world"]
    translation_m: Vec3
    rotation_axis_angle_rad: Vec3


Mat3 = tuple[Vec3, Vec3, Vec3]


@dataclass(frozen=True)
class CameraCalibration:
    """Written by `nova-uad calibrate`; every part optional until its tool has run."""

    source: str | None = None  # the stable device path bound to this camera role
    width: int | None = None
    height: int | None = None
    camera_matrix: Mat3 | None = None  # pixels
    distortion: tuple[float, float, float, float, float] | None = None  # OpenCV k1 k2 p1 p2 k3
    rms_px: float | None = None
    extrinsics: CameraExtrinsics | None = None


@dataclass(frozen=True)
class RemoteConfig:
    """`nova-uad serve` (the GPU host) and its client (the robot PC)."""

    bind: str = "127.0.0.1:50051"  # the server's interface and port
    token_env: str = "NOVA_UAD_TOKEN"  # environment variable holding the shared token; unset: no token
    tls_cert: str | None = None  # server: certificate and key files; client: the CA/cert to trust
    tls_key: str | None = None
    max_message_bytes: int = field(default=8 * 1024**2, metadata=_check(1024, 256 * 1024**2))
    heartbeat_period_s: float = field(default=0.5, metadata=_check(0.0, 10.0, lo_open=True))
    link_timeout_s: float = field(default=2.0, metadata=_check(0.0, 60.0, lo_open=True))
    session_timeout_s: float = field(default=5.0, metadata=_check(0.0, 600.0, lo_open=True))
    jpeg_quality: int = field(default=90, metadata=_check(10, 100))


@dataclass(frozen=True)
class LoggingConfig:
    run_dir: str | None = None  # null: runs/ in the current directory
    rerun: bool = True
    camera_rate_hz: float = field(default=10.0, metadata=_check(0.0, 120.0, lo_open=True))

    def runs_path(self) -> Path:
        """The folder runs go under: ``run_dir``, else ``runs/`` in the current directory."""
        return Path(absolute_path(self.run_dir)) if self.run_dir else Path.cwd() / "runs"


@dataclass(frozen=True)
class Config:
    __pydantic_config__ = STRICT_JSON  # applies to every dataclass inside it too

    robot: RobotConfig = RobotConfig()
    cameras: tuple[CameraConfig, ...] = ()
    gripper: GripperConfig = GripperConfig()
    policy: PolicyConfig = PolicyConfig()
    uad: UADConfig = UADConfig()
    safety: SafetyConfig = SafetyConfig()
    controller: ControllerConfig = ControllerConfig()
    logging: LoggingConfig = LoggingConfig()
    camera_calibration: dict[str, CameraCalibration] = field(default_factory=dict)
    remote: RemoteConfig = RemoteConfig()
    # Where each top-level key came from, for messages; not part of the config's meaning.
    sources: tuple[str, ...] = field(default=(), compare=False, repr=False)
    # The keys a calibration overlay (configs/calibration/<robot.id>.yaml) set and nothing overrode.
    calibrated: tuple[str, ...] = field(default=(), compare=False, repr=False)


# --------------------------------------------------------------------------------------------
# Paths

# Keys whose value is a file or directory. A relative value is taken relative to the directory of the file
# that sets it; from --set (or a code default), relative to the current directory.
PATH_KEYS = (
    "policy.checkpoint_dir",
    "policy.tokenizer_dir",
    "gripper.canopen.eds_file",
    "remote.tls_cert",
    "remote.tls_key",
    "logging.run_dir",
)


def absolute_path(value: str | os.PathLike, base: str | os.PathLike | None = None) -> str:
    """``value`` (``~`` expanded) as an absolute, normalised path; relative to ``base`` (default: the cwd)."""
    path = Path(value).expanduser()
    if not path.is_absolute():
        path = Path(base if base is not None else Path.cwd()) / path
    return os.path.normpath(path)


def _is_file_source(source: Any) -> bool:
    """A camera source that names a file (a video, a device node), not ``synthetic`` or an index."""
    return isinstance(source, str) and bool(source) and source != "synthetic" and not source.isdigit()


def _anchor_paths(data: dict, base: Path) -> dict:
    """A copy of one file's (or one --set's) mapping with its relative paths made absolute against ``base``."""
    out = dict(data)
    for key in PATH_KEYS:
        section, *rest = key.split(".")
        out[section] = _anchor_key(out.get(section), rest, base)
        if out[section] is None and section not in data:
            del out[section]
    cameras = out.get("cameras")
    if isinstance(cameras, list):
        out["cameras"] = [
            {**cam, "source": absolute_path(cam["source"], base)}
            if isinstance(cam, dict) and _is_file_source(cam.get("source"))
            else cam
            for cam in cameras
        ]
    return out


def _anchor_key(node: Any, parts: list[str], base: Path) -> Any:
    if not parts:
        return absolute_path(node, base) if isinstance(node, str) and node else node
    if not isinstance(node, dict) or parts[0] not in node:
        return node
    return {**node, parts[0]: _anchor_key(node[parts[0]], parts[1:], base)}


def _absolute_defaults(cfg: Config) -> Config:
    """Path keys no file or --set gave keep their code default; a relative one is taken from the current directory."""
    sections = {}
    for key in PATH_KEYS:
        parts = key.split(".")
        holder = cfg
        for part in parts[:-1]:
            holder = getattr(holder, part)
        value = getattr(holder, parts[-1])
        if isinstance(value, str) and not Path(value).is_absolute():
            sections[key] = absolute_path(value)
    for key, value in sections.items():
        cfg = _replace_path(cfg, key.split("."), value)
    return cfg


def _replace_path(obj: Any, parts: list[str], value: Any) -> Any:
    if len(parts) == 1:
        return dataclasses.replace(obj, **{parts[0]: value})
    return dataclasses.replace(obj, **{parts[0]: _replace_path(getattr(obj, parts[0]), parts[1:], value)})


# --------------------------------------------------------------------------------------------
# Loading


def _read_yaml(path: Path) -> dict:
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: file not found") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(f"{path}: YAML syntax error{where}: {problem}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping of sections, got {type(data).__name__}")
    return data


def _merge(base: dict, top: dict, origins: dict, source: str, prefix: str = "") -> dict:
    """Deep-merge ``top`` over ``base``; record which source set each key path."""
    out = dict(base)
    for key, value in top.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value, origins, source, path + ".")
        else:
            out[key] = value
            _mark(origins, path, value, source)
    return out


def _mark(origins: dict, path: str, value: Any, source: str) -> None:
    origins[path] = source
    if isinstance(value, dict):
        for k, v in value.items():
            _mark(origins, f"{path}.{k}", v, source)


def _load_chain(path: Path, origins: dict, seen: tuple[Path, ...] = ()) -> dict:
    path = path.resolve()
    if path in seen:
        raise ConfigError(f"{path}: extends: circular chain {' -> '.join(map(str, seen + (path,)))}")
    data = _read_yaml(path)
    parent = data.pop("extends", None)
    base: dict = {}
    if parent is not None:
        if not isinstance(parent, str):
            raise ConfigError(f"{path}: extends: must be a file name, got {parent!r}")
        base = _load_chain(path.parent / parent, origins, seen + (path,))
    return _merge(base, _anchor_paths(data, path.parent), origins, str(path))


def parse_override(text: str) -> tuple[str, Any]:
    """``a.b.c=value`` -> ("a.b.c", YAML-parsed value)."""
    key, sep, raw = text.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ConfigError(f"--set {text!r}: expected key.path=value, e.g. uad.num_urgent=4")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError:
        raise ConfigError(f"--set {key}: cannot parse value {raw!r} as YAML") from None
    return key, value


def _nest(key: str, value: Any) -> dict:
    out: Any = value
    for part in reversed(key.split(".")):
        out = {part: out}
    return out


def load_config(
    path: str | Path = DEFAULT_CONFIG,
    overrides: typing.Sequence[str] = (),
    calibration_dir: str | Path | None = None,
) -> Config:
    """Load, merge and validate a config; raises ConfigError with a one-line message."""
    path = Path(path)
    origins: dict[str, str] = {}
    data = _load_chain(path, origins)

    robot = data.get("robot")
    robot_id = robot.get("id", RobotConfig.id) if isinstance(robot, dict) else None
    cal_dir = Path(calibration_dir) if calibration_dir is not None else CONFIG_DIR / "calibration"
    cal_path = None
    if isinstance(robot_id, str) and (cal_dir / f"{robot_id}.yaml").exists():
        cal_path = cal_dir / f"{robot_id}.yaml"
        data = _merge(data, _calibration_overlay(cal_path), origins, str(cal_path))

    for text in overrides:
        key, value = parse_override(text)
        data = _merge(data, _anchor_paths(_nest(key, value), Path.cwd()), origins, "--set")

    cfg = _build(data, origins, str(path.resolve()))
    calibrated = tuple(sorted(k for k, source in origins.items() if cal_path is not None and source == str(cal_path)))
    cfg = dataclasses.replace(cfg, cameras=_bound_cameras(cfg), sources=tuple(sorted(set(origins.values()))),
                              calibrated=calibrated)  # fmt: skip
    cfg = _absolute_defaults(cfg)
    validate(cfg, origins, str(path.resolve()))
    return cfg


def require_calibration(cfg: Config) -> None:
    """Raise ConfigError if this config may not drive the arm from a policy or LeRobot yet."""
    reason = calibration_refusal(cfg)
    if reason:
        raise ConfigError(reason)


def calibration_refusal(cfg: Config) -> str | None:
    """Why this config may not run a policy yet (``safety.require_calibration``), or None. A config without
    the requirement drives only a simulator: its limits and box are a simulator's."""
    if not cfg.safety.require_calibration:
        if not is_loopback(cfg.robot.address):
            return (
                f"robot.address {cfg.robot.address} is not the simulator's loopback, but this config has no "
                "safety.require_calibration: drive a real arm with a real config (as configs/real.yaml)"
            )
        return None
    missing = []
    offset_keys = ("robot.tool_offset.translation_m", "robot.tool_offset.rotation_axis_angle_rad")
    if not all(k in cfg.calibrated for k in offset_keys) or not any(cfg.robot.tool_offset.translation_m):
        missing.append("robot.tool_offset (`nova-uad calibrate tcp`)")
    if "safety.workspace_box_m" not in cfg.calibrated:
        missing.append("safety.workspace_box_m (`nova-uad calibrate workspace`)")
    if not missing:
        return None
    return (f"safety.require_calibration: {' and '.join(missing)} must come from this arm's calibration "
            f"(configs/calibration/{cfg.robot.id}.yaml) before a policy drives it")  # fmt: skip


def _bound_cameras(cfg: Config) -> tuple[CameraConfig, ...]:
    """Camera roles bound to stable device paths by `calibrate cameras` replace the configured source."""
    out = []
    for cam in cfg.cameras:
        bound = cfg.camera_calibration.get(cam.name)
        out.append(dataclasses.replace(cam, source=bound.source) if bound and bound.source else cam)
    return tuple(out)


INTERNAL_FIELDS = ("sources", "calibrated")


def is_loopback(host: str) -> bool:
    """A loopback address literal or localhost (no name is looked up)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _calibration_overlay(path: Path) -> dict:
    data = _read_yaml(path)
    meta = {k: data.pop(k) for k in CALIBRATION_META_KEYS if k in data}
    del meta  # date, tool version and residuals are for people; the loader keeps only the values
    for section, body in data.items():
        if not isinstance(body, dict):
            raise ConfigError(f"{path}: {section}: must be a mapping")
        for key in body:
            full = f"{section}.{key}"
            if full not in CALIBRATION_KEYS and f"{section}.*" not in CALIBRATION_KEYS:
                raise ConfigError(f"{path}: {full}: a calibration overlay may set only {', '.join(CALIBRATION_KEYS)}")
    return data


# --------------------------------------------------------------------------------------------
# Typed conversion


def _describe(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if tp is bool:
        return "true or false"
    if tp is int:
        return "an integer"
    if tp is float:
        return "a number"
    if tp is str:
        return "a string"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_describe(args[0])}"
        return f"a list of {len(args)} items"
    if origin is dict:
        return "a mapping"
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    return str(tp)


def _source_of(origins: dict, path: str, default_src: str) -> str:
    """The file (or --set) that set ``path`` or its nearest parent."""
    probe = path
    while probe:
        if probe in origins:
            return origins[probe]
        probe = re.sub(r"(\[\d+\]|\.?[^.\[]+)$", "", probe)
    return default_src


# Type coercion is pydantic's: the merged YAML data, as JSON, validated in strict mode against the frozen
# dataclasses (a YAML list is a JSON array for a tuple; no string becomes a number, no number a bool, no
# float an integer). Its first error becomes one line naming the source, the key, the value as written and
# what is allowed; the ranges in the fields' metadata are checked on the result.
_UNSUPPORTED = "\x00unsupported"  # stands in for a YAML value JSON has no form for (a date, bytes, a set)
_ABSENT = object()


@functools.cache
def _adapter() -> TypeAdapter:
    return TypeAdapter(Config)


def _as_json(value: Any, tp: Any, path: str, origins: dict, src: str) -> Any:
    """``value`` in JSON's terms. A mapping key that is not a string is refused here, as an unknown key of a
    dataclass or a bad name in a mapping of names (JSON would make it a string)."""
    while _is_optional(tp):
        tp = next(a for a in typing.get_args(tp) if a is not type(None))
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (list, tuple)):
        args = typing.get_args(tp) if typing.get_origin(tp) is tuple else ()
        items = [args[0]] * len(value) if len(args) == 2 and args[1] is Ellipsis else [*args, *[Any] * len(value)]
        return [_as_json(v, item, f"{path}[{i}]", origins, src) for i, (v, item) in enumerate(zip(value, items))]
    if isinstance(value, dict):
        hints = typing.get_type_hints(tp) if dataclasses.is_dataclass(tp) else {}
        of_names = typing.get_args(tp)[1] if typing.get_origin(tp) is dict else Any
        out = {}
        for key, v in value.items():
            full = f"{path}.{key}" if path else str(key)
            if not isinstance(key, str):
                if dataclasses.is_dataclass(tp):
                    raise _refusal({"type": "unexpected_keyword_argument", "loc": (key,)}, {}, origins, src, tp, path)
                raise _bad(origins, src, full, key, "a non-empty string")
            out[key] = _as_json(v, hints.get(key, Any) if hints else of_names, full, origins, src)
        return out
    return {_UNSUPPORTED: repr(value)}


def _is_optional(tp: Any) -> bool:
    args = typing.get_args(tp)
    return typing.get_origin(tp) in (typing.Union, types.UnionType) and type(None) in args and len(args) == 2


def _refusal(error: dict, data: Any, origins: dict, src: str, tp: Any = None, path: str = "") -> ConfigError:
    """pydantic's ``error`` as the one-line ConfigError: the type and the value as written are found by
    walking the dataclasses and the data along the error's location (from ``tp`` at ``path``)."""
    kind, loc = error["type"], error["loc"]
    tp, value, parent = tp or Config, data, ""
    for i, part in enumerate(loc):
        last = i == len(loc) - 1
        while _is_optional(tp):  # a non-null value keeps the precise error of its type
            tp = next(a for a in typing.get_args(tp) if a is not type(None))
        if typing.get_origin(tp) in (typing.Union, types.UnionType):
            break  # the value fits none of the union's types
        key = part
        if dataclasses.is_dataclass(tp):
            full = f"{path}.{key}" if path else str(key)
            if kind == "unexpected_keyword_argument" and last:
                if part == _UNSUPPORTED:
                    break
                allowed = ", ".join(f.name for f in dataclasses.fields(tp) if f.name not in INTERNAL_FIELDS)
                return ConfigError(
                    f"{_source_of(origins, full, src)}: {full}: unknown key; allowed keys here: {allowed}"
                )
            parent, path = path, full
            tp = typing.get_type_hints(tp)[part]
            value = value.get(part, _ABSENT) if isinstance(value, dict) else _ABSENT
        elif typing.get_origin(tp) is tuple:
            args = typing.get_args(tp)
            fixed = not (len(args) == 2 and args[1] is Ellipsis)
            if fixed and kind == "missing" and last:
                return _bad(origins, src, path, value, f"a list of exactly {len(args)} items")
            tp = args[part] if fixed else args[0]
            value = value[part] if isinstance(value, list) and part < len(value) else _ABSENT
            parent, path = path, f"{path}[{part}]"
        elif typing.get_origin(tp) is dict:
            if i + 1 < len(loc) and loc[i + 1] == "[key]":
                return _bad(origins, src, f"{path}.{key}", key, "a non-empty string")
            tp = typing.get_args(tp)[1]
            value = value.get(part, _ABSENT) if isinstance(value, dict) else _ABSENT
            parent, path = path, f"{path}.{key}"
        else:
            break
    while _is_optional(tp):
        tp = next(a for a in typing.get_args(tp) if a is not type(None))
    if kind == "missing":
        return ConfigError(f"{_source_of(origins, parent, src)}: {path}: missing required key")
    if kind == "too_long" and typing.get_origin(tp) is tuple:
        return _bad(origins, src, path, value, f"a list of exactly {len(typing.get_args(tp))} items")
    allowed = {"finite_number": "a finite number", "string_type": "a non-empty string",
               "string_too_short": "a non-empty string"}.get(kind) or _describe(tp)  # fmt: skip
    return _bad(origins, src, path or "<top level>", value, allowed)


def _bad(origins: dict, src: str, path: str, value: Any, allowed: str) -> ConfigError:
    return ConfigError(f"{_source_of(origins, path, src)}: {path}: bad value {value!r}; expected {allowed}")


def _check_ranges(value: Any, path: str, origins: dict, src: str, bounds: tuple | None = None) -> None:
    """The ``range`` metadata of every field, on the value or each of its elements."""
    if dataclasses.is_dataclass(value):
        for f in dataclasses.fields(value):
            if f.name not in INTERNAL_FIELDS:
                full = f"{path}.{f.name}" if path else f.name
                _check_ranges(getattr(value, f.name), full, origins, src, f.metadata.get("range"))
    elif isinstance(value, tuple):
        for i, v in enumerate(value):
            _check_ranges(v, f"{path}[{i}]", origins, src, bounds)
    elif isinstance(value, dict):
        for k, v in value.items():
            _check_ranges(v, f"{path}.{k}", origins, src)
    elif bounds is not None and isinstance(value, (int, float)) and not isinstance(value, bool):
        lo, hi, lo_open = bounds
        if (lo is not None and (value <= lo if lo_open else value < lo)) or (hi is not None and value > hi):
            left = "(" if lo_open else "["
            where = _source_of(origins, path, src)
            raise ConfigError(f"{where}: {path}: value {value!r} out of range; allowed {left}{lo}, {hi}]")


def _build(data: Any, origins: dict, src: str) -> Config:
    """The Config the merged data describes, or the ConfigError of its first problem."""
    if not isinstance(data, dict):
        raise _bad(origins, src, "<top level>", data, "a mapping")
    for key in INTERNAL_FIELDS:  # set by the loader, never by a file
        if key in data:
            raise _refusal({"type": "unexpected_keyword_argument", "loc": (key,)}, data, origins, src)
    try:
        cfg = _adapter().validate_json(json.dumps(_as_json(data, Config, "", origins, src)))
    except ValidationError as exc:
        raise _refusal(exc.errors()[0], data, origins, src) from None
    _check_ranges(cfg, "", origins, src)
    return cfg


# --------------------------------------------------------------------------------------------
# Cross-field validation


def urdf_joint_limits(urdf_path: Path = URDF_PATH) -> list[tuple[float, float]]:
    root = ET.parse(urdf_path).getroot()
    limits = {}
    for joint in root.iter("joint"):
        lim = joint.find("limit")
        if lim is not None:
            limits[joint.get("name")] = (float(lim.get("lower")), float(lim.get("upper")))
    return [limits[name] for name in JOINT_NAMES]


def validate(cfg: Config, origins: dict | None = None, src: str = "<config>") -> None:
    origins = origins or {}

    def refuse(path: str, msg: str) -> typing.NoReturn:
        raise ConfigError(f"{_source_of(origins, path, src)}: {path}: {msg}")

    r, p, u, s = cfg.robot, cfg.policy, cfg.uad, cfg.safety
    for name in ("home_joints_rad", "max_velocity_rad_s"):
        if any(not math.isfinite(v) for v in getattr(r, name)):
            refuse(f"robot.{name}", "values must be finite")

    if len(r.joint_limits_rad) != 6:
        refuse("robot.joint_limits_rad", f"needs 6 [lower, upper] pairs, got {len(r.joint_limits_rad)}")
    for i, ((lo, hi), (ulo, uhi)) in enumerate(zip(r.joint_limits_rad, urdf_joint_limits())):
        if not lo < hi:
            refuse(f"robot.joint_limits_rad[{i}]", f"lower {lo} must be below upper {hi}")
        if lo < ulo or hi > uhi:
            refuse(
                f"robot.joint_limits_rad[{i}]",
                f"[{lo}, {hi}] is wider than the URDF's [{ulo}, {uhi}] for {JOINT_NAMES[i]} (unsafe)",
            )
    for i, (q, (lo, hi)) in enumerate(zip(r.home_joints_rad, r.joint_limits_rad)):
        if not lo <= q <= hi:
            refuse(f"robot.home_joints_rad[{i}]", f"{q} is outside the joint limits [{lo}, {hi}]")

    min_t = MIN_SERVO_PERIOD_S[r.firmware]
    if r.servo_period_s < min_t:
        refuse(
            "robot.servo_period_s",
            f"{r.servo_period_s} s is below the smallest ServoJ t firmware {r.firmware} accepts ({min_t} s)",
        )
    if r.servo_period_s >= 1.0 / p.action_rate_hz:
        refuse("robot.servo_period_s", f"{r.servo_period_s} s must be shorter than the action period 1/action_rate_hz")

    lo_box, hi_box = s.workspace_box_m
    if not all(a < b for a, b in zip(lo_box, hi_box)):
        refuse(
            "safety.workspace_box_m", f"min corner {list(lo_box)} must be below max corner {list(hi_box)} on every axis"
        )

    if p.executed_actions > p.chunk_size:
        refuse("policy.executed_actions", f"S={p.executed_actions} cannot exceed the chunk size H={p.chunk_size}")
    names = [c.name for c in cfg.cameras]
    if len(set(names)) != len(names):
        refuse("cameras", f"camera names must be unique, got {names}")
    for key, cam in p.features.images.items():
        if cam not in names:
            refuse(f"policy.features.images.{key}", f"camera {cam!r} is not in cameras ({', '.join(names) or 'none'})")
    _validate_layout(p, refuse)
    _validate_gripper(cfg.gripper, refuse)

    for name, cal in cfg.camera_calibration.items():
        if name not in names:
            refuse(f"camera_calibration.{name}", f"no camera named {name!r} in cameras ({', '.join(names) or 'none'})")
        if cal.camera_matrix is not None:
            k = cal.camera_matrix
            if not (k[0][0] > 0 and k[1][1] > 0 and k[2] == (0.0, 0.0, 1.0) and k[1][0] == 0 and k[0][1] == 0):
                refuse(
                    f"camera_calibration.{name}.camera_matrix",
                    f"{k} is not a pinhole matrix [[fx,0,cx],[0,fy,cy],[0,0,1]]",
                )
            if cal.distortion is None or cal.width is None or cal.height is None:
                refuse(f"camera_calibration.{name}", "camera_matrix needs distortion, width and height")

    if u.mode == "uad":
        if u.urgent_steps >= u.num_steps:
            refuse("uad.urgent_steps", f"K={u.urgent_steps} must be below N={u.num_steps} in uad mode")
        if u.num_urgent != "auto":
            if not 1 <= u.num_urgent < p.executed_actions:
                refuse(
                    "uad.num_urgent", f"U={u.num_urgent} must be in 1..S-1 = 1..{p.executed_actions - 1} in uad mode"
                )
    if u.ghost_correction:
        if not u.reconcile:
            refuse("uad.ghost_correction", "GAC needs ghost actions, which only exist with uad.reconcile: true")
        if p.action_representation not in INCREMENTAL_REPRESENTATIONS:
            refuse(
                "uad.ghost_correction",
                f"GAC applies only to incremental actions ({', '.join(INCREMENTAL_REPRESENTATIONS)}), "
                f"not {p.action_representation}; chunk-relative actions use UAER + TR",
            )


STATE_SIZES = {"joint_positions": 6, "joint_velocities": 6, "tool_position": 3, "tool_rotation": 3, "gripper": 1}


def _validate_layout(p: PolicyConfig, refuse) -> None:
    for i, comp in enumerate(p.features.state):
        if comp.size != STATE_SIZES[comp.name]:
            size = STATE_SIZES[comp.name]
            refuse(f"policy.features.state[{i}].size", f"{comp.name} has {size} values, not {comp.size}")
    layout = p.features.action_layout
    dim = p.features.action_dim
    used: list[int] = []
    for name in ("translation", "rotation", "joints", "gripper"):
        idx = getattr(layout, name)
        for i in idx:
            if not 0 <= i < dim:
                refuse(f"policy.features.action_layout.{name}", f"index {i} outside action_dim {dim}")
        used += list(idx)
    if len(set(used)) != len(used):
        refuse("policy.features.action_layout", f"an index is used twice: {used}")
    rep = p.action_representation
    if rep.startswith("ee_"):
        if len(layout.translation) != 3 or len(layout.rotation) != 3:
            refuse("policy.features.action_layout", f"{rep} needs 3 translation and 3 rotation indices")
    else:
        if len(layout.joints) != 6:
            refuse("policy.features.action_layout.joints", f"{rep} needs 6 joint indices")


# --------------------------------------------------------------------------------------------
# Output


def to_dict(obj: Any) -> Any:
    """Plain YAML-able form of a config (tuples become lists)."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj) if f.name not in INTERNAL_FIELDS}
    if isinstance(obj, (tuple, list)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def dump_yaml(cfg: Config) -> str:
    return yaml.safe_dump(to_dict(cfg), sort_keys=False, default_flow_style=None)
