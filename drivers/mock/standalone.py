"""`nova-uad mock`: the Dobot controller simulator on its own, until Ctrl-C."""

from __future__ import annotations

import signal
import sys
import threading


def add_arguments(p) -> None:
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1)")
    p.add_argument("--dashboard-port", type=int, default=29999, help="dashboard port (default 29999; 0: any free)")
    p.add_argument("--feedback-port", type=int, default=30004, help="real-time feedback port (default 30004)")
    p.add_argument("--motion-port", type=int, default=30003, help="V3 motion port (default 30003)")
    p.add_argument("--firmware", choices=("v3", "v4", "v4.6"), default="v4.6", help="generation to emulate")
    p.add_argument("--not-tcp", action="store_true", help="answer every command 'Control Mode Is Not Tcp'")
    p.add_argument("--reply-delay-s", type=float, default=0.0, help="delay every dashboard reply (fault)")
    p.add_argument("--queue-full", action="store_true", help="answer every motion command -1 (fault)")
    p.add_argument("--start-in-error", action="store_true", help="start in ERROR with alarm 22 (fault)")
    p.add_argument("--powered-off", action="store_true", help="start powered off (PowerOn() needed)")
    p.add_argument(
        "--scripted-hand",
        action="store_true",
        help="a hand moves the arm in drag mode: the tool +0.10 m along base x and +0.2 rad about its z over 4 s, "
        "0.3 s after drag mode begins, the jaw button pressed at 0.5 s and 3.5 s (a demonstrator for drag teaching)",
    )


def run(args) -> int:
    from drivers.mock.controller import DEMONSTRATOR, MockController, MockSettings

    settings = MockSettings(
        host=args.host, dashboard_port=args.dashboard_port, feedback_port=args.feedback_port,
        motion_port=args.motion_port, firmware=args.firmware, tcp_mode=not args.not_tcp,
        powered_on=not args.powered_off, hand=DEMONSTRATOR if args.scripted_hand else None,
    )  # fmt: skip
    mock = MockController(settings)
    try:
        mock.start()
    except OSError as exc:
        print(f"error: cannot serve on {args.host}: {exc.strerror} (another mock or controller on these ports?)",
              file=sys.stderr)  # fmt: skip
        return 2
    mock.delay_replies(args.reply_delay_s)
    mock.set_queue_full(args.queue_full)
    if args.start_in_error:
        mock.enter_error(22)
    ports = f"dashboard {args.host}:{mock.dashboard_port} feedback {args.host}:{mock.feedback_port}"
    if args.firmware == "v3":
        ports += f" motion {args.host}:{mock.motion_port}"
    print(f"mock Nova 2 ({args.firmware}) serving {ports}", flush=True)
    if args.scripted_hand:
        print("scripted hand: moves the arm whenever it enters drag mode (StartDrag() or the drag button)", flush=True)
    print("(the virtual-CAN gripper and synthetic cameras run inside the app's own process)", flush=True)
    done = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: done.set())
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    done.wait()
    mock.stop()
    print("mock stopped", flush=True)
    return 0
