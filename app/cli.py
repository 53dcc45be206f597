"""The operator CLI, ``nova-uad``.

Every command that fails for a reason the operator can fix prints one line to stderr and exits
non-zero; tracebacks are for bugs only.
"""

from __future__ import annotations

import argparse
import sys

from app.config import DEFAULT_CONFIG, ConfigError, dump_yaml, load_config


class UserError(Exception):
    """A failure with a one-line message for the operator (bad input, missing file, ...)."""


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


COMMANDS = {
    "config": cmd_config,
    "doctor": cmd_doctor,
}


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except (ConfigError, UserError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
