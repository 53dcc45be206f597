"""`nova-uad replay DATASET_ROOT EPISODE`: a recorded episode's actions back on the arm, through the deployment path.

The episode's first pose is reached with the slow set-up move (``move_to_joints`` to the IK of its first
``observation.state`` pose, seeded with the home pose): the known start alignment. Then each stored action
goes, one action period each on the arm, to the ``dobot_nova2`` robot's ``send_action`` (:class:`ActionStream`: IK, the
Ruckig streamer, the safety checker and every watchdog, ServoJ), exactly as LeRobot's ``lerobot-replay``
sends them, and the arm comes to rest at the last one.
"""

from __future__ import annotations

import contextlib
import tempfile
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

from app.config import load_config
from app.errors import StopSignal, UserError

SETTLE_TIMEOUT_S = 5.0


def episode_actions(root: Path, repo_id: str, episode: int):
    """(dataset, the episode's actions [T, A], its observation.state rows [T, S])."""
    from lerobot.datasets import LeRobotDataset

    if not (Path(root) / "meta" / "info.json").is_file():
        raise UserError(f"{root}: not a LeRobot dataset (no meta/info.json)")
    meta = LeRobotDataset(repo_id, root=root, episodes=[0]).meta
    if not 0 <= episode < meta.total_episodes:
        raise UserError(f"{root}: no episode {episode} (it has {meta.total_episodes})")
    dataset = LeRobotDataset(repo_id, root=root, episodes=[episode])
    columns = dataset.hf_dataset.select_columns(["action", "observation.state"]).with_format("numpy")
    return dataset, np.asarray(columns["action"], dtype=float), np.asarray(columns["observation.state"], dtype=float)


def start_joints(robot, state_row: np.ndarray, state_names: list[str]) -> np.ndarray:
    """The joints of the episode's first observation: its joint readings, else the IK of its tool pose."""
    values = dict(zip(state_names, state_row))
    joints = [f"joint{i}_rad" for i in range(1, 7)]
    if all(n in values for n in joints):
        return np.array([values[n] for n in joints])
    pose = pin.SE3(pin.exp3(np.array([values["rx_rad"], values["ry_rad"], values["rz_rad"]])),
                   np.array([values["x_m"], values["y_m"], values["z_m"]]))  # fmt: skip
    return robot.hw.kinematics.ik(pose, np.asarray(robot.deployment.robot.home_joints_rad, dtype=float))


def replay_actions(robot, actions: np.ndarray, names: list[str], fps: int, say=print) -> None:
    """Each action to ``send_action``, then the last ones handed over and the arm left to settle.

    The actions are all known, so they are sent as fast as ``send_action`` takes them: it paces the caller to
    the arm (up to ``policy.executed_actions`` ahead), so the arm never runs dry on a loaded machine and each
    action still takes one action period (``1 / fps``) on the arm."""
    period = 1.0 / fps
    for row in actions:
        robot.send_action(dict(zip(names, row.tolist())))
    deadline = time.monotonic() + SETTLE_TIMEOUT_S
    while not robot.stream.drained() and time.monotonic() < deadline:
        robot.stream.flush()
        time.sleep(period)
    while time.monotonic() < deadline and np.abs(robot.hw.arm.state().qd_rad_s).max() > 1e-3:
        time.sleep(period)
    if robot.stop_reason is not None:
        raise UserError(f"replay stopped: {robot.stop_reason}")


def run_replay_command(args) -> int:
    from lerobot_robot_dobot_nova2 import DobotNova2, DobotNova2Config

    load_config(args.config, args.overrides)  # a config mistake first, before LeRobot loads the dataset
    root = Path(args.dataset_root)
    dataset, actions, states = episode_actions(root, args.repo_id, args.episode)
    action_names = list(dataset.features["action"]["names"])
    state_names = list(dataset.features["observation.state"]["names"])
    world = None
    signalled = None
    with contextlib.ExitStack() as stack:
        calibration_dir = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="nova-uad-calibration-")))
        ports = {}
        if args.mock:
            from app.runtime.session import SimWorld

            world = stack.enter_context(SimWorld(load_config(args.config, args.overrides)))
            r = world.config().robot
            ports = {"address": r.address, "dashboard_port": r.dashboard_port, "feedback_port": r.feedback_port}
        robot = DobotNova2(DobotNova2Config(config=str(args.config), overrides=list(args.overrides),
                                            calibration_dir=calibration_dir, **ports))  # fmt: skip
        if action_names != robot.action_names:
            raise UserError(f"{root}: the dataset's actions {action_names} are not this config's {robot.action_names}")
        fps = int(robot.deployment.policy.action_rate_hz)
        if dataset.fps != fps:
            raise UserError(f"{root}: recorded at {dataset.fps} fps, the config's policy.action_rate_hz is {fps}")
        robot.connect()
        stack.callback(robot.disconnect)
        try:
            print(f"episode {args.episode}: {len(actions)} actions at {fps} fps; moving to its first pose ...")
            robot.move_to_joints(start_joints(robot, states[0], state_names))
            print("replaying (Ctrl-C stops the arm) ...")
            replay_actions(robot, actions, action_names, fps)
            obs = robot.get_observation()
            last = dict(zip(action_names, actions[-1]))
            if "x_m" in last:
                error_m = np.linalg.norm([obs[n] - last[n] for n in ("x_m", "y_m", "z_m")])
                print(f"replayed {len(actions)} actions; at rest {error_m * 1000:.2f} mm from the last one")
            else:
                print(f"replayed {len(actions)} actions")
        except KeyboardInterrupt:
            print("\nstopped by the operator (the arm was brought to a controlled stop)")
        except StopSignal as exc:
            print(f"\nstopped: {exc.name} received (the arm was brought to a controlled stop)")
            signalled = exc
    return 128 + signalled.signum if signalled is not None else 0
