"""Timing headroom for tests that check where the arm goes, not the servo loop's timing.

On a loaded 2-core machine (the suite's own subprocesses, the mock's child, CI) a tick, a feedback packet or a
ServoJ reply can be late through no fault of the code under test. Such a test raises these allowances so that it
cannot fail on an overrun it did not cause. Tests of timing faults cause theirs on purpose and keep the sim's
values; no safety limit (joint, speed, box, table, tracking) is among these.
"""

from pathlib import Path

import yaml

TIMING_HEADROOM = [
    "controller.max_consecutive_overruns=25",  # sim/base: 3 (a tick later than 1.5 periods, 25 in a row: 0.3 s)
    "safety.feedback_stale_s=1.0",  # sim: 0.2 s
    "robot.servoj_reply_timeout_s=0.5",  # sim: 0.2 s
    "safety.max_queue_lag=16",  # base: 8 ServoJ (a starved mock child lags its queue)
]

TIMING_HEADROOM_ARGS = [arg for setting in TIMING_HEADROOM for arg in ("--set", setting)]  # for a CLI command


def with_headroom(sim_yaml: Path) -> None:
    """Write the headroom into a copy of the repository's ``configs/sim.yaml`` (tests/readme.py's copy, whose
    commands run as printed and so take no ``--set``)."""
    config = yaml.safe_load(sim_yaml.read_text())
    for setting in TIMING_HEADROOM:
        key, value = setting.split("=", 1)
        section, name = key.split(".")
        config.setdefault(section, {})[name] = yaml.safe_load(value)
    header = "# tests/headroom.py: the sim's timing allowances raised for a test that checks motion, not timing\n"
    sim_yaml.write_text(header + yaml.safe_dump(config, sort_keys=False))
