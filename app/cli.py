"""The operator CLI, ``nova-uad``.

Every command that fails for a reason the operator can fix prints one line to stderr and exits
non-zero; tracebacks are for bugs only.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from app.argtypes import bounded
from app.config import DEFAULT_CONFIG, ConfigError, dump_yaml, load_config
from app.errors import MotionStopped, StopSignal, UserError, suspend_if_asked
from drivers.dobot.protocol import DobotError

SECONDS = bounded(float, 0, 3600, lo_open=True)  # a duration option: positive, at most an hour


def _add_config_args(p: argparse.ArgumentParser, positional: bool = False) -> None:
    if positional:
        p.add_argument("config", nargs="?", default=str(DEFAULT_CONFIG), help="config file (default: configs/sim.yaml)")
    else:
        p.add_argument("--config", default=str(DEFAULT_CONFIG), help="config file (default: configs/sim.yaml)")
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one config key, e.g. --set uad.num_urgent=4 (repeatable)",
    )


# Commands that move the arm: SIGTERM, SIGHUP and SIGTSTP end them with a controlled stop and keep the record.
MOVING_COMMANDS = ("episode", "run", "calibrate", "bringup", "record", "replay")
STOP_SEMANTICS = """stopping:
  Ctrl-C          ends the episode (or move) with a controlled stop: the arm brakes within its limits,
                  then Stop(); `run` then asks whether to go on (with --non-interactive it ends the run)
  Ctrl-C again    while the arm brakes: Stop() at once
  SIGTERM/SIGHUP  (systemd stop, a closed SSH session) end the run with a controlled stop, keep the
                  episode record and ask nothing; exit code 128 + the signal number
  Ctrl-Z          (SIGTSTP) the same controlled stop, then this process suspends itself; after `fg` it
                  exits (128 + 20): the run does not go on from a suspended stream
  If this process dies (even SIGKILL), the controller process brakes the arm and sends Stop() itself."""


class _KeepLinesFormatter(argparse.HelpFormatter):
    """Wraps a one-line description as usual but keeps the lines of a text that has them (the epilog)."""

    def _fill_text(self, text, width, indent):
        if "\n" not in text:
            return super()._fill_text(text, width, indent)
        return "\n".join(indent + line for line in text.splitlines())


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nova-uad",
        description=(
            "Run a pi0.5 policy on a Dobot Nova 2 with Urgency-Aware Denoising. "
            "Configs live in configs/ (sim.yaml: everything mocked on loopback; real.yaml: the lab arm)."
        ),
        epilog=(
            "Start with `nova-uad config validate FILE`, then `nova-uad doctor --mock` to try everything on the "
            "simulator (it starts the mock itself) or `nova-uad doctor --config FILE` against the real arm. A new arm: "
            "`nova-uad bringup --config FILE` once before the first `run`."
        ),
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    cfg = sub.add_parser("config", help="show or validate a config file")
    cfg_sub = cfg.add_subparsers(dest="config_command", metavar="ACTION", required=True)
    show = cfg_sub.add_parser("show", help="print the fully resolved config (extends, calibration, --set applied)")
    _add_config_args(show, positional=True)
    val = cfg_sub.add_parser("validate", help="check a config; prints OK or the one problem found")
    _add_config_args(val, positional=True)

    doc = sub.add_parser(
        "doctor",
        help="check this machine and the configured hardware: a pass/fail line per check",
        description=(
            "Checks Python, torch/CUDA, lerobot, the checkpoint and tokenizer, the CAN interface, each camera "
            "(a frame at the configured size), the robot over its protocol with read-only commands (RobotMode() and "
            "GetErrorID() on the dashboard, one feedback packet), free disk and real-time scheduling. Exits 1 if "
            "any check fails. Use --mock on a development machine (it starts the simulator for the check); leave "
            "it out against a real arm, or against `nova-uad mock` running in another terminal."
        ),
    )
    _add_config_args(doc)
    doc.add_argument("--mock", action="store_true", help="start the mock controller for the check (sim configs)")
    doc.add_argument(
        "--timeout-s",
        type=bounded(float, 0, 60, lo_open=True),
        default=1.0,
        help="connect and reply timeout per robot port (default 1 s)",
    )

    tiny = sub.add_parser(
        "make-tiny-policy",
        help="write a tiny random pi0.5 checkpoint (for the mock and tests) to DIR",
        description=(
            "Builds a tiny, randomly initialised pi0.5 (time conditioning randomised, a small local tokenizer "
            "in DIR/tokenizer, normalisation statistics for the config's feature mapping) and saves it the way "
            "a real checkpoint is saved. Point policy.checkpoint_dir and policy.tokenizer_dir at it."
        ),
    )
    tiny.add_argument("directory", help="output directory, e.g. models/tiny-pi05")
    tiny.add_argument("--seed", type=bounded(int, 0, 2**32 - 1), default=0)
    tiny.add_argument("--force", action="store_true", help="overwrite an existing checkpoint in DIR")
    tiny.add_argument(
        "--relative-actions",
        action="store_true",
        help="save it as LeRobot's use_relative_actions would (gripper excluded); deploy it with "
        "policy.action_representation: ee_absolute",
    )
    tiny.add_argument("--dataset", metavar="DIR", help="take the normalisation statistics from this recorded "
                      "dataset (`nova-uad record`); its features must be the config's feature mapping")  # fmt: skip
    tiny.add_argument("--repo-id", default=None, help="the dataset's repo id (default local/<DIR's name>)")
    _add_config_args(tiny)

    bench = sub.add_parser("bench", help="benchmarks that print figures (--json for machines)")
    bench_sub = bench.add_subparsers(dest="bench", metavar="WHICH", required=True)
    for name, text in (
        ("inference", "T_VLM, T_D, time to urgent release and to full chunk: vanilla N, N=1, UAD K=1"),
        ("fidelity", "relative L2 of urgent, tail and ghost actions against vanilla N, K x U, TR on and off"),
    ):
        b = bench_sub.add_parser(name, help=text, description=text)
        _add_config_args(b)
        b.add_argument("--checkpoint", help="checkpoint directory (default: a fresh tiny pi0.5)")
        b.add_argument("--tokenizer", help="tokenizer directory for --checkpoint (default: policy.tokenizer_dir)")
        b.add_argument(
            "--full-size",
            action="store_true",
            help="full pi0.5 architecture, random weights, on policy.device (a GPU; CPU bfloat16 for a step ratio)",
        )
        b.add_argument("--json", action="store_true", help="print one JSON object")
        if name == "inference":
            b.add_argument("--repeats", type=bounded(int, 1, 10000), default=None,
                           help="timed rounds, one chunk per mode each (default 20; 2 with --full-size)")  # fmt: skip
            b.add_argument("--num-urgent", type=bounded(int, 1, 49), default=4, help="U for the UAD row (default 4)")
        else:
            b.add_argument(
                "--seeds", type=bounded(int, 1, 100), default=3, help="observations and noises averaged (default 3)"
            )
    control = bench_sub.add_parser(
        "control",
        help="the servo loop's own tick on the mock: CPU and wall time (median, p99), and its parts alone",
    )
    _add_config_args(control)
    control.add_argument("--ticks", type=bounded(int, 1, 10**7), default=5000, help="servo ticks timed (default 5000)")
    control.add_argument("--json", action="store_true", help="print one JSON object")
    latency = bench_sub.add_parser(
        "latency",
        help="AAL, DBL, speedup and servo period for vanilla N, N=1, RTC and UAD through the runtime on the mock",
    )
    _add_config_args(latency)
    latency.add_argument("--seconds", type=SECONDS, default=8.0, help="episode length per mode (default 8 s)")
    latency.add_argument(
        "--policy",
        default="sleeping",
        help="sleeping (default: T_VLM 130 ms, T_D 20 ms), tiny, or checkpoint (policy.checkpoint_dir)",
    )
    latency.add_argument("--json", action="store_true", help="print one JSON object")
    servo = bench_sub.add_parser(
        "servo",
        help="servo period error, overruns and CPU from the mock's ServoJ arrival times: thread vs controller process",
    )
    _add_config_args(servo)
    loads = ("idle", "inference", "full")
    servo.add_argument("--load", nargs="+", choices=loads, default=list(loads),
                       help="what runs beside the servo loop (default: all three)")  # fmt: skip
    servo.add_argument("--servo", nargs="+", choices=("thread", "process"), default=["thread", "process"],
                       help="where the servo loop runs (default: both; thread is the baseline)")  # fmt: skip
    servo.add_argument("--realtime", choices=("on", "off", "both"), default="both",
                       help="process mode with and/or without real-time scheduling (default: both)")  # fmt: skip
    servo.add_argument("--seconds", type=float, default=10.0, help="episode length per run (default 10 s)")
    servo.add_argument("--json", action="store_true", help="print one JSON object")
    faults = bench_sub.add_parser(
        "faults",
        help="every fault on the mock while the arm sweeps fast: detection, braking, Stop(), records (a few minutes)",
    )
    faults.add_argument("--config", default=str(DEFAULT_CONFIG), help="config file (default: configs/sim.yaml)")
    faults.add_argument("--only", nargs="+", metavar="FAULT", help="run only these faults (names as printed)")
    faults.add_argument("--json", action="store_true", help="print one JSON object")
    faults.add_argument("--markdown", action="store_true", help="print the fault table the README shows, run nothing")
    safety = bench_sub.add_parser(
        "safety",
        help="the safety checker, the streamer's limits and the braking margin over 100,000+ hypothesis examples",
    )
    safety.add_argument("--examples", type=bounded(int, 1, 10**8), default=100_000,
                        help="examples for the checker and for the streamer (default 100000)")  # fmt: skip
    safety.add_argument("--margin-examples", type=bounded(int, 1, 10**7), default=2000,
                        help="examples for the braking margin (seconds of motion each; default 2000)")  # fmt: skip
    remote = bench_sub.add_parser("remote", help="AAL and DBL local vs remote (gRPC, loopback) at 0, 5, 20 ms RTT")
    _add_config_args(remote)
    remote.add_argument("--seconds", type=SECONDS, default=5.0, help="episode length per setup (default 5 s)")
    remote.add_argument("--json", action="store_true", help="print one JSON object")
    driver = bench_sub.add_parser(
        "driver", help="feedback period p50/p99/max, packet parse time, ServoJ round trip (mock on loopback)"
    )
    driver.add_argument("--seconds", type=SECONDS, default=5.0, help="feedback timed for this long (default 5)")
    driver.add_argument(
        "--round-trips", type=bounded(int, 1, 10**6), default=500, help="ServoJ round trips timed (default 500)"
    )
    driver.add_argument("--json", action="store_true", help="print one JSON object")

    ep = sub.add_parser(
        "episode",
        help="run one episode of the policy on the configured robot (or, with --mock, on the simulated one)",
        description=(
            "Connects the arm, cameras and gripper, runs the policy for --seconds with the configured mode, stops "
            "the arm in a controlled way and writes a Rerun recording and an episode record under --runs-dir."
        ),
    )
    _add_config_args(ep)
    ep.add_argument("--mode", choices=("uad", "vanilla", "n1", "rtc"), help="override uad.mode")
    ep.add_argument("--seconds", type=SECONDS, default=5.0, help="episode length (default 5 s)")
    ep.add_argument("--instruction", default="press the button", help="the language instruction")
    ep.add_argument("--mock", action="store_true", help="start the mock controller, gripper and cameras (sim)")
    ep.add_argument("--runs-dir", default=None, help="where recordings go (default: logging.run_dir)")
    ep.add_argument(
        "--sleeping-policy",
        action="store_true",
        help="a stand-in that sleeps T_VLM=130 ms and T_D=20 ms instead of running a network",
    )

    tune = sub.add_parser("tune-u", help="measure the smallest U that hides the tail (paper App. C); writes an overlay")
    _add_config_args(tune)
    tune.add_argument("--output", help="overlay file to write (default: configs/tuned/<robot.id>-u.yaml)")
    tune.add_argument("--trials", type=bounded(int, 1, 1000), default=5, help="chunks measured per U (default 5)")

    run = sub.add_parser(
        "run",
        help="run episodes of a task: reset prompt, home pose, episode, success label; records under --runs-dir",
        description=(
            "Pre-flight checks, then per episode: the task's reset instructions, a slow move to the home pose, the "
            "episode (until its time limit, or e + Enter / Ctrl-C for a controlled stop) and a success prompt. Each "
            "episode is recorded at once in RUN/episodes.jsonl; the last line names the run directory."
        ),
    )
    run.add_argument("--task", help="task name (nova-uad tasks lists them)")
    run.add_argument(
        "--episodes",
        type=bounded(int, 1, 10000),
        help="finished episodes wanted in all (default 20; with --resume the run's); discards don't count",
    )
    run.add_argument("--mode", choices=("uad", "vanilla", "n1", "rtc"), help="override uad.mode")
    _add_config_args(run)
    run.add_argument("--runs-dir", help="folder runs are written under (default: logging.run_dir, runs/)")
    run.add_argument("--resume", metavar="RUN", help="continue the run in this directory where it stopped")
    run.add_argument("--non-interactive", action="store_true", help="ask nothing; leave labels empty for later")
    run.add_argument("--mock", action="store_true", help="on the mock (controller, gripper, cameras) instead")
    run.add_argument("--time-limit-s", type=bounded(float, 1, 3600), help="override the task's episode time limit")
    run.add_argument("--sleeping-policy", action="store_true", help=argparse.SUPPRESS)

    record = sub.add_parser(
        "record",
        help="record demonstrations by drag teaching into a LeRobot dataset (the deployment's features)",
        description=(
            "Per episode: the task's reset instructions, a slow move to the home pose, drag mode (guide the arm by "
            "hand; the jaw button toggles the gripper), one frame per action period until the task's time limit "
            "(or e + Enter / Ctrl-C), keep or discard. Frames hold the deployment's observation (same cameras, "
            "state vector and units) and the absolute action: the tool pose at the next frame and the gripper "
            "command. The dataset is finalised on every exit path. With --mock a scripted hand demonstrates."
        ),
    )
    record.add_argument("--task", required=True, help="task name (nova-uad tasks lists them): its instruction is the "
                        "frames' task")  # fmt: skip
    record.add_argument("--episodes", type=bounded(int, 1, 10000), default=1, help="episodes to keep (default 1)")
    _add_config_args(record)
    record.add_argument("--dataset-root", help="a new folder for the dataset (default ./datasets/local--nova2-<task>)")
    record.add_argument("--repo-id", help="the dataset's repo id (default local/nova2-<task>)")
    record.add_argument("--videos", action="store_true", help="store the cameras as MP4 videos (needs FFmpeg), "
                        "not images")  # fmt: skip
    record.add_argument("--runs-dir", help="where the Rerun recordings go (default: logging.run_dir, runs/)")
    record.add_argument("--non-interactive", action="store_true", help="ask nothing; keep every finished episode")
    record.add_argument("--mock", action="store_true", help="on the mock (a scripted hand demonstrates)")
    record.add_argument("--time-limit-s", type=bounded(float, 0.1, 3600), help="override the task's episode length")

    replay = sub.add_parser(
        "replay",
        help="replay a recorded episode's actions on the arm through the deployment path (IK, streamer, safety)",
        description=(
            "Moves slowly to the episode's first pose, then sends each recorded action at the dataset's fps through "
            "the dobot_nova2 robot's send_action: IK, the Ruckig streamer, the safety checker, ServoJ."
        ),
    )
    replay.add_argument("dataset_root", help="the dataset's folder (what record --dataset-root wrote)")
    replay.add_argument("episode", type=bounded(int, 0, 10**6), help="the episode's index")
    replay.add_argument("--repo-id", default="local/replay", help="the dataset's repo id (any name for a local root)")
    _add_config_args(replay)
    replay.add_argument("--mock", action="store_true", help="on the mock controller instead")

    tasks = sub.add_parser("tasks", help="list the tasks with their instructions; name each broken task file")
    tasks.add_argument("--tasks-dir", help=argparse.SUPPRESS)

    label = sub.add_parser("label", help="set or correct an episode's label")
    label.add_argument("run", help="run directory")
    label.add_argument("episode", help="the episode's index or its id (the hex in episode-<id>.json)")
    label.add_argument("label", choices=("success", "failure", "discard"))
    label.add_argument("--note", help="replace the episode's note")

    report = sub.add_parser("report", help="success rate (Wilson CI) and AAL/DBL (bootstrap CI) per task and mode")
    report.add_argument("runs", nargs="+", help="run directories")
    report.add_argument("--reference", default="vanilla", help="mode speedups and success changes compare with")
    report.add_argument("--out", help="folder for report.md and report.csv (default: the first run's)")
    report.add_argument("--plot", metavar="FILE.png", help="draw success rate against AAL per mode")

    serve = sub.add_parser(
        "serve",
        help="serve the policy to a robot PC over gRPC (run on the GPU host), until Ctrl-C",
        description=(
            "Loads the checkpoint once and streams each chunk back as it is released: urgent actions first, then "
            "the tail. Binds remote.bind (127.0.0.1:50051 by default); requires the token in $NOVA_UAD_TOKEN "
            "(remote.token_env) when set, and TLS when remote.tls_cert and remote.tls_key are set."
        ),
    )
    _add_config_args(serve)
    serve.add_argument("--bind", help="override remote.bind, e.g. 0.0.0.0:50051 (port 0: any free port)")

    from calibration.arguments import add_arguments as add_calibration_arguments

    add_calibration_arguments(sub)

    from app.commands.gripper import add_arguments as add_gripper_arguments

    add_gripper_arguments(sub)

    bringup = sub.add_parser(
        "bringup",
        help="a guided first session on a new arm: checks what the reference leaves unverified; writes a record",
        description=(
            "One step at a time, each confirmed by the operator, at reduced speed: robot type and mode read back, "
            "E-stop press and release (settles the bit's polarity), the drag button, a 2-degree ServoJ move of each "
            "joint measured against the command, the smallest ServoJ t the controller accepts, the gripper opening "
            "and closing. Writes configs/calibration/<robot.id>.bringup.yaml; `run` warns on a real arm without one. "
            "With --mock the simulator plays the operator's part and nothing is asked."
        ),
    )
    _add_config_args(bringup)
    bringup.add_argument("--mock", action="store_true", help="on the simulator, non-interactively")
    bringup.add_argument("--calibration-dir", help=argparse.SUPPRESS)

    from drivers.mock.standalone import add_arguments

    mock = sub.add_parser(
        "mock",
        help="run the Dobot controller simulator standalone (dashboard + feedback ports) until Ctrl-C",
        description=(
            "Serves the Nova 2 dashboard and real-time feedback protocol so that `nova-uad doctor`, the driver and "
            "Dobot's own client libraries can be pointed at it. Prints its ports, runs until Ctrl-C."
        ),
    )
    add_arguments(mock)
    for name in MOVING_COMMANDS:
        sub.choices[name].epilog = STOP_SEMANTICS
        sub.choices[name].formatter_class = _KeepLinesFormatter
    return parser


def cmd_config(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, args.overrides)
    if args.config_command == "show":
        sys.stdout.write(dump_yaml(cfg))
    else:
        print(f"OK: {args.config} (from {', '.join(cfg.sources)})")
    return 0


def cmd_doctor(args: argparse.Namespace) -> int:
    from app.commands.doctor import run_doctor

    return run_doctor(load_config(args.config, args.overrides), args.mock, args.timeout_s)


def cmd_make_tiny_policy(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, args.overrides)
    target = Path(args.directory)
    if (target / "model.safetensors").exists() and not args.force:
        raise UserError(f"{target}: already holds a checkpoint; pass --force to overwrite it")
    from app.policy.tiny import TOKENIZER_SUBDIR, make_tiny_policy  # PyTorch and LeRobot after the cheap checks

    stats = None
    if args.dataset:
        from app.policy.tiny import dataset_stats

        stats = dataset_stats(cfg, Path(args.dataset), args.repo_id, args.relative_actions)
    make_tiny_policy(target, cfg, seed=args.seed, relative_actions=args.relative_actions, stats=stats)
    print(f"wrote a tiny pi0.5 to {target} (tokenizer in {target / TOKENIZER_SUBDIR})")
    return 0


def cmd_episode(args: argparse.Namespace) -> int:
    from app.commands.episode import run_episode_command

    overrides = list(args.overrides) + ([f"uad.mode={args.mode}"] if args.mode else [])
    return run_episode_command(load_config(args.config, overrides), args)


def cmd_tune_u(args: argparse.Namespace) -> int:
    from app.commands.episode import run_tune_u_command

    return run_tune_u_command(load_config(args.config, args.overrides), args)


def cmd_run(args: argparse.Namespace) -> int:
    from app.commands.run import run_task_command

    if not args.task and not args.resume:
        raise UserError("run needs --task NAME (or --resume RUN); nova-uad tasks lists the tasks")
    return run_task_command(args)


def cmd_record(args: argparse.Namespace) -> int:
    from app.commands.record import run_record_command

    return run_record_command(args)


def cmd_replay(args: argparse.Namespace) -> int:
    from app.commands.replay import run_replay_command

    return run_replay_command(args)


def cmd_tasks(args: argparse.Namespace) -> int:
    from tasks import TASK_DIR, load_tasks

    good, broken = load_tasks(Path(args.tasks_dir) if args.tasks_dir else TASK_DIR)
    for task in good.values():
        mark = "" if task.instruction_verified else "  (instruction unverified)"
        print(f"{task.name:<8} {task.time_limit_s:>4.0f} s  {task.instruction!r}{mark}")
        if task.description:
            print(f"{'':<8}          {task.description}")
    for problem in broken:
        print(f"error: {problem}", file=sys.stderr)
    return 2 if broken else 0


def _episode_index(run, episode: str) -> int:
    """The index of the episode named by its index or its id."""
    records = run.episodes()
    by_id = [r["index"] for r in records if r.get("episode_id") == episode]
    if by_id:
        return by_id[-1]
    if episode.isdigit() and any(r["index"] == int(episode) for r in records):
        return int(episode)
    known = ", ".join(f"{r['index']} ({r.get('episode_id', '?')})" for r in records) or "none"
    raise UserError(f"{run.path}: no episode {episode} (index or id; episodes: {known})")


def cmd_label(args: argparse.Namespace) -> int:
    from app.logging.records import RunDir

    run = RunDir.open(args.run)
    for warning in run.warnings:
        print(warning, file=sys.stderr)
    record = run.set_label(_episode_index(run, args.episode), args.label, args.note)
    print(
        f"episode {record['index']} of {args.run}: {record['label']}"
        + (f" ({record['note']})" if record.get("note") else "")
    )
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from app.logging.records import RunDir
    from app.logging.report import as_csv, as_markdown, as_table, build_report, plot

    runs = [RunDir.open(r) for r in args.runs]
    for warning in (w for run in runs for w in run.warnings):
        print(warning, file=sys.stderr)
    rows = build_report(runs, args.reference)
    if not rows:
        raise UserError("no episodes in these runs")
    print(as_table(rows))
    out = Path(args.out) if args.out else runs[0].path
    out.mkdir(parents=True, exist_ok=True)
    (out / "report.md").write_text(as_markdown(rows, args.reference))
    (out / "report.csv").write_text(as_csv(rows))
    print(f"wrote {out / 'report.md'} and {out / 'report.csv'}")
    if args.plot:
        plot(rows, Path(args.plot))
        print(f"wrote {args.plot}")
    return 0


def cmd_serve(args: argparse.Namespace) -> int:
    from app.commands.serve import serve_command

    return serve_command(load_config(args.config, args.overrides), args)


def cmd_calibrate(args: argparse.Namespace) -> int:
    from calibration.cli import run

    return run(args)


def cmd_gripper(args: argparse.Namespace) -> int:
    from app.commands.gripper import run

    return run(args)


def cmd_bringup(args: argparse.Namespace) -> int:
    from app.commands.bringup import run_bringup

    return run_bringup(load_config(args.config, args.overrides, calibration_dir=args.calibration_dir), args)


def cmd_mock(args: argparse.Namespace) -> int:
    from drivers.mock.standalone import run

    return run(args)


def cmd_bench(args: argparse.Namespace) -> int:
    if args.bench == "driver":
        from app.benches.driver import main_driver_bench

        return main_driver_bench(args)
    if args.bench == "faults":
        from pathlib import Path

        from app.benches.faults import main_fault_bench

        return main_fault_bench(args, Path(args.config))
    if args.bench == "safety":
        from app.benches.safety import run_all

        return 1 if run_all(args.examples, args.margin_examples) else 0
    cfg = load_config(args.config, args.overrides)
    if args.bench == "remote":
        from app.benches.remote import main_remote_bench

        return main_remote_bench(args, cfg)
    if args.bench == "servo":
        from app.benches.servo import main_servo_bench

        return main_servo_bench(args, cfg)
    if args.bench == "latency":
        from app.benches.latency import main_latency_bench

        return main_latency_bench(args, cfg)
    if args.bench == "control":
        from app.benches.control import main_control_bench

        return main_control_bench(args, cfg)
    from app.benches.inference import main_bench

    return main_bench(args, cfg)


COMMANDS = {
    "config": cmd_config,
    "doctor": cmd_doctor,
    "make-tiny-policy": cmd_make_tiny_policy,
    "bench": cmd_bench,
    "mock": cmd_mock,
    "episode": cmd_episode,
    "tune-u": cmd_tune_u,
    "run": cmd_run,
    "record": cmd_record,
    "replay": cmd_replay,
    "tasks": cmd_tasks,
    "label": cmd_label,
    "report": cmd_report,
    "calibrate": cmd_calibrate,
    "bringup": cmd_bringup,
    "serve": cmd_serve,
    "gripper": cmd_gripper,
}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    args.stand_in = None
    if getattr(args, "sleeping_policy", False):
        from app.benches.sleeping_engine import SleepingStandIn

        args.stand_in = SleepingStandIn()
    if args.command in MOVING_COMMANDS:
        import signal

        from app.errors import raise_stop_signal

        for sig in (signal.SIGTERM, signal.SIGHUP, signal.SIGTSTP):
            signal.signal(sig, raise_stop_signal)
        # Ctrl-C is a controlled stop even where the parent ignored SIGINT (a shell's background job, where
        # Python would otherwise leave it ignored): a SIGINT sent to a moving arm is never lost.
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        return COMMANDS[args.command](args)
    except (ConfigError, UserError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except MotionStopped as exc:
        print(f"error: motion stopped: {exc}", file=sys.stderr)
        return 4
    except (ConnectionError, TimeoutError, DobotError) as exc:  # the robot, a camera or the mock refused
        print(f"error: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except StopSignal as exc:
        print(f"stopped: {exc.name} received; the arm was brought to a controlled stop", file=sys.stderr)
        suspend_if_asked(exc)
        return 128 + exc.signum


if __name__ == "__main__":
    sys.exit(main())
