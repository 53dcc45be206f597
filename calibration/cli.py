"""`nova-uad calibrate cameras|intrinsics|hand-eye|tcp|home|workspace`.

Each tool moves the arm only through ``move_to_joints`` (slow, limit-checked) or lets the
operator hand-guide it in drag mode, and writes the per-robot overlay
``configs/calibration/<robot.id>.yaml`` (the previous one is kept). With ``--mock`` everything
runs on the simulator, whose synthetic cameras render a checkerboard with a known camera model
(a board a hand waves in front of the camera, or one fixed on the table for the wrist camera and
held by the gripper for the front one when the arm moves); in drag mode there, typing
``q J1 J2 J3 J4 J5 J6`` (rad) places the simulated arm as a hand would. The mock's cameras
capture at their sensor's 640x480 (the sim's 224 px streams are too coarse for a 9x6 board);
intrinsics are then scaled to the configured size, and the scaling is printed. Artefacts (the
contact sheet) go under the calibration directory, never the current one.
"""

from __future__ import annotations

import contextlib
import dataclasses
import time
from pathlib import Path

import cv2
import numpy as np
import pinocchio as pin

from app.commands.console import Operator
from app.config import CONFIG_DIR, Config, load_config
from app.control.safety import SafetyViolation
from app.errors import UserError
from app.runtime import SimWorld, connect_hardware
from calibration.board import Board, board_pose, detect, sharpness
from calibration.handeye import eye_in_hand, eye_to_hand, viewing_poses
from calibration.intrinsics import (
    DUPLICATE_PX,
    MIN_SHARPNESS,
    CalibrationError,
    calibrate_intrinsics,
    scale_camera_matrix,
)
from calibration.overlay import write_overlay
from calibration.tcp import pivot, workspace_box
from drivers.dobot.protocol import DobotError

SETTLE_S = 0.3
MOCK_CAMERA_SIZE = (640, 480)  # the mock sensor's size (as the real cameras'); the sim's 224 px is too coarse
MOCK_CAMERA_FPS = 10  # enough for still views; rendering at 30 fps would take the CPU the mock's servo model needs
MAX_TOOL_OFFSET_M = 0.5  # a Nova 2 tool is well under this; beyond it, a unit mistake (mm for m)
MAX_TOOL_ROTATION_RAD = np.pi  # an axis-angle beyond pi is the same rotation the other way: a mistake


def _capture_size(args, cfg: Config, camera: str) -> tuple[int, int]:
    if args.mock:
        return MOCK_CAMERA_SIZE
    c = next(c for c in cfg.cameras if c.name == camera)
    return (c.width, c.height)


@contextlib.contextmanager
def _session(args, cfg: Config, board_camera: str | None = None, scene: str = "mounted"):
    """The arm, cameras and gripper; on the mock, ``board_camera`` renders the calibration ``scene``."""
    if args.mock:
        w, h = MOCK_CAMERA_SIZE
        cameras = tuple(dataclasses.replace(c, width=w, height=h, fps=MOCK_CAMERA_FPS) for c in cfg.cameras)
        cfg = dataclasses.replace(cfg, cameras=cameras)
    world = SimWorld(cfg) if args.mock else contextlib.nullcontext()
    with world:
        run_cfg = world.config() if args.mock else cfg
        factory = None
        if args.mock:

            def factory(arm, kinematics):
                plain = SimWorld.synthetic_factory(arm, kinematics)
                board = SimWorld.synthetic_factory(arm, kinematics, calibration_board=scene)
                return lambda name, *size: (board if name == board_camera else plain)(name, *size)

        hw = connect_hardware(run_cfg, factory)
        try:
            yield run_cfg, hw, world
        finally:
            hw.close()


def _board(args) -> Board:
    try:
        cols, rows = (int(v) for v in args.board.lower().split("x"))
    except ValueError:
        raise UserError(f"--board {args.board!r}: expected COLSxROWS of inner corners, e.g. 9x6") from None
    return Board(cols, rows, args.square_m)


def _camera(cfg: Config, hw, name: str):
    if name not in hw.cameras:
        raise UserError(f"no camera named {name!r} (configured: {', '.join(hw.cameras) or 'none'})")
    return hw.cameras[name]


def _write(args, cfg: Config, updates: dict, tool: str, residuals: dict) -> int:
    path = write_overlay(Path(args.config), cfg.robot.id, updates, tool, residuals,
                         Path(args.calibration_dir) if args.calibration_dir else None)  # fmt: skip
    print(f"wrote {path}")
    return 0


def _move(cfg, hw, q) -> None:
    try:
        hw.arm.move_to_joints(q)  # slow and limit-checked, in the controller process
    except (SafetyViolation, DobotError, RuntimeError, ConnectionError) as exc:
        raise UserError(f"calibration move stopped: {exc}") from None
    time.sleep(SETTLE_S)


def _calibration_dir(args) -> Path:
    return Path(args.calibration_dir) if args.calibration_dir else CONFIG_DIR / "calibration"


def _pivot_in_tool(args, board: Board, frame: np.ndarray, k: np.ndarray | None = None, dist=None) -> np.ndarray:
    """Where to turn the tool about so the board stays in view: the board for a wrist camera, else the tool.

    The wrist camera is taken to sit near the tool and look along its z axis; the board's distance
    comes from its pose when the intrinsics are known, else from its size with a focal length of
    one image width (a 60-degree lens: a rough guess is enough to keep the board in view).
    """
    if args.camera != "wrist":
        return np.zeros(3)
    corners = detect(board, frame)
    if corners is None:
        raise UserError(f"no {board.inner_cols}x{board.inner_rows} board in the wrist camera's view at the home pose; "
                        "put it there first")  # fmt: skip
    if k is not None:
        return np.array([0.0, 0.0, board_pose(board, corners, k, dist).translation[2]])
    span_px = np.linalg.norm(corners[board.inner_cols - 1] - corners[0])
    return np.array([0.0, 0.0, frame.shape[1] * (board.inner_cols - 1) * board.square_m / span_px])


def _frame(stream) -> np.ndarray:
    time.sleep(2.0 / max(1, stream.camera.fps or 30))
    return stream.latest()[0]


def _drag_points(operator: Operator, hw, world, what: str, minimum: int) -> list[np.ndarray]:
    """Hand-guided joint configurations, one per Enter, until 'done'."""
    hw.arm.start_drag()
    points = []
    try:
        while True:
            line = operator.ask(f"hand-guide the arm to {what} {len(points) + 1}, then Enter ('done' to finish): ")
            if line.lower() == "done":
                if len(points) >= minimum:
                    break
                operator.say(f"  need at least {minimum}")
                continue
            if line.startswith("q ") and world is not None and hasattr(world, "mock"):
                world.mock.call("set_joints", [float(v) for v in line.split()[1:]])  # the mock's stand-in for a hand
                time.sleep(0.05)
            points.append(hw.arm.state().q_rad)
    finally:
        hw.arm.stop_drag()
    return points


def _listed_cameras(args) -> list[tuple[str, str]]:
    """(source to bind, description) per camera, as the listing prints them: the mock's or V4L2's colour nodes."""
    if args.mock:
        from drivers.mock.cameras import SyntheticCamera

        found = SyntheticCamera.find_cameras()
        return [(c["id"], f"{c['name']}: renders the view of the role bound to it") for c in found]
    from drivers.cameras.discovery import colour_cameras, discover

    devices = colour_cameras(discover(Path(args.sysfs_root), Path(args.by_id_root)))
    return [(d.stable_path, f"{d.node}, {d.name}" + (f" RealSense {d.realsense_model}" if d.realsense_model else ""))
            for d in devices]  # fmt: skip


def _grab(args, cfg: Config, role: str, source: str) -> np.ndarray | None:
    """One frame from a source (None if it does not deliver), at the size the config gives the role."""
    camera = next((c for c in cfg.cameras if c.name == role), None)
    width, height, fps = (camera.width, camera.height, camera.fps) if camera else (640, 480, 30)
    if source == "synthetic":
        if not args.mock:
            return None  # only the simulator renders it
        from app.control.kinematics import Nova2Kinematics
        from drivers.mock.cameras import SyntheticCamera, SyntheticCameraConfig

        view = "wrist" if role == "wrist" else "front"
        home = np.asarray(cfg.robot.home_joints_rad)
        return SyntheticCamera(SyntheticCameraConfig(fps=fps, width=width, height=height, view=view), lambda: home,
                               Nova2Kinematics()).read()  # fmt: skip
    cap = cv2.VideoCapture(source)
    try:
        ok, frame = cap.read() if cap.isOpened() else (False, None)
    finally:
        cap.release()
    return frame if ok else None


def cmd_cameras(args, cfg: Config) -> int:
    listed = _listed_cameras(args)
    if not listed:
        print("no colour cameras found" + ("" if args.mock else " (V4L2; on the simulator add --mock)"))
    tiles = []
    for i, (source, description) in enumerate(listed):
        print(f"[{i}] {source}  ({description})")
        frame = _grab(args, cfg, cfg.cameras[i].name if i < len(cfg.cameras) else "", source)
        tile = cv2.resize(frame, (320, 240)) if frame is not None else np.zeros((240, 320, 3), np.uint8)
        label = description.split(",")[0].split(":")[0][:28]  # the camera, without the explanation
        cv2.putText(tile, f"[{i}] {label}", (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (0, 255, 0), 2)
        tiles.append(tile)
    if tiles:
        sheet = Path(args.sheet) if args.sheet else _calibration_dir(args) / f"{cfg.robot.id}-cameras.png"
        sheet.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(sheet), np.hstack(tiles))
        print(f"wrote {sheet}")
    if not args.bind:
        return 0
    roles = {}
    names = [c.name for c in cfg.cameras]
    for bind in args.bind:
        role, sep, chosen = bind.partition("=")
        if not sep or not chosen:
            raise UserError(f"--bind {bind!r}: expected ROLE=INDEX or ROLE=PATH as the listing prints them")
        if role not in names:
            raise UserError(f"--bind {role}: no camera named {role!r} in the config ({', '.join(names)})")
        if chosen.isdigit():
            if int(chosen) >= len(listed):
                raise UserError(f"--bind {bind}: no camera [{chosen}] in the listing above ({len(listed)} listed)")
            chosen = listed[int(chosen)][0]
        if _grab(args, cfg, role, chosen) is None:
            raise UserError(f"--bind {bind}: {chosen} delivers no frame; bind an index or a path the listing prints"
                            + ("" if args.mock or chosen != "synthetic" else " (synthetic needs --mock)"))  # fmt: skip
        roles[role] = {"source": chosen}
        print(f"{role}: {chosen}")
    return _write(args, cfg, {"camera_calibration": roles}, "cameras", {})


def cmd_intrinsics(args, cfg: Config) -> int:
    board = _board(args)
    scene = "mounted" if args.move_arm else "waved"  # the mock: the arm moves, or a hand waves the board
    kept: list[np.ndarray] = []
    frames: list[np.ndarray] = []
    with _session(args, cfg, args.camera, scene) as (run_cfg, hw, world):
        stream = _camera(run_cfg, hw, args.camera)
        deadline = time.monotonic() + args.seconds
        poses = None
        if args.move_arm:
            home = np.asarray(run_cfg.robot.home_joints_rad)
            _move(run_cfg, hw, home)
            pivot_in_tool = _pivot_in_tool(args, board, _frame(stream))
            poses = iter(viewing_poses(hw.kinematics, home, pivot_in_tool, *run_cfg.safety.workspace_box_m,
                                       3 * args.views))  # fmt: skip
        while len(kept) < args.views and time.monotonic() < deadline:
            if poses is not None:
                q = next(poses, None)
                if q is None:
                    break
                _move(run_cfg, hw, q)
            else:
                time.sleep(0.5)
            frame = _frame(stream)
            corners = detect(board, frame) if sharpness(frame) >= MIN_SHARPNESS else None
            if corners is None:
                continue
            if any(np.mean(np.linalg.norm(corners - c, axis=1)) < DUPLICATE_PX for c in kept):
                continue  # the same view again adds nothing: not counted
            kept.append(corners)
            frames.append(frame)
            print(f"view {len(kept)}/{args.views}")
        if poses is not None:
            _move(run_cfg, hw, np.asarray(run_cfg.robot.home_joints_rad))
    try:
        result = calibrate_intrinsics(board, frames, min_views=min(8, args.views))
    except CalibrationError as exc:
        raise UserError(f"intrinsics: {exc}") from None
    print(f"RMS reprojection error {result.rms_px:.3f} px over {result.used} views; per view: "
          + " ".join(f"{e:.2f}" for e in result.per_view_px))  # fmt: skip
    if result.rms_px > args.max_rms_px:
        raise UserError(f"intrinsics: RMS {result.rms_px:.3f} px is above --max-rms-px {args.max_rms_px}; not saved")
    captured = (result.width, result.height)
    configured = next((c.width, c.height) for c in cfg.cameras if c.name == args.camera)
    k = scale_camera_matrix(result.camera_matrix, captured, configured)
    if captured != configured:
        print(f"captured at {captured[0]}x{captured[1]}, camera {args.camera} is configured at "
              f"{configured[0]}x{configured[1]}: intrinsics scaled by {configured[0] / captured[0]:.4f} (x) and "
              f"{configured[1] / captured[1]:.4f} (y) to the configured size")  # fmt: skip
    print(f"at {configured[0]}x{configured[1]}: fx {k[0, 0]:.1f} fy {k[1, 1]:.1f} cx {k[0, 2]:.1f} cy {k[1, 2]:.1f}; "
          f"distortion {result.distortion.round(4)}")  # fmt: skip
    body = {"width": configured[0], "height": configured[1], "camera_matrix": k.tolist(),
            "distortion": result.distortion.tolist(), "rms_px": result.rms_px}  # fmt: skip
    residuals = {args.camera: {"rms_px": result.rms_px, "per_view_px": result.per_view_px,
                               "captured_size": list(captured)}}  # fmt: skip
    return _write(args, cfg, {"camera_calibration": {args.camera: body}}, "intrinsics", residuals)


def cmd_hand_eye(args, cfg: Config) -> int:
    board = _board(args)
    cal = cfg.camera_calibration.get(args.camera)
    if cal is None or cal.camera_matrix is None:
        raise UserError(f"hand-eye: camera {args.camera!r} has no intrinsics yet; run calibrate intrinsics first")
    capture = _capture_size(args, cfg, args.camera)
    k = scale_camera_matrix(np.array(cal.camera_matrix), (cal.width, cal.height), capture)
    dist = np.array(cal.distortion)
    if capture != (cal.width, cal.height):
        print(f"intrinsics from {cal.width}x{cal.height} scaled to the {capture[0]}x{capture[1]} capture")
    wrist = args.camera == "wrist"
    operator = Operator(interactive=args.drag)
    tools, boards = [], []
    with _session(args, cfg, args.camera) as (run_cfg, hw, world):
        stream = _camera(run_cfg, hw, args.camera)
        candidates = None
        if not args.drag:
            home = np.asarray(run_cfg.robot.home_joints_rad)
            _move(run_cfg, hw, home)
            pivot_in_tool = _pivot_in_tool(args, board, _frame(stream), k, dist)
            candidates = iter(viewing_poses(hw.kinematics, home, pivot_in_tool, *run_cfg.safety.workspace_box_m,
                                            2 * args.poses, seed=1))  # fmt: skip
        while len(tools) < args.poses:
            if candidates is None:
                _drag_points(operator, hw, world, "hand-eye pose", 1)
            else:
                q = next(candidates, None)
                if q is None:
                    break
                _move(run_cfg, hw, q)
            corners = detect(board, _frame(stream))
            if corners is None:
                continue
            tools.append(hw.kinematics.fk(hw.arm.state().q_rad))
            boards.append(board_pose(board, corners, k, dist))
            print(f"pose {len(tools)}/{args.poses}")
        if not args.drag:
            _move(run_cfg, hw, np.asarray(run_cfg.robot.home_joints_rad))
    try:
        result = (eye_in_hand if wrist else eye_to_hand)(tools, boards)
    except CalibrationError as exc:
        raise UserError(f"hand-eye: {exc}") from None
    t, r = result.transform.translation, pin.log3(result.transform.rotation)
    print(f"{'tool_T_cam' if wrist else 'base_T_cam'}: translation {t.round(4).tolist()} m, rotation "
          f"{r.round(4).tolist()} rad; consistency residuals {result.position_residual_m * 1000:.2f} mm, "
          f"{result.rotation_residual_rad * 1000:.2f} mrad over {result.poses} poses")  # fmt: skip
    if result.position_residual_m > args.max_residual_m:
        raise UserError(f"hand-eye: residual {result.position_residual_m * 1000:.1f} mm is above "
                        f"{args.max_residual_m * 1000:.1f} mm; not saved")  # fmt: skip
    body = {"extrinsics": {"mount": result.mount, "translation_m": t.tolist(), "rotation_axis_angle_rad": r.tolist()}}
    return _write(args, cfg, {"camera_calibration": {args.camera: body}}, "hand-eye",
                  {args.camera: {"position_m": result.position_residual_m,
                                 "rotation_rad": result.rotation_residual_rad, "poses": result.poses}})  # fmt: skip


def _check_tool_offset(translation_m: np.ndarray, rotation_rad: np.ndarray) -> None:
    distance = float(np.linalg.norm(translation_m))
    if distance > MAX_TOOL_OFFSET_M:
        raise UserError(f"tcp: the tool tip {distance:.3f} m from the flange is beyond {MAX_TOOL_OFFSET_M} m (a Nova 2 "
                        "tool is well under that; the offset is in metres, not mm); not saved")  # fmt: skip
    angle = float(np.linalg.norm(rotation_rad))
    if angle > MAX_TOOL_ROTATION_RAD:
        raise UserError(f"tcp: rotation {angle:.3f} rad is beyond pi (an axis-angle in rad); not saved")


def cmd_tcp(args, cfg: Config) -> int:
    if args.offset is not None:
        if len(args.offset) not in (3, 6):
            raise UserError("--offset takes X Y Z or X Y Z RX RY RZ")
        values = [*args.offset, 0.0, 0.0, 0.0][:6]
        _check_tool_offset(np.array(values[:3]), np.array(values[3:]))
        print(f"tool offset {values[:3]} m, rotation {values[3:]} rad (axis-angle) from the spec")
        offset = {"translation_m": values[:3], "rotation_axis_angle_rad": values[3:]}
        return _write(args, cfg, {"robot": {"tool_offset": offset}}, "tcp", {"method": "spec"})
    if not args.pivot:
        raise UserError("tcp needs --offset X Y Z [RX RY RZ] or --pivot")
    operator = Operator(interactive=True)
    flange_cfg = load_config(args.config, [*args.overrides, "robot.tool_offset.translation_m=[0,0,0]",
                                           "robot.tool_offset.rotation_axis_angle_rad=[0,0,0]"])  # fmt: skip
    with _session(args, flange_cfg) as (run_cfg, hw, world):
        qs = _drag_points(operator, hw, world, "touch the pivot point, orientation", 4)
        flanges = [hw.kinematics.fk(q) for q in qs]
    try:
        tip, point, residual = pivot(flanges)
    except CalibrationError as exc:
        raise UserError(f"tcp: {exc}") from None
    print(f"tool tip {tip.round(4).tolist()} m in the flange frame; pivot point {point.round(4).tolist()} m; "
          f"residual {residual * 1000:.2f} mm")  # fmt: skip
    _check_tool_offset(tip, np.zeros(3))
    offset = {"translation_m": tip.tolist(), "rotation_axis_angle_rad": [0.0, 0.0, 0.0]}
    return _write(args, cfg, {"robot": {"tool_offset": offset}}, "tcp", {"method": "pivot", "rms_m": residual})


def cmd_home(args, cfg: Config) -> int:
    with _session(args, cfg) as (run_cfg, hw, world):
        q = hw.arm.state().q_rad
        tool = hw.kinematics.fk(q).translation
    print(f"current joints {np.round(q, 4).tolist()} rad ({np.round(np.degrees(q), 2).tolist()} deg); "
          f"tool at {np.round(tool, 3).tolist()} m")  # fmt: skip
    answer = Operator(interactive=True).ask("make these joints the home pose? [y/N] ")
    if answer.lower() not in ("y", "yes"):
        raise UserError("home pose not confirmed; nothing written")
    return _write(args, cfg, {"robot": {"home_joints_rad": q.tolist()}}, "home", {})


def cmd_workspace(args, cfg: Config) -> int:
    operator = Operator(interactive=True)
    with _session(args, cfg) as (run_cfg, hw, world):
        qs = _drag_points(operator, hw, world, "workspace corner", 2)
        points = [hw.kinematics.fk(q).translation for q in qs]
        home_tool = hw.kinematics.fk(np.asarray(run_cfg.robot.home_joints_rad)).translation
    try:
        box = workspace_box(points, args.margin_m)
    except CalibrationError as exc:
        raise UserError(f"workspace: {exc}") from None
    print(f"workspace box {np.round(box, 3).tolist()} m (margin {args.margin_m} m)")
    if not (np.all(home_tool > box[0]) and np.all(home_tool < box[1])):
        raise UserError(f"workspace: the box does not contain the tool at the home pose, "
                        f"{np.round(home_tool, 3).tolist()} m (every episode starts there); record corners around "
                        "it; not saved")  # fmt: skip
    return _write(args, cfg, {"safety": {"workspace_box_m": box}}, "workspace", {"corners": len(points)})


COMMANDS = {"cameras": cmd_cameras, "intrinsics": cmd_intrinsics, "hand-eye": cmd_hand_eye, "tcp": cmd_tcp,
            "home": cmd_home, "workspace": cmd_workspace}  # fmt: skip


def run(args) -> int:
    cfg = load_config(args.config, args.overrides, calibration_dir=args.calibration_dir)
    return COMMANDS[args.calibration](args, cfg)
