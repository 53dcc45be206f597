"""Operator tasks: one small YAML file each in this folder (``nova-uad tasks`` lists them).

Keys: ``instruction`` (the exact prompt the checkpoint was finetuned with), ``instruction_verified``
(false until someone checked it against the finetuning data; on the real arm an unverified
instruction must be confirmed by the operator), ``time_limit_s``, ``home_joints_rad`` (optional;
else the robot's from calibration), ``reset`` and ``success`` (what the operator reads),
``checkpoint_dir`` / ``tokenizer_dir`` (optional, the task's own finetuned checkpoint; relative to the
task file's folder) and
``overrides`` (config keys, as with ``--set``; an ``policy.action_rate_hz`` override changes the
tuned U's cache key, so U is tuned again for it).

A task overrides the operator's config file, so it may set only what describes the policy's
execution for that task (:data:`OVERRIDABLE`: the UAD settings and the checkpoint's chunking and
action format); the safety limits, the robot, the controller, the gripper, the cameras and where
runs are written stay the operator's. A task's name is its file's stem, ``[a-z0-9_-]+``.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from app.config import absolute_path
from app.errors import UserError

TASK_DIR = Path(__file__).resolve().parent
KEYS = {"instruction", "instruction_verified", "time_limit_s", "home_joints_rad", "reset", "success",
        "checkpoint_dir", "tokenizer_dir", "overrides", "description"}  # fmt: skip
OVERRIDABLE = ("uad.*", "policy.executed_actions", "policy.action_rate_hz", "policy.chunk_size",
               "policy.action_representation", "policy.action_frame")  # fmt: skip
NAME = re.compile(r"[a-z0-9_-]+")


def overridable(key: str) -> bool:
    return any(key == allowed or (allowed.endswith(".*") and (key == allowed[:-2] or key.startswith(allowed[:-1])))
               for allowed in OVERRIDABLE)  # fmt: skip


def check_name(name: str) -> None:
    if not NAME.fullmatch(name):
        raise UserError(f"task name {name!r}: only a-z, 0-9, _ and - (the name of a file in {TASK_DIR})")


@dataclass(frozen=True)
class Task:
    name: str
    instruction: str
    instruction_verified: bool
    time_limit_s: float
    reset: str
    success: str
    description: str = ""
    home_joints_rad: tuple[float, ...] | None = None
    checkpoint_dir: str | None = None
    tokenizer_dir: str | None = None
    overrides: dict = field(default_factory=dict)

    def config_overrides(self) -> list[str]:
        """The task's settings as --set strings, applied after the operator's config."""
        sets = [f"{k}={json.dumps(v)}" for k, v in self.overrides.items()]  # JSON is YAML: typed values
        if self.checkpoint_dir:
            sets.append(f"policy.checkpoint_dir={self.checkpoint_dir}")
        if self.tokenizer_dir:
            sets.append(f"policy.tokenizer_dir={self.tokenizer_dir}")
        return sets


def _where(path: Path, mark) -> str:
    """FILE:LINE:COLUMN (1-based) of a YAML mark, as compilers print it."""
    return f"{path}:{mark.line + 1}:{mark.column + 1}" if mark is not None else f"{path}:1:1"


def _marks(node) -> dict[str, tuple]:
    """Each top-level key's (key mark, value mark), to point a message at the offending line; the keys of
    ``overrides`` as ``overrides.KEY``."""
    if not isinstance(node, yaml.MappingNode):
        return {}
    marks = {}
    for k, v in node.value:
        if isinstance(k, yaml.ScalarNode):
            marks[k.value] = (k.start_mark, v.start_mark)
            if k.value == "overrides":
                marks |= {f"overrides.{key}": (mark, None) for key, (mark, _) in _marks(v).items()}
    return marks


def load_task(path: Path) -> Task:
    check_name(path.stem)
    text = path.read_text()
    try:
        marks = _marks(yaml.compose(text))
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise UserError(f"{_where(path, mark)}: YAML syntax error: {getattr(exc, 'problem', exc)}") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}:1:1: a task file is a mapping of keys")

    def _fail(key: str, msg: str, at_key: bool = False):
        key_mark, value_mark = marks.get(key, (None, None))
        raise UserError(f"{_where(path, key_mark if at_key else value_mark)}: {key}: {msg}")

    for key in data:
        if key not in KEYS:
            _fail(key, f"unknown key; allowed: {', '.join(sorted(KEYS))}", at_key=True)
    for key in ("instruction", "reset", "success"):
        if not isinstance(data.get(key), str) or not data[key].strip():
            _fail(key, "required text")
    limit = data.get("time_limit_s")
    if isinstance(limit, bool) or not isinstance(limit, (int, float)) or not 1 <= limit <= 3600:
        _fail("time_limit_s", f"bad value {limit!r}; expected seconds in [1, 3600]")
    home = data.get("home_joints_rad")
    if home is not None:
        if (
            not isinstance(home, list)
            or len(home) != 6
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in home)
        ):
            _fail("home_joints_rad", f"bad value {home!r}; expected 6 finite joint angles in rad")
    overrides = data.get("overrides") or {}
    if not isinstance(overrides, dict):
        _fail("overrides", "expected a mapping of config keys to values")
    for key in overrides:
        if not overridable(str(key)):
            _fail(f"overrides.{key}", f"a task may not override it; allowed: {', '.join(OVERRIDABLE)}", at_key=True)
    verified = data.get("instruction_verified", False)
    if not isinstance(verified, bool):
        _fail("instruction_verified", "expected true or false")
    return Task(
        name=path.stem, instruction=data["instruction"].strip(), instruction_verified=verified,
        time_limit_s=float(limit), reset=data["reset"].strip(), success=data["success"].strip(),
        description=str(data.get("description", "")).strip(),
        home_joints_rad=tuple(float(v) for v in home) if home is not None else None,
        checkpoint_dir=_anchored(data.get("checkpoint_dir"), path),
        tokenizer_dir=_anchored(data.get("tokenizer_dir"), path), overrides=overrides,
    )  # fmt: skip


def _anchored(value, task_file: Path):
    """A relative directory in a task file is relative to that file's folder, as in a config file."""
    if not isinstance(value, str) or not value:
        return value
    return absolute_path(value, task_file.resolve().parent)


def load_tasks(directory: Path = TASK_DIR) -> tuple[dict[str, Task], list[str]]:
    """(the good tasks by name, one message per broken task file): one bad file hides no other."""
    good, broken = {}, []
    for path in sorted(directory.glob("*.yaml")):
        try:
            good[path.stem] = load_task(path)
        except UserError as exc:
            broken.append(str(exc))
    return good, broken


def get_task(name: str, directory: Path = TASK_DIR) -> Task:
    check_name(name)
    path = directory / f"{name}.yaml"
    if not path.exists():
        known = ", ".join(p.stem for p in sorted(directory.glob("*.yaml")))
        raise UserError(f"unknown task {name!r}; known tasks: {known} (nova-uad tasks lists them)")
    return load_task(path)
