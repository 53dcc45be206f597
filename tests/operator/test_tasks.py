"""Task files may change only what a task legitimately needs; task names cannot leave tasks/."""

import pytest

from app.errors import UserError
from tasks import get_task, load_task

BODY = "instruction: press it\ntime_limit_s: 30\nreset: r\nsuccess: s\n"


def task_file(tmp_path, name="t", overrides=""):
    path = tmp_path / f"{name}.yaml"
    path.write_text(BODY + (f"overrides:\n{overrides}" if overrides else ""))
    return path


def test_a_task_may_set_its_policy_and_uad_keys(tmp_path):
    sets = "  uad.num_urgent: 3\n  policy.executed_actions: 8\n  policy.action_rate_hz: 15\n"
    path = task_file(tmp_path, overrides=sets)
    assert load_task(path).config_overrides() == ["uad.num_urgent=3", "policy.executed_actions=8",
                                                  "policy.action_rate_hz=15"]  # fmt: skip


@pytest.mark.parametrize("key", ["safety.max_tool_speed_m_s", "robot.max_velocity_rad_s", "controller.servo_period_s",
                                 "gripper.reply_timeout_s", "policy.remote", "safety", "logging.run_dir"])  # fmt: skip
def test_any_other_override_is_refused_naming_file_and_key(tmp_path, key):
    path = task_file(tmp_path, overrides=f"  uad.num_urgent: 3\n  {key}: 1\n")
    with pytest.raises(UserError) as err:
        load_task(path)
    message = str(err.value)
    assert message.startswith(f"{path}:7:3: overrides.{key}: a task may not override it; allowed: uad.*, ")
    assert "\n" not in message


@pytest.mark.parametrize("name", ["../configs/sim", "a/b", "Button", "", "..", "x.yaml"])
def test_task_names_are_validated(tmp_path, name):
    (tmp_path / "configs").mkdir()
    task_file(tmp_path / "configs", "sim")
    with pytest.raises(UserError, match=r"task name .*: only a-z, 0-9, _ and -"):
        get_task(name, tmp_path / "tasks")


def test_a_task_file_with_a_bad_name_is_refused(tmp_path):
    with pytest.raises(UserError, match=r"task name 'Push Button': only a-z, 0-9, _ and -"):
        load_task(task_file(tmp_path, "Push Button"))


def test_a_task_checkpoint_path_is_relative_to_the_task_file(tmp_path, monkeypatch):
    path = tmp_path / "lab" / "t.yaml"
    path.parent.mkdir()
    path.write_text(BODY + "checkpoint_dir: ckpt\ntokenizer_dir: /opt/tok\n")
    monkeypatch.chdir(tmp_path)
    task = load_task(path.relative_to(tmp_path))
    expected = [f"policy.checkpoint_dir={tmp_path / 'lab' / 'ckpt'}", "policy.tokenizer_dir=/opt/tok"]
    assert task.config_overrides() == expected
