"""A recording read back with Rerun's own reader (rerun.chunk.RrdReader) against the episode's JSON."""

import json
from collections import Counter
from pathlib import Path

import rerun.chunk as rrc

from tests.runtime.test_episode_e2e import run_episode, sim_cfg

NAMES = ("x_m", "y_m", "z_m", "rx_rad", "ry_rad", "rz_rad", "gripper")


def rows_by_entity(path) -> tuple[Counter, dict[str, set]]:
    """Temporal rows per entity path and the timelines each entity is logged on (static data left out)."""
    rows, timelines = Counter(), {}
    for chunk in rrc.RrdReader(path).stream():
        if chunk.is_static:
            continue
        rows[chunk.entity_path] += chunk.num_rows
        timelines.setdefault(chunk.entity_path, set()).update(chunk.timeline_names)
    return rows, timelines


def test_recording_entities_timelines_and_rows_match_the_episode(tmp_path):
    result, _ = run_episode(tmp_path, sim_cfg(**{"uad.mode": "uad"}), seconds=3.0)
    record = json.loads((tmp_path / f"episode-{result.episode_id}.json").read_text())
    assert record["dropped_log_records"] == 0  # otherwise the counts below may legitimately fall short
    rows, timelines = rows_by_entity(record["recording"])

    for name in NAMES:  # executed actions: one row each, at the tick it started
        assert rows[f"/actions/executed/{name}"] == record["executed_actions"]
        # each chunk's urgent and tail actions once, at their release time
        assert rows[f"/actions/urgent/{name}"] == record["chunks"]
        assert rows[f"/actions/tail/{name}"] == record["chunks"]
        assert rows[f"/actions/ghost/{name}"] == 0  # the sleeping stand-in makes no ghost actions
    assert rows["/actions/executed/kind"] == record["executed_actions"]
    assert rows["/gripper/target"] == record["executed_actions"]
    for entity in ("/latency/aal_ms", "/latency/dbl_ms", "/latency/wait_ms", "/latency/tick_delay_ms"):
        assert rows[entity] == len(record["per_chunk"]) == record["chunks"]

    # joints every 4th tick, and the tool position from both joint sets, as points and as series
    joint_rows = rows["/joints/commanded/j1"]
    assert joint_rows > 0
    for label in ("measured", "commanded"):
        assert rows[f"/tool/{label}"] == joint_rows
        assert all(rows[f"/tool_position/{label}/{axis}"] == joint_rows for axis in ("x_m", "y_m", "z_m"))
    # cameras at their own rate, decimated to logging.camera_rate_hz (10 Hz): never more than that
    for cam in ("front", "wrist"):
        assert 0.5 * 10 * record["duration_s"] - 2 <= rows[f"/cameras/{cam}"] <= 10 * record["duration_s"] + 2
    assert rows["/gripper/measured"] > 0

    assert all("episode" in t for t in timelines.values())
    assert not any("action_index" in t for t in timelines.values())
    assert Path(record["recording"]).exists()
