"""`nova-uad calibrate cameras|intrinsics|hand-eye|tcp|home|workspace`.

Each tool moves the arm only through ``move_to_joints`` (slow, limit-checked) or lets the
operator hand-guide it in drag mode, and writes the per-robot overlay
``configs/calibration/<robot.id>.yaml`` (the previous one is kept). With ``--mock`` everything
runs on the simulator, whose synthetic cameras render a checkerboard with a known camera model;
in drag mode there, typing ``q J1 J2 J3 J4 J5 J6`` (rad) places the simulated arm as a hand would.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import time
from pathlib import Path

import cv2
import numpy as np
import pinocchio as pin

from app.config import Config, load_config
from app.errors import UserError
from app.runtime.episode import connect_hardware
from app.runtime.operator import Operator
from app.runtime.session import SimWorld
from calibration.board import Board, board_pose, detect
from calibration.handeye import eye_in_hand, eye_to_hand, generate_poses
from calibration.intrinsics import CalibrationError, calibrate_intrinsics
from calibration.overlay import write_overlay
from calibration.tcp import pivot, workspace_box

SETTLE_S = 0.3


MOCK_CAMERA_SIZE = (640, 480)  # the real cameras' size; the sim runtime's 224 px is too coarse for a board


@contextlib.contextmanager
def _session(args, cfg: Config, calibration_board: bool = False):
    if args.mock:
        w, h = MOCK_CAMERA_SIZE
        cfg = dataclasses.replace(cfg, cameras=tuple(dataclasses.replace(c, width=w, height=h) for c in cfg.cameras))
    world = SimWorld(cfg) if args.mock else contextlib.nullcontext()
    with world:
        run_cfg = world.config() if args.mock else cfg
        factory = (
            functools.partial(SimWorld.synthetic_factory, calibration_board=calibration_board) if args.mock else None
        )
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
    hw.arm.move_to_joints(q)  # slow and limit-checked, in the controller process
    time.sleep(SETTLE_S)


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


def cmd_cameras(args, cfg: Config) -> int:
    from drivers.cameras.discovery import colour_cameras, discover

    devices = colour_cameras(discover(Path(args.sysfs_root), Path(args.by_id_root)))
    if not devices:
        print("no V4L2 colour cameras found")
    tiles = []
    for i, d in enumerate(devices):
        model = f" RealSense {d.realsense_model}" if d.realsense_model else ""
        print(f"[{i}] {d.stable_path}  ({d.node}, {d.name}{model})")
        cap = cv2.VideoCapture(d.node)
        ok, frame = cap.read() if cap.isOpened() else (False, None)
        cap.release()
        tile = cv2.resize(frame, (320, 240)) if ok else np.zeros((240, 320, 3), np.uint8)
        cv2.putText(tile, f"[{i}] {d.realsense_model or d.name[:24]}", (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                    (0, 255, 0), 2)  # fmt: skip
        tiles.append(tile)
    if tiles:
        cv2.imwrite(args.sheet, np.hstack(tiles))
        print(f"wrote {args.sheet}")
    if not args.bind:
        return 0
    roles = {}
    for bind in args.bind:
        role, sep, path = bind.partition("=")
        if not sep:
            raise UserError(f"--bind {bind!r}: expected ROLE=PATH or ROLE=INDEX")
        if path.isdigit() and int(path) < len(devices):
            path = devices[int(path)].stable_path
        if role not in {c.name for c in cfg.cameras}:
            raise UserError(f"--bind {role}: no camera named {role!r} in the config")
        roles[role] = {"source": path}
    return _write(args, cfg, {"camera_calibration": roles}, "cameras", {})


def cmd_intrinsics(args, cfg: Config) -> int:
    board = _board(args)
    with _session(args, cfg, calibration_board=True) as (run_cfg, hw, world):
        stream = _camera(run_cfg, hw, args.camera)
        frames = []
        deadline = time.monotonic() + args.seconds
        poses = None
        if args.move_arm:
            home = np.asarray(run_cfg.robot.home_joints_rad)
            poses = iter(generate_poses(hw.kinematics, home, *run_cfg.safety.workspace_box_m, 3 * args.views))
        while len(frames) < args.views and time.monotonic() < deadline:
            if poses is not None:
                q = next(poses, None)
                if q is None:
                    break
                _move(run_cfg, hw, q)
            else:
                time.sleep(0.5)
            frame = _frame(stream)
            if detect(board, frame) is not None:
                frames.append(frame)
                print(f"view {len(frames)}/{args.views}")
        if poses is not None:
            _move(run_cfg, hw, np.asarray(run_cfg.robot.home_joints_rad))
    try:
        result = calibrate_intrinsics(board, frames, min_views=min(8, args.views))
    except CalibrationError as exc:
        raise UserError(f"intrinsics: {exc}") from None
    print(f"RMS reprojection error {result.rms_px:.3f} px over {result.used} views; per view: "
          + " ".join(f"{e:.2f}" for e in result.per_view_px))  # fmt: skip
    k = result.camera_matrix
    print(
        f"fx {k[0, 0]:.1f} fy {k[1, 1]:.1f} cx {k[0, 2]:.1f} cy {k[1, 2]:.1f}; distortion {result.distortion.round(4)}"
    )
    if result.rms_px > args.max_rms_px:
        raise UserError(f"intrinsics: RMS {result.rms_px:.3f} px is above --max-rms-px {args.max_rms_px}; not saved")
    body = {"width": result.width, "height": result.height, "camera_matrix": k.tolist(),
            "distortion": result.distortion.tolist(), "rms_px": result.rms_px}  # fmt: skip
    return _write(args, cfg, {"camera_calibration": {args.camera: body}}, "intrinsics",
                  {args.camera: {"rms_px": result.rms_px, "per_view_px": result.per_view_px}})  # fmt: skip


def cmd_hand_eye(args, cfg: Config) -> int:
    board = _board(args)
    cal = cfg.camera_calibration.get(args.camera)
    if cal is None or cal.camera_matrix is None:
        raise UserError(f"hand-eye: camera {args.camera!r} has no intrinsics yet; run calibrate intrinsics first")
    k, dist = np.array(cal.camera_matrix), np.array(cal.distortion)
    wrist = args.camera == "wrist"
    operator = Operator(interactive=args.drag)
    tools, boards = [], []
    with _session(args, cfg, calibration_board=True) as (run_cfg, hw, world):
        stream = _camera(run_cfg, hw, args.camera)
        candidates = None
        if not args.drag:
            candidates = iter(generate_poses(hw.kinematics, np.asarray(run_cfg.robot.home_joints_rad),
                                             *run_cfg.safety.workspace_box_m, 4 * args.poses))  # fmt: skip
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


def cmd_tcp(args, cfg: Config) -> int:
    if args.offset is not None:
        if len(args.offset) not in (3, 6):
            raise UserError("--offset takes X Y Z or X Y Z RX RY RZ")
        values = [*args.offset, 0.0, 0.0, 0.0][:6]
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
    offset = {"translation_m": tip.tolist(), "rotation_axis_angle_rad": [0.0, 0.0, 0.0]}
    return _write(args, cfg, {"robot": {"tool_offset": offset}}, "tcp", {"method": "pivot", "rms_m": residual})


def cmd_home(args, cfg: Config) -> int:
    with _session(args, cfg) as (run_cfg, hw, world):
        q = hw.arm.state().q_rad
    print(f"home pose {np.round(q, 4).tolist()} rad")
    return _write(args, cfg, {"robot": {"home_joints_rad": q.tolist()}}, "home", {})


def cmd_workspace(args, cfg: Config) -> int:
    operator = Operator(interactive=True)
    with _session(args, cfg) as (run_cfg, hw, world):
        qs = _drag_points(operator, hw, world, "workspace corner", 2)
        points = [hw.kinematics.fk(q).translation for q in qs]
    try:
        box = workspace_box(points, args.margin_m)
    except CalibrationError as exc:
        raise UserError(f"workspace: {exc}") from None
    print(f"workspace box {np.round(box, 3).tolist()} m (margin {args.margin_m} m)")
    return _write(args, cfg, {"safety": {"workspace_box_m": box}}, "workspace", {"corners": len(points)})


COMMANDS = {"cameras": cmd_cameras, "intrinsics": cmd_intrinsics, "hand-eye": cmd_hand_eye, "tcp": cmd_tcp,
            "home": cmd_home, "workspace": cmd_workspace}  # fmt: skip


def run(args) -> int:
    cfg = load_config(args.config, args.overrides, calibration_dir=args.calibration_dir)
    return COMMANDS[args.calibration](args, cfg)
