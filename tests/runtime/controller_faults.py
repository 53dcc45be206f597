"""Stand-ins for the controller process's entry point, for fault injection: pickled by reference, they run in the
forked child, which imports this module first (kept light so that costs milliseconds, not the test module's
imports)."""

import time


def dies_before_ready(cfg, exchange_name, conn, parent_pid):
    raise RuntimeError("injected: the controller process fails before it is ready")


def never_ready(cfg, exchange_name, conn, parent_pid):
    time.sleep(60)
