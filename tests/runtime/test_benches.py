"""The benches' own figures: what they measure is the path they name."""

from app.benches.control import run_control_bench
from app.benches.servo import target_lines
from app.config import CONFIG_DIR, load_config


def test_bench_control_times_the_servo_loops_own_ticks_on_the_mock_in_cpu_and_wall_time():
    result = run_control_bench(load_config(CONFIG_DIR / "sim.yaml"), 150)
    assert result["actions_executed"] >= 150 // 7  # the loop executed the circle's actions, one every T_act
    cpu, wall = result["tick_cpu"], result["tick_wall"]
    assert 0 < cpu["median_us"] <= wall["median_us"]  # one thread's CPU time never exceeds the time it took
    assert cpu["median_us"] <= cpu["p99_us"] <= cpu["max_us"]
    assert set(result["parts_cpu"]) == {"ik_warm_start", "ruckig_update", "ruckig_replan", "braking_margin"}
    assert result["tick_cpu_target_p99_us"] == 300.0 and result["tick_cpu_target_median_us"] == 150.0


def test_bench_servo_judges_the_chunk_time_against_inference_alone_and_the_controllers_cpu():
    row = {"servo": "process", "realtime": True, "load": "full", "p99_err_ms": 0.2, "overruns": 0,
           "cpu_percent": 10.0, "chunk_ms": 120.0, "chunk_ms_isolated": 100.0}  # fmt: skip
    lines = target_lines([row])
    assert "chunk time process vs inference alone +20.0% (within 10%): NOT met" in lines
    assert "controller CPU 10.0% of a core <= 12%: met" in lines
    row.update(chunk_ms=105.0, cpu_percent=12.5)
    lines = target_lines([row])
    assert "chunk time process vs inference alone +5.0% (within 10%): met" in lines
    assert "controller CPU 12.5% of a core <= 12%: NOT met" in lines
