"""The operator CLI, ``nova-uad``.

Every command that fails for a reason the operator can fix prints one line to stderr and exits
non-zero; tracebacks are for bugs only.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from app.config import DEFAULT_CONFIG, ConfigError, dump_yaml, load_config
from app.errors import MotionStopped, UserError
from drivers.dobot.protocol import DobotError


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


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nova-uad",
        description=(
            "Run a pi0.5 policy on a Dobot Nova 2 with Urgency-Aware Denoising. "
            "Configs live in configs/ (sim.yaml: everything mocked on loopback; real.yaml: the lab arm)."
        ),
        epilog="Start with `nova-uad config validate configs/sim.yaml` and `nova-uad doctor --config FILE`.",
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
            "Checks Python, torch/CUDA, lerobot, the configured cameras, whether the robot answers on its "
            "dashboard and feedback ports, and free disk for recordings. Exits non-zero if any check fails."
        ),
    )
    _add_config_args(doc)
    doc.add_argument("--timeout-s", type=float, default=1.0, help="TCP connect timeout per port (default 1 s)")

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
    tiny.add_argument("--seed", type=int, default=0)
    tiny.add_argument("--force", action="store_true", help="overwrite an existing checkpoint in DIR")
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
            b.add_argument("--repeats", type=int, default=None,
                           help="timed rounds, one chunk per mode each (default 20; 2 with --full-size)")  # fmt: skip
            b.add_argument("--num-urgent", type=int, default=4, help="U for the UAD row (default 4)")
        else:
            b.add_argument("--seeds", type=int, default=3, help="observations and noises averaged (default 3)")
    control = bench_sub.add_parser(
        "control",
        help="IK, Ruckig update and a full control tick (action -> IK -> limits -> Ruckig -> command): median, p99",
    )
    _add_config_args(control)
    control.add_argument("--ticks", type=int, default=5000, help="servo ticks timed (default 5000)")
    control.add_argument("--json", action="store_true", help="print one JSON object")
    latency = bench_sub.add_parser(
        "latency",
        help="AAL, DBL, speedup and servo period for vanilla N, N=1, RTC and UAD through the runtime on the mock",
    )
    _add_config_args(latency)
    latency.add_argument("--seconds", type=float, default=8.0, help="episode length per mode (default 8 s)")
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
    remote = bench_sub.add_parser("remote", help="AAL and DBL local vs remote (gRPC, loopback) at 0, 5, 20 ms RTT")
    _add_config_args(remote)
    remote.add_argument("--seconds", type=float, default=5.0, help="episode length per setup (default 5 s)")
    remote.add_argument("--json", action="store_true", help="print one JSON object")
    driver = bench_sub.add_parser(
        "driver", help="feedback period p50/p99/max, packet parse time, ServoJ round trip (mock on loopback)"
    )
    driver.add_argument("--seconds", type=float, default=5.0, help="feedback timed for this long (default 5)")
    driver.add_argument("--round-trips", type=int, default=500, help="ServoJ round trips timed (default 500)")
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
    ep.add_argument("--seconds", type=float, default=5.0, help="episode length (default 5 s)")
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
    tune.add_argument("--trials", type=int, default=5, help="chunks measured per U (default 5)")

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
    run.add_argument("--episodes", type=int, default=20, help="finished episodes wanted; discards do not count")
    run.add_argument("--mode", choices=("uad", "vanilla", "n1", "rtc"), help="override uad.mode")
    _add_config_args(run)
    run.add_argument("--runs-dir", help="folder runs are written under (default: logging.run_dir, runs/)")
    run.add_argument("--resume", metavar="RUN", help="continue the run in this directory where it stopped")
    run.add_argument("--non-interactive", action="store_true", help="ask nothing; leave labels empty for later")
    run.add_argument("--mock", action="store_true", help="on the mock (controller, gripper, cameras) instead")
    run.add_argument("--time-limit-s", type=float, help="override the task's episode time limit")
    run.add_argument("--sleeping-policy", action="store_true", help=argparse.SUPPRESS)

    sub.add_parser("tasks", help="list the tasks with their instructions")

    label = sub.add_parser("label", help="set or correct an episode's label")
    label.add_argument("run", help="run directory")
    label.add_argument("episode", type=int, help="episode index")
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

    from drivers.gripper.cli import add_arguments as add_gripper_arguments

    add_gripper_arguments(sub)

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
    return parser


def cmd_config(args: argparse.Namespace) -> int:
    cfg = load_config(args.config, args.overrides)
    if args.config_command == "show":
        sys.stdout.write(dump_yaml(cfg))
    else:
        print(f"OK: {args.config} (from {', '.join(cfg.sources)})")
    return 0


def cmd_doctor(args: argparse.Namespace) -> int:
    from app.doctor import run_checks

    cfg = load_config(args.config, args.overrides)
    failed = 0
    for check in run_checks(cfg, timeout_s=args.timeout_s):
        print(f"{'PASS' if check.ok else 'FAIL'}  {check.name}: {check.detail}")
        failed += not check.ok
    print(f"{failed} check(s) failed" if failed else "all checks passed")
    return 1 if failed else 0


def cmd_make_tiny_policy(args: argparse.Namespace) -> int:
    from app.policy.tiny import TOKENIZER_SUBDIR, make_tiny_policy

    cfg = load_config(args.config, args.overrides)
    target = Path(args.directory)
    if (target / "model.safetensors").exists() and not args.force:
        raise UserError(f"{target}: already holds a checkpoint; pass --force to overwrite it")
    make_tiny_policy(target, cfg, seed=args.seed)
    print(f"wrote a tiny pi0.5 to {target} (tokenizer in {target / TOKENIZER_SUBDIR})")
    return 0


def cmd_episode(args: argparse.Namespace) -> int:
    from app.runtime.cli_commands import run_episode_command

    overrides = list(args.overrides) + ([f"uad.mode={args.mode}"] if args.mode else [])
    return run_episode_command(load_config(args.config, overrides), args)


def cmd_tune_u(args: argparse.Namespace) -> int:
    from app.runtime.cli_commands import run_tune_u_command

    return run_tune_u_command(load_config(args.config, args.overrides), args)


def cmd_run(args: argparse.Namespace) -> int:
    from app.runtime.operator import run_task_command

    if not args.task and not args.resume:
        raise UserError("run needs --task NAME (or --resume RUN); nova-uad tasks lists the tasks")
    if args.episodes < 1:
        raise UserError(f"--episodes must be at least 1, got {args.episodes}")
    return run_task_command(args)


def cmd_tasks(args: argparse.Namespace) -> int:
    from tasks import all_tasks

    for task in all_tasks().values():
        mark = "" if task.instruction_verified else "  (instruction unverified)"
        print(f"{task.name:<8} {task.time_limit_s:>4.0f} s  {task.instruction!r}{mark}")
        if task.description:
            print(f"{'':<8}          {task.description}")
    return 0


def cmd_label(args: argparse.Namespace) -> int:
    from app.logging.records import RunDir

    record = RunDir.open(args.run).set_label(args.episode, args.label, args.note)
    print(
        f"episode {record['index']} of {args.run}: {record['label']}"
        + (f" ({record['note']})" if record.get("note") else "")
    )
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from app.logging.records import RunDir
    from app.logging.report import as_csv, as_markdown, as_table, build_report, plot

    runs = [RunDir.open(r) for r in args.runs]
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
    from app.remote.serve import serve_command

    return serve_command(load_config(args.config, args.overrides), args)


def cmd_calibrate(args: argparse.Namespace) -> int:
    from calibration.cli import run

    return run(args)


def cmd_gripper(args: argparse.Namespace) -> int:
    from drivers.gripper.cli import run

    return run(args)


def cmd_mock(args: argparse.Namespace) -> int:
    from drivers.mock.standalone import run

    return run(args)


def cmd_bench(args: argparse.Namespace) -> int:
    if args.bench == "driver":
        from drivers.dobot.bench import main_driver_bench

        return main_driver_bench(args)
    cfg = load_config(args.config, args.overrides)
    if args.bench == "remote":
        from app.remote.bench import main_remote_bench

        return main_remote_bench(args, cfg)
    if args.bench == "servo":
        from app.runtime.servo_bench import main_servo_bench

        return main_servo_bench(args, cfg)
    if args.bench == "latency":
        from app.runtime.bench import main_latency_bench

        return main_latency_bench(args, cfg)
    if args.bench == "control":
        from app.control.bench import main_control_bench

        return main_control_bench(args, cfg)
    from app.policy.bench import main_bench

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
    "tasks": cmd_tasks,
    "label": cmd_label,
    "report": cmd_report,
    "calibrate": cmd_calibrate,
    "serve": cmd_serve,
    "gripper": cmd_gripper,
}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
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


if __name__ == "__main__":
    sys.exit(main())
