"""`nova-uad record` and `nova-uad replay` on the mock: the scripted hand demonstrates, LeRobot loads the dataset,
the stored actions are the hand's motion exactly (absolute, configured frame and units), and replaying them, with
nova-uad's replay and with LeRobot's own lerobot-replay, drives the arm along the recorded path."""

import ctypes
import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pinocchio as pin
import pytest

from app.config import CONFIG_DIR, load_config
from app.control.kinematics import Nova2Kinematics
from drivers.dobot.feedback import FeedbackClient
from drivers.mock.controller import MockSettings
from tests.cli import run_cli
from tests.headroom import TIMING_HEADROOM, TIMING_HEADROOM_ARGS
from tests.mock_child import MockInChild

CLI = [sys.executable, "-m", "app.cli"]
NAMES = ["x_m", "y_m", "z_m", "rx_rad", "ry_rad", "rz_rad", "gripper"]
SECONDS, FPS = 5.0, 20
REPO_ID = "local/nova2-button"


def record(root, runs, cwd, episodes=2):
    """What the README's mock recording line records, in-process: the dataset's checks need no fresh interpreter."""
    return run_cli("record", "--task", "button", "--mock", "--episodes", episodes, "--non-interactive",
                   "--dataset-root", root, "--runs-dir", runs, "--time-limit-s", SECONDS, *TIMING_HEADROOM_ARGS,
                   cwd=cwd)  # fmt: skip


def lerobot_replay(*args: str, cwd) -> None:
    """LeRobot's `lerobot-replay ARGS` in-process, as its console script runs it (`main()`: the plugins, then the
    parsed replay); the logging it sets up is undone. A fresh interpreter would add its PyTorch and LeRobot import
    (about 10 s) and, in the controller process it starts, the import of the script's module again (about 9 s)."""
    from lerobot.scripts import lerobot_replay as script

    logger = logging.getLogger()
    handlers, level, argv, here = logger.handlers[:], logger.level, sys.argv, os.getcwd()
    try:
        sys.argv = ["lerobot-replay", *args]
        os.chdir(cwd)
        script.main()
    finally:
        sys.argv = argv
        os.chdir(here)
        logger.handlers[:] = handlers
        logger.setLevel(level)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    base = tmp_path_factory.mktemp("record")
    proc = record(base / "dataset", base / "runs", cwd=base)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return base / "dataset", base / "runs", proc.stdout


def episode(root, index):
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset(REPO_ID, root=root, episodes=[index])
    columns = ds.hf_dataset.select_columns(["action", "observation.state"]).with_format("numpy")
    return np.asarray(columns["action"], dtype=float), np.asarray(columns["observation.state"], dtype=float)


def kinematics():
    cfg = load_config(CONFIG_DIR / "sim.yaml")
    return Nova2Kinematics(cfg.robot.tool_offset, cfg.robot.joint_limits_rad)


def test_lerobot_loads_the_dataset_with_the_deployment_features(recorded, tmp_path):
    from lerobot.datasets import LeRobotDataset
    from lerobot_robot_dobot_nova2 import DobotNova2, DobotNova2Config

    root, runs, stdout = recorded
    ds = LeRobotDataset(REPO_ID, root=root)
    assert ds.num_episodes == 2 and ds.fps == FPS and ds.meta.robot_type == "dobot_nova2"
    assert ds.num_frames == 2 * int(SECONDS * FPS)  # frames = duration x rate per episode
    robot = DobotNova2(DobotNova2Config(calibration_dir=tmp_path))
    assert ds.features["action"]["names"] == list(robot.action_features) == NAMES
    assert ds.features["observation.state"]["names"] == [k for k, v in robot.observation_features.items() if v is float]
    for key in ("front", "wrist"):
        assert ds.features[f"observation.images.{key}"]["dtype"] == "image"  # images, not videos, by default
        assert tuple(ds.features[f"observation.images.{key}"]["shape"]) == robot.observation_features[key]
    frame = ds[0]
    assert frame["task"] == "press the button" and frame["observation.images.front"].shape == (3, 224, 224)
    assert len(list(runs.glob("*-button-record/episode-*.rrd"))) == 2  # a Rerun recording per episode
    assert stdout.strip().splitlines()[-1] == f"dataset: {root}"


def test_the_stored_actions_are_the_hand_motion_exactly(recorded):
    root, _, _ = recorded
    for index in (0, 1):
        actions, states = episode(root, index)
        assert np.abs(actions[:-1, :6] - states[1:, :6]).max() < 1e-6  # action_t = the pose at frame t+1
        start = pin.SE3(pin.exp3(states[0, 3:6]), states[0, :3])
        end = pin.SE3(pin.exp3(actions[-1, 3:6]), actions[-1, :3])
        assert end.translation - start.translation == pytest.approx([0.10, 0.0, 0.0], abs=1e-3)  # base x
        assert pin.log3(start.rotation.T @ end.rotation) == pytest.approx([0.0, 0.0, 0.2], abs=5e-3)  # tool z
        gripper = actions[:, 6]  # the jaw button at 0.5 s closes the gripper, at 3.5 s opens it again
        assert gripper[0] == 1.0 and gripper.min() == 0.0 and gripper[-1] == 1.0
        assert np.count_nonzero(np.diff(gripper)) == 2


def path_distance(points, path):
    """The distance from each point to the polyline through ``path`` (and the index of the nearest vertex)."""
    a, b = path[:-1], path[1:]
    out, nearest = [], []
    for p in points:
        ab = b - a
        t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-18), 0.0, 1.0)
        d = np.linalg.norm(a + t[:, None] * ab - p, axis=1)
        out.append(d.min())
        nearest.append(int(d.argmin()))
    return np.array(out), nearest


def servoj_joints(mock, count):
    """The joints (rad) of the last ``count`` ServoJ the mock received."""
    texts = [c for c in mock.snapshot(100000)["commands"] if c.lower().startswith("servoj")][-count:]
    return [np.radians([float(v) for v in t[t.index("(") + 1 : t.index(")")].split(",")[:6]]) for t in texts]


def hold_the_gil(seconds: float) -> float:
    """Sleep ``seconds`` in a C call that keeps this process's GIL (no other thread of it runs meanwhile); the seconds
    it took."""
    start = time.monotonic()
    ctypes.PyDLL(None).usleep(int(seconds * 1e6))
    return time.monotonic() - start


def test_round_trip_replay_follows_the_recorded_tool_trajectory_within_1_mm(recorded, tmp_path):
    from lerobot_robot_dobot_nova2 import DobotNova2, DobotNova2Config

    from app.commands.replay import replay_actions, start_joints

    root, _, _ = recorded
    actions, states = episode(root, 0)
    cfg = load_config(CONFIG_DIR / "sim.yaml")
    kin = kinematics()
    # The mock in its own process, as the real controller is. The replaying process pauses 0.3 s mid-motion (its GIL
    # held, as a full garbage collection of a large heap holds it: 0.26 s seen in the suite): the actions queued
    # ahead (0.5 s of them) and the servo loop in its own process keep the arm on the path. A mock in this process
    # would stall with it, and the servo loop would go on after the gap from the arm's measured state, off the path
    # (2 mm in CI), or stop the arm on the gap.
    held = []
    pause = threading.Timer(2.4, lambda: held.append(hold_the_gil(0.3)))
    with MockInChild(MockSettings(initial_joints_rad=tuple(cfg.robot.home_joints_rad))) as mock:
        # The path is judged, not timing: the pause must not read as stale feedback (sim: 0.2 s) either.
        robot = DobotNova2(DobotNova2Config(dashboard_port=mock.dashboard_port, feedback_port=mock.feedback_port,
                                            calibration_dir=tmp_path, overrides=[*TIMING_HEADROOM]))  # fmt: skip
        robot.connect()
        try:
            robot.move_to_joints(start_joints(robot, states[0], NAMES))  # the known start alignment
            since = time.monotonic_ns()
            pause.start()
            replay_actions(robot, actions, NAMES, FPS)
            at_rest = kin.fk(np.asarray(mock.snapshot()["q"]))
        finally:
            pause.cancel()
            robot.disconnect()
        assert held and held[0] >= 0.3, f"the replaying process paused {held} s: nothing tested"
        # What the deployment path sent (IK, streamer, safety checker -> ServoJ), as the controller received it.
        commanded = [kin.fk(q) for q in servoj_joints(mock, len(mock.arrivals("servoj", since)))]
        assert mock.alarms() == []
    path = np.array([p.translation for p in commanded])
    recorded_path = np.vstack([states[:, :3], actions[-1:, :3]])
    recorded_rotation = np.vstack([states[:, 3:6], actions[-1:, 3:6]])
    distance, nearest = path_distance(recorded_path, path)
    rotation = np.array([np.linalg.norm(pin.log3(pin.exp3(recorded_rotation[k]).T @ commanded[i].rotation))
                         for k, i in enumerate(nearest)])  # fmt: skip
    shown = f"{np.round(distance * 1000, 2)} mm"
    assert distance.max() < 1e-3, shown  # every recorded pose within 1 mm of the path the arm was sent along
    assert rotation.max() < 0.01, np.round(rotation, 4)
    assert np.linalg.norm(at_rest.translation - actions[-1, :3]) < 1e-3  # the arm at rest at the last action
    assert np.linalg.norm(pin.log3(pin.exp3(actions[-1, 3:6]).T @ at_rest.rotation)) < 0.01


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_lerobot_replay_replays_the_episode_on_a_standalone_mock(recorded, tmp_path):
    root, _, _ = recorded
    actions, states = episode(root, 0)
    dashboard, feedback = free_port(), free_port()
    mock = subprocess.Popen([*CLI, "mock", "--dashboard-port", str(dashboard), "--feedback-port", str(feedback)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)  # fmt: skip
    try:
        assert "serving" in mock.stdout.readline()
        lerobot_replay("--robot.type=dobot_nova2", f"--robot.dashboard_port={dashboard}",
                       f"--robot.feedback_port={feedback}", f"--robot.calibration_dir={tmp_path / 'calibration'}",
                       f"--dataset.repo_id={REPO_ID}", f"--dataset.root={root}", "--dataset.episode=0",
                       "--play_sounds=false", cwd=tmp_path)  # fmt: skip
        client = FeedbackClient("127.0.0.1", feedback, stale_after_s=1.0).start()
        try:
            q = np.radians(np.asarray(client.wait_for_packet(2.0)["QActual"], dtype=float))
        finally:
            client.stop()
    finally:
        mock.send_signal(signal.SIGINT)
        mock.wait(10)
    end = kinematics().fk(q)
    # lerobot-replay disconnects after its last send_action: the arm brakes to rest from where it was, and the
    # hand had come to rest well before the episode's end, so that is the last action's pose.
    assert np.linalg.norm(end.translation - actions[-1, :3]) < 2e-3
    assert end.translation[0] - states[0, 0] == pytest.approx(0.10, abs=2e-3)
    assert np.linalg.norm(pin.log3(pin.exp3(actions[-1, 3:6]).T @ end.rotation)) < 0.01


@pytest.mark.parametrize(("sig", "kept"), [(signal.SIGTERM, 1), (signal.SIGKILL, 2)], ids=["SIGTERM", "SIGKILL"])
def test_a_signal_during_an_episode_leaves_a_valid_dataset_with_the_kept_ones(tmp_path, sig, kept):
    """SIGTERM (in the second episode): it is discarded and the dataset finalised. SIGKILL (in the third: the OOM
    killer, a power cut): nothing runs, and the two kept episodes are on disk already, each finalised when it was
    saved."""
    from lerobot.datasets import LeRobotDataset

    from app.benches.faults import controller_children

    root = tmp_path / "dataset"
    command = [*CLI, "record", "--task", "button", "--mock", "--episodes", "4", "--non-interactive",
               "--dataset-root", str(root), "--runs-dir", str(tmp_path / "runs"), "--time-limit-s", "1",
               *TIMING_HEADROOM_ARGS]  # fmt: skip
    proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    lines = []
    deadline = time.monotonic() + 240
    for line in proc.stdout:
        lines.append(line)
        if line.startswith("drag mode") and any(entry.startswith(f"episode {kept - 1} saved as") for entry in lines):
            children = controller_children(proc.pid)
            time.sleep(0.5)  # inside the episode after the kept ones
            proc.send_signal(sig)
            break
        assert time.monotonic() < deadline, "".join(lines)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode in (128 + sig, -sig), err[-3000:]
    if sig == signal.SIGTERM:
        assert f"episode {kept} discarded: SIGTERM received" in out
    ds = LeRobotDataset(REPO_ID, root=root)
    assert ds.num_episodes == kept and ds.num_frames == kept * FPS
    assert [int(ds[i]["episode_index"]) for i in range(0, kept * FPS, FPS)] == list(range(kept))
    gone = time.monotonic() + 10  # the spawned children (the controller process) end with their parent
    while any(map(running, children)) and time.monotonic() < gone:
        time.sleep(0.05)
    assert children and not any(map(running, children))


def running(pid: int) -> bool:
    """The process exists and has not exited (a zombie waiting for its new parent to reap it has)."""
    try:
        return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def test_the_readme_recording_commands_are_this_cli_s(tmp_path):
    """The README's "Recording demonstrations" commands parse as printed (the mock one runs in the tests above)."""
    import re
    import shlex

    from app.cli import build_parser
    from app.config import REPO_ROOT

    text = (REPO_ROOT / "README.md").read_text()
    section = text.split("\n## Recording demonstrations\n", 1)[1].split("\n## ", 1)[0]
    lines = [line for block in re.findall(r"```sh\n(.*?)```", section, re.DOTALL) for line in block.splitlines()]
    commands = [shlex.split(line, comments=True) for line in lines if line.startswith(".venv/bin/nova-uad ")]
    assert {c[1] for c in commands} == {"record", "replay", "mock", "make-tiny-policy", "episode"}  # + to deployment
    for words in commands:
        args = build_parser().parse_args(words[1:])
        if words[1] == "record" and args.mock:
            assert args.non_interactive and args.episodes == 2 and args.time_limit_s == SECONDS
    assert any(line.startswith(".venv/bin/lerobot-replay --robot.type=dobot_nova2 ") for line in lines)


def test_the_operator_discards_one_episode_and_keeps_the_next(tmp_path):
    from lerobot.datasets import LeRobotDataset

    root = tmp_path / "dataset"
    command = [*CLI, "record", "--task", "button", "--mock", "--episodes", "1", "--dataset-root", str(root),
               "--runs-dir", str(tmp_path / "runs"), "--time-limit-s", "1", *TIMING_HEADROOM_ARGS]  # fmt: skip
    # reset Enter, keep? n; reset Enter, keep? Enter (yes)
    proc = run_cli(*command[len(CLI) :], stdin="\nn\n\n\n", cwd=tmp_path)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "episode 0 discarded" in proc.stdout and "episode 1 saved as the dataset's episode 0 (1 of 1)" in proc.stdout
    assert "reset: " + "Put the button" in proc.stdout and "keep this episode? [Y/n]" in proc.stdout
    ds = LeRobotDataset(REPO_ID, root=root)
    assert ds.num_episodes == 1 and ds.num_frames == FPS
    recordings = sorted(p.name for p in (tmp_path / "runs").glob("*/episode-*.rrd"))
    assert recordings == ["episode-0000.rrd", "episode-0001.rrd"]  # one per attempt, the discarded one too


def test_a_tiny_checkpoint_takes_its_statistics_from_the_recorded_dataset(recorded, tmp_path):
    """The simulated chain: record on the mock, then a tiny checkpoint with that dataset's features and
    LeRobot's statistics of it, which loads the way a fine-tuned checkpoint does."""
    import dataclasses

    from lerobot.datasets import LeRobotDataset
    from safetensors.numpy import load_file

    from app.policy.loading import load_policy

    root, _, _ = recorded
    out = tmp_path / "tiny"
    proc = run_cli("make-tiny-policy", out, "--dataset", root, "--repo-id", REPO_ID)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    stats = LeRobotDataset(REPO_ID, root=root).meta.stats
    saved = load_file(str(out / "policy_postprocessor_step_0_unnormalizer_processor.safetensors"))
    for name in ("q01", "q99", "mean"):
        assert np.allclose(saved[f"action.{name}"], stats["action"][name], atol=1e-6)
    cfg = load_config(CONFIG_DIR / "sim.yaml", [f"policy.checkpoint_dir={out}", f"policy.tokenizer_dir={out}/tokenizer",
                                                "policy.action_representation=ee_absolute"])  # fmt: skip
    load_policy(dataclasses.replace(cfg.policy))
    # A subprocess: what LeRobot itself prints on the way (its torchcodec fallback) is part of the one-line check.
    wrong = subprocess.run([*CLI, "make-tiny-policy", str(tmp_path / "other"), "--dataset", str(root), "--repo-id",
                            REPO_ID, "--set", "policy.features.state=[{name: joint_positions, size: 6, unit: rad}]"],
                           capture_output=True, text=True, timeout=300)  # fmt: skip
    assert wrong.returncode == 2 and "the config's feature mapping" in wrong.stderr and "Traceback" not in wrong.stderr
    assert "torchcodec" not in wrong.stderr or wrong.stderr.count("\n") <= 2  # LeRobot's fallback in one line
