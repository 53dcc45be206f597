"""`nova-uad record --task NAME`: demonstrations by drag teaching into a LeRobot dataset.

The same robot as deployment (:class:`lerobot_robot_dobot_nova2.DobotNova2` on the nova-uad config: the
same cameras, state vector and units, every arm motion through the controller process) and the drag
teleoperator (:class:`lerobot_teleoperator_nova2_drag.Nova2Drag`: the pose the hand holds the arm at, the
gripper toggled by the jaw button). Per episode: the task's reset instructions, the slow move to the home
pose, drag mode, then one frame per action period ``T = 1 / policy.action_rate_hz`` until the task's time
limit (or ``e`` + Enter, or Ctrl-C), drag mode left, keep or discard.

What a frame holds (the dataset's definition; the deployment reads the same names):

    observation_t = robot.get_observation() at t            (observation.state, observation.images.<key>)
    action_t      = the pose of observation_{t+1}.state       (the tool pose at frame t+1, absolute, in the
                    + the teleoperator's gripper at t + T     configured frame and units, and the gripper
                                                              command then: the jaw button's toggle)

so an episode of duration D holds D / T frames, from D / T + 1 observations. Actions are absolute: a
chunk-relative action stored per frame would mean nothing, since training starts a chunk at every frame;
relative actions are a training-time choice (LeRobot's ``use_relative_actions``), and the action names
(``x_m ... rz_rad, gripper``) let ``relative_exclude_joints: [gripper]`` keep the gripper absolute.

The dataset is always left valid: ``finalize()`` runs on every exit path (the end, an error, Ctrl-C,
SIGTERM, SIGHUP); an episode cut short by a signal is discarded, never half-written (saving and
finalising defer signals until they are done). Each kept episode is also finalised as soon as it is
saved, and the dataset resumed for the next one (LeRobot's ``LeRobotDataset.resume``, as
``lerobot-record --resume``): LeRobot keeps its parquet file open and its episode metadata buffered
until ``finalize()``, so a kill (SIGKILL, the OOM killer, a power cut) would otherwise lose every kept
episode; now it loses only the one being recorded.
"""

from __future__ import annotations

import contextlib
import secrets
import signal
import tempfile
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from app.commands.console import END_KEY, Operator
from app.config import dump_yaml, load_config
from app.errors import StopSignal, UserError
from tasks import get_task

DEFAULT_REPO_PREFIX = "local/nova2"


def dataset_features(robot, use_videos: bool) -> dict:
    """The dataset's features: observation.state and observation.images.<key> as deployment names them, action."""
    from lerobot.utils.feature_utils import hw_to_dataset_features

    return {**hw_to_dataset_features(robot.observation_features, "observation", use_videos),
            **hw_to_dataset_features(robot.action_features, "action", use_videos)}  # fmt: skip


def next_pose_action(teleop_action: dict, observation: dict, names: list[str]) -> dict:
    """The stored action: each pose dimension the observation's state also holds (``x_m`` ... ``rz_rad`` or the
    joints) taken from that observation, so that ``action_t`` is exactly the state pose at frame t+1 (the
    teleoperator reads the same measured joints on its own connection, a few ms apart); the gripper is the
    teleoperator's command (the state's ``gripper`` is the measured opening, which lags it)."""
    return {n: float(observation[n]) if n in observation and not n.startswith("gripper") else float(teleop_action[n])
            for n in names}  # fmt: skip


@contextlib.contextmanager
def deferred_signals():
    """SIGINT, SIGTERM and SIGHUP wait until the block is done (a dataset write is never cut in half), then the
    first one that came is raised as it would have been."""
    came: list[int] = []
    signals = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
    previous = {s: signal.signal(s, lambda signum, _f: came.append(signum)) for s in signals}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
        if came:
            if came[0] == signal.SIGINT:
                raise KeyboardInterrupt
            raise StopSignal(came[0])


class Recorder:
    """One recording session: the robot, the teleoperator, the dataset, the run directory for Rerun recordings."""

    def __init__(self, args, task, cfg, operator: Operator):
        self.args, self.task, self.cfg, self.operator = args, task, cfg, operator
        self.say = operator.say
        self.fps = int(cfg.policy.action_rate_hz)
        self.time_limit = args.time_limit_s or task.time_limit_s
        self.frames_per_episode = int(round(self.time_limit * self.fps))
        self.world = None
        self.robot = self.teleop = self.dataset = None
        self.saved_frames: list[int] = []

    # ------------------------------------------------------------------ set-up
    def open(self, root: Path, run_dir: Path, calibration_dir: Path) -> None:
        from lerobot.datasets import LeRobotDataset
        from lerobot_robot_dobot_nova2 import DobotNova2, DobotNova2Config
        from lerobot_teleoperator_nova2_drag import Nova2Drag, Nova2DragConfig

        overrides = [*self.task.config_overrides(), *self.args.overrides]
        ports = {}
        if self.args.mock:
            from app.runtime.session import SimWorld
            from drivers.mock.controller import DEMONSTRATOR

            self.world = SimWorld(self.cfg).__enter__()
            self.world.mock.call("script_hand", DEMONSTRATOR)  # the demonstrator's hand, each time drag mode begins
            r = self.world.config().robot
            ports = {"address": r.address, "feedback_port": r.feedback_port}
            self.say(f"mock: the simulated controller on {r.address}:{r.dashboard_port}; a scripted hand moves "
                     "the tool +0.10 m along base x and +0.2 rad about its z, pressing the jaw twice")  # fmt: skip
            ports_robot = {**ports, "dashboard_port": r.dashboard_port}
        else:
            ports_robot = {}
        self.robot = DobotNova2(DobotNova2Config(config=str(self.args.config), overrides=overrides,
                                                 calibration_dir=calibration_dir, **ports_robot))  # fmt: skip
        self.teleop = Nova2Drag(Nova2DragConfig(config=str(self.args.config), overrides=overrides,
                                                calibration_dir=calibration_dir, **ports))  # fmt: skip
        self.robot.connect()
        self.teleop.connect()
        state = self.robot.hw.arm.state()
        self.say(f"pre-flight: robot {self.robot._cfg.robot.address} enabled, mode {state.mode_name}")
        features = dataset_features(self.robot, self.args.videos)
        self.dataset = LeRobotDataset.create(self.args.repo_id, fps=self.fps, root=root, robot_type="dobot_nova2",
                                             features=features, use_videos=self.args.videos)  # fmt: skip
        self.root = root
        kind = "videos" if self.args.videos else "images"
        self.say(f"dataset {self.args.repo_id} at {root}: {self.fps} fps, {kind}, features {', '.join(features)}")
        self.run_dir = run_dir
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.yaml").write_text(dump_yaml(self.robot.deployment))

    def close(self) -> None:
        """Every exit path: the dataset finalised (valid whatever happened), drag mode left, the arm stopped."""
        try:
            if self.dataset is not None:
                with deferred_signals():
                    self.dataset.finalize()
        finally:
            try:
                if self.teleop is not None and self.teleop.is_connected:
                    self.teleop.disconnect()
                if self.robot is not None and self.robot.is_connected:
                    self.robot.disconnect()  # StopDrag(), controlled stop, Stop()
            finally:
                if self.world is not None:
                    self.world.__exit__(None, None, None)

    # ------------------------------------------------------------------ episodes
    def episodes(self, target: int) -> None:
        say = self.say
        index = -1  # every attempt has its own number (and Rerun recording); kept ones are the dataset's episodes
        while len(self.saved_frames) < target:
            index += 1
            kept = len(self.saved_frames)
            say(f"\nepisode {index} ({kept} of {target} kept) - task {self.task.name}: {self.task.instruction}")
            if self.operator.interactive:
                self.operator.ask(f"reset: {self.task.reset}\npress Enter when the scene is ready ")
            say("moving to the home pose ...")
            goal = self.task.home_joints_rad or self.robot.deployment.robot.home_joints_rad
            try:
                self.robot.move_to_joints(goal)
            except (RuntimeError, ConnectionError) as exc:
                raise UserError(f"move to the home pose stopped: {exc}") from None
            self.robot.start_drag()
            self.teleop.gripper = self.teleop.config.initial_gripper
            say(f"drag mode: guide the arm by hand, the jaw button toggles the gripper; recording for up to "
                f"{self.time_limit:.0f} s (type {END_KEY} + Enter or press Ctrl-C to end it)")  # fmt: skip
            frames, ended_by = self.episode(index)
            self.robot.stop_drag()
            say(f"episode {index}: {frames} frames ({frames / self.fps:.2f} s); {ended_by}")
            keep = frames > 0
            ctrl_c = ended_by == "operator stop (Ctrl-C)"
            if keep and (self.operator.interactive or not ctrl_c):
                if self.operator.interactive:
                    answer = self.operator.ask(f"success criterion: {self.task.success}\nkeep this episode? [Y/n] ")
                    keep = answer.lower() not in ("n", "no", "d", "discard")
            else:
                keep = False
            with deferred_signals():
                if keep:
                    self.dataset.save_episode()
                    self.saved_frames.append(frames)
                    self._finalize(resume=len(self.saved_frames) < target)
                    n = len(self.saved_frames)
                    say(f"episode {index} saved as the dataset's episode {n - 1} ({n} of {target})")
                else:
                    self.dataset.clear_episode_buffer()
                    say(f"episode {index} discarded")
            if ctrl_c and (not self.operator.interactive or self.operator.ask(
                    "the episode was ended with Ctrl-C; go on with the next one? [y/N] ").lower() != "y"):  # fmt: skip
                raise KeyboardInterrupt

    def _finalize(self, resume: bool) -> None:
        """The kept episodes complete on disk (a kill loses none of them); ``resume``: open again for the next."""
        from lerobot.datasets import LeRobotDataset

        self.dataset.finalize()
        if resume:
            self.dataset = LeRobotDataset.resume(self.args.repo_id, root=self.root)

    def episode(self, index: int) -> tuple[int, str]:
        """Record one episode in drag mode; (frames added, why it ended). A signal discards it and is raised."""
        from lerobot.utils.feature_utils import build_dataset_frame

        from app.logging.recorder import EpisodeRecorder

        robot, teleop, dataset = self.robot, self.teleop, self.dataset
        start_ns = time.monotonic_ns()
        recorder = None
        if self.cfg.logging.rerun:
            recorder = EpisodeRecorder(self.run_dir / f"episode-{index:04d}.rrd", f"record-{index:04d}",
                                       list(robot.hw.cameras), start_ns, names=robot.action_names,
                                       kinematics=robot.hw.kinematics)  # fmt: skip
            recorder.sample(robot.hw.cameras, robot.hw.gripper, self.cfg.logging.camera_rate_hz)
            recorder.parameters(f"# drag teaching\n\ntask {self.task.name}: {self.task.instruction}\n\n"
                                f"```yaml\n{dump_yaml(robot.deployment)}```")  # fmt: skip
        frames, ended_by, previous = 0, "time limit", None
        period_ns, first_frame_ns = int(round(1e9 / self.fps)), time.monotonic_ns()
        try:
            for k in range(self.frames_per_episode + 1):
                frame_ns = first_frame_ns + k * period_ns
                delay = (frame_ns - time.monotonic_ns()) / 1e9
                if delay > 0:
                    time.sleep(delay)
                # The arm's state at the frame's own time, not whenever this loop got to it: stored actions are
                # the poses one frame apart, and a replay follows them as T_act apart.
                observation = robot.get_observation(at_ns=frame_ns)
                action = teleop.get_action()
                robot.send_action(action)  # dragging: the gripper's target only
                now_ns = time.monotonic_ns()
                vector = np.array([action[n] for n in robot.action_names])
                if recorder is not None:
                    recorder.executed(now_ns, vector, "tail")
                    q = robot.hw.arm.state().q_rad
                    recorder.joints(now_ns, q, None)
                if previous is not None:  # action_{k-1} = the pose at frame k, the gripper command then
                    stored = next_pose_action(action, observation, robot.action_names)
                    frame = {**build_dataset_frame(dataset.features, previous, "observation"),
                             **build_dataset_frame(dataset.features, stored, "action"),
                             "task": self.task.instruction}  # fmt: skip
                    dataset.add_frame(frame)
                    frames += 1
                previous = observation
                if self.operator.end_requested():
                    ended_by = "operator ended the episode"
                    break
                elapsed, gripper = (time.monotonic_ns() - first_frame_ns) / 1e9, action.get("gripper", 0.0)
                self.operator.status(f"episode {index}  {elapsed:5.1f} s  frames {frames}  gripper {gripper:.0f}  "
                                     f"({END_KEY} + Enter or Ctrl-C ends it)")  # fmt: skip
        except KeyboardInterrupt:
            ended_by = "operator stop (Ctrl-C)"
        except StopSignal as exc:
            with deferred_signals():
                dataset.clear_episode_buffer()
            self.say(f"\nepisode {index} discarded: {exc.name} received")
            raise
        finally:
            self.operator.status("")
            if recorder is not None:
                recorder.event(time.monotonic_ns(), f"stop: {ended_by}")
                recorder.close()
        return frames, ended_by


def run_record_command(args) -> int:
    task = get_task(args.task)
    cfg = load_config(args.config, [*task.config_overrides(), *args.overrides])
    rate = cfg.policy.action_rate_hz
    if float(rate) != int(rate):
        raise UserError(f"policy.action_rate_hz {rate}: a LeRobot dataset needs an integer fps")
    args.repo_id = args.repo_id or f"{DEFAULT_REPO_PREFIX}-{task.name}"
    default_root = Path("datasets") / args.repo_id.replace("/", "--")
    root = (Path(args.dataset_root) if args.dataset_root else default_root).absolute()
    if root.exists() and any(root.iterdir()):
        raise UserError(f"--dataset-root {root}: exists and is not empty (a new dataset needs a new folder)")
    if root.exists():
        root.rmdir()  # LeRobotDataset.create makes it
    if not args.mock and not task.instruction_verified and args.non_interactive:
        raise UserError(f"task {task.name}: instruction {task.instruction!r} is unverified; confirm it "
                        "interactively before recording on the real arm")  # fmt: skip
    base = Path(args.runs_dir).absolute() if args.runs_dir else cfg.logging.runs_path()
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    run_dir = base / f"{stamp}-{secrets.token_hex(3)}-{task.name}-record"
    operator = Operator(interactive=not args.non_interactive)
    if not args.mock and not task.instruction_verified:
        answer = operator.ask(f"task {task.name}: the instruction {task.instruction!r} is not verified against "
                              "the checkpoint's finetuning prompts; it becomes every frame's task. Type yes to use "
                              "it: ")  # fmt: skip
        if answer.lower() != "yes":
            raise UserError("instruction not confirmed; nothing was recorded")
    session = Recorder(args, task, cfg, operator)
    signalled = None
    with tempfile.TemporaryDirectory(prefix="nova-uad-calibration-") as calibration_dir:
        try:
            session.open(root, run_dir, Path(calibration_dir))
            session.episodes(args.episodes)
        except KeyboardInterrupt:
            operator.say("\nstopped by the operator")
        except StopSignal as exc:
            operator.say(f"\nstopped: {exc.name} received (the dataset is finalised, the arm stopped)")
            signalled = exc
        finally:
            session.close()
    kept = session.saved_frames
    operator.say(f"{len(kept)} of {args.episodes} episodes kept ({sum(kept)} frames at {session.fps} fps)")
    if session.dataset is not None:
        operator.say(f"Rerun recordings: {run_dir}")
        operator.say(f"dataset: {root}")
    return 128 + signalled.signum if signalled is not None else 0
