"""`nova-uad run --task NAME`: the operator's loop of reset, home, episode and label.

Config and task errors are reported before torch or LeRobot is imported; then come the cheap
pre-flight checks (robot reachable and enabled with no error, cameras delivering, enough disk),
the confirmation of an unverified instruction and the policy load; then per episode: the task's
reset instructions, a slow move to the home pose through ``move_to_joints``, the episode until
its time limit or until the operator ends it (``e`` + Enter, or Ctrl-C: a controlled stop either
way), and the label prompt. Each finished episode is appended to ``episodes.jsonl`` at once;
``--resume RUN`` continues a run.
"""

from __future__ import annotations

import contextlib
import shutil
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from app.commands.console import END_KEY, Operator
from app.config import DEFAULT_CONFIG, Config, dump_yaml, load_config, require_calibration
from app.control.safety import SafetyViolation
from app.errors import StopSignal, UserError
from app.logging.records import RUN_START_FREE_DISK_BYTES, RunDir, checkpoint_identity, code_version
from drivers.dobot.protocol import DobotError
from tasks import Task, get_task

DEFAULT_EPISODES = 20  # a new run's --episodes; a resumed run keeps its own


def preflight(cfg: Config, hw, run_base: Path, say) -> None:
    state = hw.arm.state()
    if state.error or state.estop or not state.enabled:
        raise UserError(f"pre-flight: robot not ready (mode {state.mode_name}{', E-stop' if state.estop else ''})")
    say(f"pre-flight: robot {cfg.robot.address} enabled, mode {state.mode_name}, no error")
    deadline = time.monotonic() + 3.0
    for name, cam in hw.cameras.items():
        while True:
            try:
                frame, _ = cam.latest()
                break
            except RuntimeError as exc:
                if time.monotonic() > deadline:
                    raise UserError(f"pre-flight: {exc}") from None
                time.sleep(0.05)
        say(f"pre-flight: camera {name} delivering {frame.shape[1]}x{frame.shape[0]}")
    free = shutil.disk_usage(run_base).free
    if free < RUN_START_FREE_DISK_BYTES:
        raise UserError(f"pre-flight: only {free / 1024**3:.1f} GiB free under {run_base}")
    say(f"pre-flight: {free / 1024**3:.0f} GiB free for recordings")


def move_home(cfg: Config, hw, task: Task) -> None:
    goal = np.asarray(task.home_joints_rad or cfg.robot.home_joints_rad, dtype=float)
    try:
        hw.arm.move_to_joints(goal)
    except (SafetyViolation, DobotError, ConnectionError, RuntimeError) as exc:
        with contextlib.suppress(Exception):
            hw.arm.stop()
        raise UserError(f"move to the home pose stopped: {exc}") from None


def _episode_record(task: Task, index: int, result, label, note) -> dict:
    return {
        "task": task.name, "index": index, "episode_id": result.episode_id, "mode": result.mode,
        "parameters": result.parameters, "instruction": task.instruction, "label": label, "note": note,
        "started_at": result.started_at, "duration_s": result.duration_s, "chunks": result.chunks,
        "executed_actions": result.executed_actions, "aal_ms": result.aal_ms, "dbl_ms": result.dbl_ms,
        "wait_ms": result.wait_ms, "network_ms": result.network_ms, "stop_reason": result.stop_reason,
        "faulted": result.faulted,
        "warmup": result.warmup, "recording": result.recording,
    }  # fmt: skip


def _resume_target(args, run: RunDir) -> int:
    """The run's recorded settings win; a flag that contradicts them is refused, --episodes is the new total."""
    meta = run.meta
    contradictions = []
    if args.task and args.task != meta["task"]:
        contradictions.append(f"--task {args.task} (the run's task is {meta['task']})")
    if args.mode and args.mode != meta["mode"]:
        contradictions.append(f"--mode {args.mode} (the run's mode is {meta['mode']})")
    if args.mock and not meta.get("mock", False):
        contradictions.append("--mock (the run is on the real arm)")
    if args.config != str(DEFAULT_CONFIG):
        contradictions.append(f"--config {args.config} (the run's config.yaml is used)")
    if args.overrides:
        contradictions.append(f"--set {' '.join(args.overrides)} (the run's config.yaml is used)")
    if contradictions:
        raise UserError(f"--resume {run.path}: refusing {'; '.join(contradictions)}; leave these flags out")
    return args.episodes if args.episodes is not None else int(meta["episodes"])


def _warn_without_bringup(cfg: Config, say) -> None:
    from app.commands.bringup import bringup_passed, bringup_record_path

    if not bringup_passed(cfg.robot.id):
        say(f"WARNING: no passed bring-up record {bringup_record_path(cfg.robot.id)} for robot {cfg.robot.id}: the "
            "E-stop polarity, the smallest ServoJ t and the gripper's frames are unverified on this arm; run "
            "`nova-uad bringup --config FILE` first")  # fmt: skip


def run_task_command(args) -> int:
    # Cheap checks first: a config or task typo is reported before torch and LeRobot are imported.
    if args.resume:
        run = RunDir.open(args.resume)
        target = _resume_target(args, run)
        _say_warnings(run, print)
        task = get_task(run.meta["task"])
        cfg = load_config(run.path / "config.yaml")
        mock = run.meta.get("mock", False)
    else:
        task = get_task(args.task)
        overrides = [*task.config_overrides(), *args.overrides]
        if args.mode:
            overrides.append(f"uad.mode={args.mode}")
        cfg = load_config(args.config, overrides)
        require_calibration(cfg)  # a resumed run passed this when it started, with the values it keeps
        mock = args.mock
        target = args.episodes if args.episodes is not None else DEFAULT_EPISODES
        run = None
    time_limit = args.time_limit_s or task.time_limit_s
    operator = Operator(interactive=not args.non_interactive)
    say = operator.say
    confirm_instruction = not task.instruction_verified and not mock
    if confirm_instruction and args.non_interactive:
        raise UserError(f"task {task.name}: instruction {task.instruction!r} is unverified; confirm it "
                        "interactively before running it on the real arm")  # fmt: skip
    if not mock:
        _warn_without_bringup(cfg, say)
    if run is not None and len(run.finished()) >= target:
        say(f"{len(run.finished())} of {target} episodes finished; nothing to do")
        say(f"run directory: {run.path}")
        return 0

    from app.runtime.episode import connect_hardware
    from app.runtime.session import SimWorld, build_engine

    if run is not None:  # a resumed run stays where it is, whatever the current directory
        base = run.path.parent
    else:
        base = Path(args.runs_dir).absolute() if args.runs_dir else cfg.logging.runs_path()
        base.mkdir(parents=True, exist_ok=True)
    world = SimWorld(cfg) if mock else contextlib.nullcontext()
    with world:
        run_cfg = world.config() if mock else cfg
        hw = connect_hardware(run_cfg, SimWorld.synthetic_factory if mock else None)
        engine = signalled = None
        try:
            preflight(run_cfg, hw, base, say)
            if confirm_instruction:
                answer = operator.ask(f"task {task.name}: the instruction {task.instruction!r} is not verified against "
                                      "the checkpoint's finetuning prompts. Type yes to use it: ")  # fmt: skip
                if answer.lower() != "yes":
                    raise UserError("instruction not confirmed; nothing was run")
            loaded = None
            if args.stand_in is None and not cfg.policy.remote:
                from app.policy.loading import load_policy  # LeRobot's policies: seconds of imports a stand-in skips

                loaded = load_policy(cfg.policy)
                say(f"pre-flight: policy loaded from {loaded.checkpoint_dir}")
            engine, parameters = build_engine(run_cfg, loaded, args.stand_in, say)
            if run is None:
                ckpt = checkpoint_identity(loaded.checkpoint_dir) if loaded is not None else None
                created = datetime.now(UTC).isoformat(timespec="seconds")
                meta = {"task": task.name, "mode": cfg.uad.mode, "episodes": target, "mock": mock,
                        "checkpoint": ckpt, "code_version": code_version(), "parameters": parameters,
                        "instruction": task.instruction, "created_at": created}  # fmt: skip
                run = RunDir.create_new(base, f"{task.name}-{cfg.uad.mode}", meta, dump_yaml(cfg))
            _episodes(run, run_cfg, task, engine, hw, parameters, target, time_limit, operator)
        except KeyboardInterrupt:
            say("\nstopped by the operator")
        except StopSignal as exc:
            say(f"\nstopped: {exc.name} received (the arm was brought to a controlled stop)")
            signalled = exc
        finally:
            if engine is not None:
                engine.close()
            hw.close()
    finished = run.finished() if run is not None else []
    say(f"{len(finished)} of {target} episodes finished")
    if run is not None:
        say(f"run directory: {run.path}")
    return 128 + signalled.signum if signalled is not None else 0


def _say_warnings(run: RunDir, say) -> None:
    while run.warnings:
        say(run.warnings.pop(0))


def _record(run: RunDir, record: dict, say) -> int:
    """Append the episode; its index is taken under the run's lock (another session may have resumed the run)."""
    expected = record["index"]
    try:
        index = run.append(record)
    except UserError as exc:  # a full disk, say: the episode has ended, so the arm has stopped already
        raise UserError(f"{exc} (the arm is stopped; free some space, then --resume {run.path})") from None
    _say_warnings(run, say)
    if index != expected:
        say(f"episode {expected} recorded as episode {index} (another session appended to this run)")
    return index


def _episodes(run: RunDir, cfg: Config, task: Task, engine, hw, parameters, target, time_limit, operator) -> None:
    say = operator.say
    while len(run.finished()) < target:
        index = max((r["index"] for r in run.episodes()), default=-1) + 1
        say(f"\nepisode {index} ({len(run.finished())} of {target} done) - task {task.name}: {task.instruction}")
        if operator.interactive:
            operator.ask(f"reset: {task.reset}\npress Enter when the scene is ready ")
        say("moving to the home pose ...")
        move_home(cfg, hw, task)
        from app.runtime.episode import EpisodeRunner

        runner = EpisodeRunner(cfg, engine, hw, task.instruction, run.path, parameters)
        start = time.monotonic()
        last_status = [0.0]

        def status(chunks, executed, aal_ms, warning, runner=runner, start=start, index=index, last=last_status):
            if operator.end_requested():
                runner.request_stop("operator ended the episode")
            now = time.monotonic()
            if now - last[0] > 0.25:
                last[0] = now
                warn = f"  WARNING {warning}" if warning else ""
                operator.status(f"episode {index}  {now - start:5.1f} s  chunks {chunks}  AAL {aal_ms():5.1f} ms  "
                                f"({END_KEY} + Enter or Ctrl-C ends it){warn}")  # fmt: skip

        say(f"running for up to {time_limit:.0f} s (type {END_KEY} + Enter or press Ctrl-C to end it)")
        try:
            result = runner.run(time_limit, on_status=status)
        except StopSignal as exc:  # SIGTERM / SIGHUP: the arm has stopped; keep the record, ask nothing
            operator.status("")
            _record(run, _episode_record(task, index, exc.result, None, ""), say)
            raise
        operator.status("")
        # Recorded now, unlabelled, so that Ctrl-C or end of input at the label prompt loses nothing.
        index = _record(run, _episode_record(task, index, result, None, ""), say)
        say(f"episode {index}: {result.chunks} chunks, AAL {result.aal_ms:.1f} ms, DBL {result.dbl_ms:.1f} ms; "
            f"stop: {result.stop_reason}")  # fmt: skip
        if result.faulted:
            say(f"WARNING: the episode ended on a fault: {result.stop_reason}")
        ctrl_c = result.stop_reason.startswith("operator stop (Ctrl-C)")
        if ctrl_c and not operator.interactive:
            raise KeyboardInterrupt  # the first Ctrl-C ends the episode, and without an operator the run
        say(f"success criterion: {task.success}")
        label, note = operator.label()
        if label is not None:
            run.set_label(index, label, note)
        if ctrl_c and operator.ask("the episode was ended with Ctrl-C; go on with the next one? [y/N] ").lower() != "y":
            raise KeyboardInterrupt
        if result.faulted and not result.stopped_at_rest:
            raise UserError(f"episode {index} ended on a fault the arm could not be stopped from cleanly: "
                            f"{result.stop_reason}; check the robot, then --resume {run.path}")  # fmt: skip
