"""Remote inference inside real episodes on the mock: the link's delay shows in AAL; a cut link stops the arm."""

import dataclasses
import threading

from app.benches.mock_episode import mock_episodes
from app.remote.server import start_server
from tests.remote.conftest import DelayProxy, client_cfg


def episode(cfg, tmp_path, seconds, during=None):
    with mock_episodes(cfg, tmp_path) as episodes:
        if during:
            threading.Timer(1.0, during).start()
        return episodes.run(seconds)


def test_link_delay_enters_aal_and_a_cut_link_stops_the_arm(remote_cfg, server, tmp_path):
    address, engine = server
    base = dataclasses.replace(remote_cfg, safety=dataclasses.replace(remote_cfg.safety, inference_stall_s=2.0))
    direct = episode(client_cfg(base, address, heartbeat_period_s=0.2, link_timeout_s=1.0), tmp_path, 3.0)
    # 100 ms each way: a round trip well above what the tiny model's chunk time varies by on a loaded machine
    # (with 20 ms, +1.8 ms of AAL was once measured against the 2 ms asserted below; with 50 ms, +2.5 ms against 5)
    delay_s = 0.1
    proxy = DelayProxy(address, delay_s=delay_s)
    try:
        delayed = episode(client_cfg(base, proxy.address, heartbeat_period_s=0.2, link_timeout_s=1.0), tmp_path, 3.0)
    finally:
        proxy.close()
    round_trip_ms = 2 * delay_s * 1000
    assert direct.stop_reason == delayed.stop_reason == "time limit", (direct.stop_reason, delayed.stop_reason)
    assert delayed.network_ms >= 0.9 * round_trip_ms, delayed.network_ms
    assert delayed.network_ms > direct.network_ms + 0.75 * round_trip_ms, (direct.network_ms, delayed.network_ms)
    # the first action of every chunk waits for the round trip: a round trip more per chunk of 10 actions
    assert delayed.aal_ms >= direct.aal_ms + 0.5 * round_trip_ms / 10, (direct.aal_ms, delayed.aal_ms)

    # The cut link on a server of its own: once (1 run in 4) the server above still held the delayed
    # episode's session when this one connected ("another robot session is active"); see the note.
    second, port = start_server(remote_cfg, engine, "127.0.0.1:0")
    proxy = DelayProxy(f"127.0.0.1:{port}", delay_s=0.0)
    try:
        cut = episode(client_cfg(base, proxy.address, heartbeat_period_s=0.2, link_timeout_s=1.0), tmp_path, 8.0,
                      during=proxy.cut)  # fmt: skip
    finally:
        proxy.close()
        second.stop(grace=0).wait()
    assert cut.faulted and cut.stopped_at_rest and cut.duration_s < 6.0, (cut.stop_reason, cut.duration_s)
    assert "lost" in cut.stop_reason or "stalled" in cut.stop_reason, cut.stop_reason
