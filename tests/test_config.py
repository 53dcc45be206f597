import math
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from app.cli import main
from app.config import CONFIG_DIR, ConfigError, load_config, urdf_joint_limits

SHIPPED = sorted(CONFIG_DIR.glob("*.yaml"))


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_every_shipped_config_validates(path, capsys):
    assert main(["config", "validate", str(path)]) == 0
    assert capsys.readouterr().out.startswith("OK:")


def test_sim_extends_base_and_keeps_si_defaults():
    cfg = load_config(CONFIG_DIR / "sim.yaml")
    assert cfg.robot.id == "nova2-sim"
    assert cfg.policy.action_rate_hz == 20.0
    assert cfg.robot.servo_period_s == 0.008
    assert [c.name for c in cfg.cameras] == ["front", "wrist"]
    assert cfg.policy.features.images == {"front": "front", "wrist": "wrist"}


def test_overrides_parse_yaml_values():
    cfg = load_config(CONFIG_DIR / "sim.yaml", ["uad.num_urgent=4", "uad.reconcile=false"])
    assert cfg.uad.num_urgent == 4 and cfg.uad.reconcile is False


def test_urdf_limits_match_reference():
    expected = [(-6.28, 6.28), (-3.14, 3.14), (-2.79, 2.79), (-6.28, 6.28), (-6.28, 6.28), (-6.28, 6.28)]
    assert urdf_joint_limits() == expected
    text = (Path(__file__).parent.parent / "drivers/dobot/nova2.urdf").read_text()
    assert "1.5708" not in text and repr(math.pi / 2) in text


def write(tmp_path, text, name="c.yaml"):
    p = tmp_path / name
    p.write_text(text)
    return p


BASE = f"extends: {CONFIG_DIR / 'sim.yaml'}\n"

BAD = {
    "unknown key": (BASE + "uad:\n  num_urgnt: 3\n", "uad.num_urgnt: unknown key"),
    "wrong type": (BASE + "uad:\n  num_steps: ten\n", "uad.num_steps: bad value 'ten'; expected an integer"),
    "bool for int": (BASE + "uad:\n  num_steps: true\n", "uad.num_steps: bad value True"),
    "out of range": (BASE + "robot:\n  servoj_gain: 5000\n", "robot.servoj_gain: value 5000.0 out of range"),
    "wrong length": (BASE + "robot:\n  home_joints_rad: [0, 0]\n", "robot.home_joints_rad: bad value [0, 0]"),
    "bad literal": (BASE + "uad:\n  mode: fast\n", "uad.mode: bad value 'fast'; expected one of 'uad'"),
    "K >= N": (BASE + "uad:\n  num_steps: 4\n  urgent_steps: 4\n", "uad.urgent_steps: K=4 must be below N=4"),
    "U >= S": (BASE + "uad:\n  num_urgent: 10\n", "uad.num_urgent: U=10 must be in 1..S-1"),
    "GAC chunk-relative": (BASE + "uad:\n  ghost_correction: true\n", "GAC applies only to incremental"),
    "GAC without TR": (
        BASE + "policy:\n  action_representation: ee_incremental\nuad:\n  ghost_correction: true\n  reconcile: false\n",
        "GAC needs ghost actions",
    ),
    "servo period below firmware": (BASE + "robot:\n  firmware: v4\n", "below the smallest ServoJ t firmware v4"),
    "limits wider than URDF": (
        BASE + "robot:\n  joint_limits_rad: [[-7, 7], [-3, 3], [-2, 2], [-6, 6], [-6, 6], [-6, 6]]\n",
        "wider than the URDF",
    ),
    "home outside limits": (BASE + "robot:\n  home_joints_rad: [0, 0, 3.0, 0, 0, 0]\n", "outside the joint limits"),
    "inverted box": (BASE + "safety:\n  workspace_box_m: [[1, 0, 0], [0, 1, 1]]\n", "min corner"),
    "non-finite": (BASE + "robot:\n  servo_period_s: .nan\n", "expected a finite number"),
    "unknown camera": (BASE + "policy:\n  features:\n    images: {top: top}\n", "camera 'top' is not in cameras"),
    "yaml syntax": (BASE + "uad: [1, 2\n", "YAML syntax error at line"),
    "not a mapping": ("- 1\n- 2\n", "top level must be a mapping"),
    "missing parent": ("extends: nowhere.yaml\n", "nowhere.yaml: file not found"),
}


@pytest.mark.parametrize("case", BAD, ids=list(BAD))
def test_bad_input_gives_one_line_naming_file_and_key(tmp_path, case):
    text, expected = BAD[case]
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as exc:
        load_config(path)
    msg = str(exc.value)
    assert expected in msg
    assert "\n" not in msg
    assert msg.split(":")[0].endswith(".yaml")


def test_error_names_the_file_that_set_the_key(tmp_path):
    child = write(tmp_path, BASE + "robot:\n  servoj_gain: 5000\n")
    with pytest.raises(ConfigError, match=f"^{child}: robot.servoj_gain"):
        load_config(child)


def test_override_error_names_set():
    with pytest.raises(ConfigError, match=r"^--set: uad.num_urgent"):
        load_config(CONFIG_DIR / "sim.yaml", ["uad.num_urgent=0"])
    with pytest.raises(ConfigError, match="expected key.path=value"):
        load_config(CONFIG_DIR / "sim.yaml", ["uad.num_urgent"])


def test_missing_file_and_circular_extends(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_config(tmp_path / "none.yaml")
    write(tmp_path, "extends: b.yaml\n", "a.yaml")
    write(tmp_path, "extends: a.yaml\n", "b.yaml")
    with pytest.raises(ConfigError, match="circular"):
        load_config(tmp_path / "a.yaml")


def test_calibration_overlay_applies_after_robot_config_and_is_restricted(tmp_path):
    cal = tmp_path / "cal"
    cal.mkdir()
    (cal / "nova2-sim.yaml").write_text(
        "calibration: {date: 2026-12-13, tool: home}\nrobot:\n  home_joints_rad: [0.1, 0, -1.5, 0, 1.5, 0]\n"
    )
    cfg = load_config(CONFIG_DIR / "sim.yaml", calibration_dir=cal)
    assert cfg.robot.home_joints_rad[0] == 0.1
    (cal / "nova2-sim.yaml").write_text("uad:\n  num_steps: 3\n")
    with pytest.raises(ConfigError, match="a calibration overlay may set only"):
        load_config(CONFIG_DIR / "sim.yaml", calibration_dir=cal)


@pytest.mark.parametrize("case", ["unknown key", "wrong type", "out of range", "K >= N", "yaml syntax"])
def test_cli_validate_exits_nonzero_without_traceback(tmp_path, case):
    path = write(tmp_path, BAD[case][0])
    proc = subprocess.run(
        [sys.executable, "-m", "app.cli", "config", "validate", str(path)], capture_output=True, text=True
    )
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and BAD[case][1] in lines[0]


def test_cli_validate_missing_file():
    proc = subprocess.run(
        [sys.executable, "-m", "app.cli", "config", "validate", "/nonexistent/x.yaml"], capture_output=True, text=True
    )
    assert proc.returncode != 0 and proc.stderr.strip() == "error: /nonexistent/x.yaml: file not found"


def test_a_state_component_of_the_wrong_size_is_refused():
    with pytest.raises(ConfigError, match=r"policy.features.state\[0\].size: tool_position has 3 values, not 2"):
        load_config(CONFIG_DIR / "sim.yaml", ["policy.features.state=[{name: tool_position, size: 2, unit: m}]"])


@pytest.mark.parametrize("scale", ["0", "-0.5", "1.5"])
def test_speed_scale_outside_zero_to_one_is_refused(scale):
    with pytest.raises(ConfigError, match="safety.speed_scale"):
        load_config(CONFIG_DIR / "sim.yaml", [f"safety.speed_scale={scale}"])


def test_real_config_runs_no_policy_until_tool_offset_and_box_come_from_calibration(tmp_path):
    from app.config import calibration_refusal

    real = CONFIG_DIR / "real.yaml"
    cfg = load_config(real, calibration_dir=tmp_path)
    assert cfg.safety.speed_scale == 0.25
    reason = calibration_refusal(cfg)
    assert "robot.tool_offset" in reason and "safety.workspace_box_m" in reason
    (tmp_path / "nova2-lab.yaml").write_text(
        "robot:\n  tool_offset: {translation_m: [0, 0, 0.15], rotation_axis_angle_rad: [0, 0, 0]}\n"
        "safety:\n  workspace_box_m: [[0.2, -0.3, 0.02], [0.6, 0.3, 0.5]]\n"
    )
    assert calibration_refusal(load_config(real, calibration_dir=tmp_path)) is None
    overridden = load_config(real, ["safety.workspace_box_m=[[0, 0, 0], [1, 1, 1]]"], calibration_dir=tmp_path)
    assert "safety.workspace_box_m" in calibration_refusal(overridden)
    assert calibration_refusal(load_config(CONFIG_DIR / "sim.yaml")) is None


def test_episode_on_the_uncalibrated_real_config_is_refused_in_one_line():
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "app.cli", "episode", "--config", str(CONFIG_DIR / "real.yaml")],
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert proc.stderr.strip().count("\n") == 0 and "safety.require_calibration" in proc.stderr


# ---------------------------------------------------------------- paths


def test_relative_paths_in_a_file_are_relative_to_that_file_from_any_cwd(tmp_path, monkeypatch):
    lab = tmp_path / "lab"
    (lab / "sub").mkdir(parents=True)
    (lab / "my.eds").write_text((CONFIG_DIR.parent / "drivers/gripper/generic_cia402_gripper.eds").read_text())
    write(lab, BASE + "policy:\n  checkpoint_dir: ckpt\ngripper:\n  canopen:\n"
          "    eds_file: my.eds\nlogging:\n  run_dir: ../records\n", "parent.yaml")  # fmt: skip
    child = write(lab / "sub", "extends: ../parent.yaml\npolicy:\n  tokenizer_dir: ../tok\n"
                  "cameras:\n  - {name: front, source: clip.mp4}\n  - {name: wrist, source: synthetic}\n")  # fmt: skip
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    cfg = load_config(Path("..") / "lab" / "sub" / "c.yaml")
    assert cfg.policy.checkpoint_dir == str(lab / "ckpt")  # set in parent.yaml: relative to lab/
    assert cfg.policy.tokenizer_dir == str(lab / "tok")  # set in sub/c.yaml: relative to lab/sub/
    assert cfg.gripper.canopen.eds_file == str(lab / "my.eds") and cfg.gripper.eds_path() == lab / "my.eds"
    assert cfg.logging.run_dir == str(tmp_path / "records") and cfg.logging.runs_path() == tmp_path / "records"
    assert {c.name: c.source for c in cfg.cameras} == {"front": str(lab / "sub" / "clip.mp4"), "wrist": "synthetic"}
    assert load_config(child).policy == cfg.policy  # the same given absolutely


def test_set_paths_are_relative_to_the_cwd_and_runs_default_to_the_cwd(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = load_config(CONFIG_DIR / "sim.yaml", ["policy.checkpoint_dir=models/mine", "remote.tls_cert=ca.pem"])
    assert cfg.policy.checkpoint_dir == str(tmp_path / "models" / "mine")
    assert cfg.remote.tls_cert == str(tmp_path / "ca.pem")
    assert cfg.logging.run_dir is None and cfg.logging.runs_path() == tmp_path / "runs"
    # base.yaml's own relative paths are relative to configs/, whatever the cwd
    shipped = load_config(CONFIG_DIR / "sim.yaml")
    assert shipped.policy.checkpoint_dir == str(CONFIG_DIR.parent / "models" / "tiny-pi05")
    assert shipped.gripper.eds_path().is_file()


def test_a_dumped_config_holds_absolute_paths_and_reloads_the_same_elsewhere(tmp_path, monkeypatch):
    from app.config import PATH_KEYS, dump_yaml

    monkeypatch.chdir(tmp_path)
    cfg = load_config(CONFIG_DIR / "sim.yaml", ["policy.checkpoint_dir=ckpt", "logging.run_dir=out"])
    run = tmp_path / "runs" / "r1"
    run.mkdir(parents=True)
    write(run, dump_yaml(cfg), "config.yaml")
    dumped = yaml.safe_load((run / "config.yaml").read_text())
    for key in PATH_KEYS:
        section, *rest = key.split(".")
        value = dumped[section]
        for part in rest:
            value = value[part]
        assert value is None or Path(value).is_absolute(), (key, value)
    other = tmp_path / "other"
    other.mkdir()
    monkeypatch.chdir(other)
    again = load_config(run / "config.yaml")
    assert again == cfg and again.policy.checkpoint_dir == str(tmp_path / "ckpt")


def test_the_calibration_gate_needs_the_whole_tool_offset_and_a_real_config_for_a_real_address(tmp_path):
    from app.config import calibration_refusal

    real = CONFIG_DIR / "real.yaml"
    (tmp_path / "nova2-lab.yaml").write_text(
        "robot:\n  tool_offset: {translation_m: [0, 0, 0.15], rotation_axis_angle_rad: [0, 0, 0]}\n"
        "safety:\n  workspace_box_m: [[0.2, -0.3, 0.02], [0.6, 0.3, 0.5]]\n"
    )
    longer = load_config(real, ["robot.tool_offset.translation_m=[0, 0, 0.30]"], calibration_dir=tmp_path)
    assert "robot.tool_offset" in calibration_refusal(longer)  # a --set of half the offset is not calibrated
    sim_at_a_real_arm = load_config(CONFIG_DIR / "sim.yaml", ["robot.address=192.0.2.10"])  # never dialled
    assert "not the simulator's loopback" in calibration_refusal(sim_at_a_real_arm)
    assert calibration_refusal(load_config(CONFIG_DIR / "sim.yaml", ["robot.address=localhost"])) is None
