"""Loading a pi0.5 checkpoint and its processors from local directories.

A checkpoint directory holds what ``PI05Policy.save_pretrained`` and the processor pipelines'
``save_pretrained`` write: ``config.json``, ``model.safetensors``,
``policy_preprocessor.json`` and ``policy_postprocessor.json`` (plus their state files). The
tokenizer comes from its own local directory. The config's feature mapping is checked against
the checkpoint's own config; any mismatch or missing file is a :class:`PolicyLoadError` naming
the file and what was expected.

A checkpoint trained with LeRobot's ``use_relative_actions`` has a post-processor that already
adds ``observation.state[:A]`` to the actions, element by element, except the dimensions whose
names match ``relative_exclude_joints``: what comes out is absolute. The config must then say so
(``policy.action_representation: ee_absolute`` or ``joint_absolute``), or the app would add the
chunk's reference pose a second time; see :func:`check_relative_actions`.
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import torch

from app.config import PolicyConfig, absolute_path
from app.errors import PolicyLoadError
from app.policy.architecture import Architecture, custom_architecture

PREPROCESSOR_FILE = "policy_preprocessor.json"
POSTPROCESSOR_FILE = "policy_postprocessor.json"
REQUIRED_FILES = ("config.json", "model.safetensors", PREPROCESSOR_FILE, POSTPROCESSOR_FILE)
IMAGE_PREFIX = "observation.images."
log = logging.getLogger(__name__)


class _QuietLoadWarnings(logging.Filter):
    """LeRobot warns about every SigLIP patch-embedding key of every checkpoint; it is not actionable."""

    def filter(self, record: logging.LogRecord) -> bool:
        return "Vision embedding key might need handling" not in record.getMessage()


@dataclass
class LoadedPolicy:
    policy: object  # PI05Policy
    preprocessor: object  # PolicyProcessorPipeline
    postprocessor: object
    checkpoint_dir: Path
    architecture: Architecture | None
    # use_relative_actions: per action dimension, whether the post-processor adds observation.state to it
    relative_mask: tuple[bool, ...] | None = None


def resolve(path: str) -> Path:
    """A path from a PolicyConfig: a loaded config's are absolute; one built in code is taken from the cwd."""
    return Path(absolute_path(path))


def load_tokenizer(tokenizer_dir: Path):
    from transformers import AutoTokenizer

    if not tokenizer_dir.is_dir():
        raise PolicyLoadError(f"{tokenizer_dir}: tokenizer directory not found (policy.tokenizer_dir)")
    try:
        return AutoTokenizer.from_pretrained(str(tokenizer_dir), local_files_only=True)
    except (OSError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise PolicyLoadError(f"{tokenizer_dir}: not a usable tokenizer directory: {first}") from None


def check_feature_mapping(checkpoint_config, policy_cfg: PolicyConfig, config_path: Path) -> None:
    """The config's cameras, state and action must be what the checkpoint was trained on."""
    features = policy_cfg.features
    ckpt_images = sorted(k[len(IMAGE_PREFIX) :] for k in checkpoint_config.image_features)
    ours = sorted(features.images)
    if ckpt_images != ours:
        raise PolicyLoadError(
            f"{config_path}: checkpoint images are {ckpt_images}, config policy.features.images maps {ours}"
        )
    state = checkpoint_config.input_features.get("observation.state")
    state_dim = sum(c.size for c in features.state)
    if state is None or state.shape[0] != state_dim:
        got = None if state is None else state.shape[0]
        raise PolicyLoadError(
            f"{config_path}: checkpoint observation.state has dimension {got}, "
            f"config policy.features.state adds up to {state_dim}"
        )
    action = checkpoint_config.output_features.get("action")
    if action is None or action.shape[0] != features.action_dim:
        got = None if action is None else action.shape[0]
        raise PolicyLoadError(
            f"{config_path}: checkpoint action has dimension {got}, config policy.features.action_dim is "
            f"{features.action_dim}"
        )
    if checkpoint_config.chunk_size != policy_cfg.chunk_size:
        raise PolicyLoadError(
            f"{config_path}: checkpoint chunk_size is {checkpoint_config.chunk_size}, "
            f"config policy.chunk_size is {policy_cfg.chunk_size}"
        )
    check_relative_actions(checkpoint_config, policy_cfg, config_path)


ABSOLUTE_FOR = {"ee": "ee_absolute", "joint": "joint_absolute"}


def relative_mask(checkpoint_config, action_dim: int) -> tuple[bool, ...] | None:
    """Which action dimensions LeRobot's post-processor adds the state to (None: use_relative_actions is off).

    Built by LeRobot's own step from the checkpoint's ``relative_exclude_joints`` and
    ``action_feature_names`` (without names every dimension is relative, the gripper too).
    """
    from lerobot.processor.relative_action_processor import RelativeActionsProcessorStep

    if not getattr(checkpoint_config, "use_relative_actions", False):
        return None
    step = RelativeActionsProcessorStep(
        enabled=True,
        exclude_joints=list(getattr(checkpoint_config, "relative_exclude_joints", None) or []),
        action_names=getattr(checkpoint_config, "action_feature_names", None),
    )
    return tuple(step._build_mask(action_dim))


def _state_labels(policy_cfg: PolicyConfig) -> list[str]:
    names = {"joint_positions": "joint", "joint_velocities": "joint velocity", "tool_position": "translation",
             "tool_rotation": "rotation", "gripper": "gripper"}  # fmt: skip
    return [f"{names[c.name]} {k}" for c in policy_cfg.features.state for k in range(c.size)]


def _action_labels(policy_cfg: PolicyConfig) -> list[str]:
    layout = policy_cfg.features.action_layout
    labels = ["unused"] * policy_cfg.features.action_dim
    for name in ("translation", "rotation", "joints", "gripper"):
        for k, i in enumerate(getattr(layout, name)):
            labels[i] = f"{name.removesuffix('s')} {k}"
    return labels


def check_relative_actions(checkpoint_config, policy_cfg: PolicyConfig, config_path: Path) -> None:
    """A use_relative_actions checkpoint: its actions come out absolute; the config must treat them so."""
    mask = relative_mask(checkpoint_config, policy_cfg.features.action_dim)
    if mask is None:
        return
    rep = policy_cfg.action_representation
    absolute = ABSOLUTE_FOR["ee" if rep.startswith("ee_") else "joint"]
    if rep != absolute:
        raise PolicyLoadError(
            f"{config_path}: the checkpoint was trained with use_relative_actions, so LeRobot's post-processor "
            f"already adds observation.state and its actions are absolute; policy.action_representation {rep} "
            f"would add the state a second time: set policy.action_representation: {absolute}"
        )
    if policy_cfg.chunk_reference == "commanded":
        raise PolicyLoadError(
            f"{config_path}: the checkpoint was trained with use_relative_actions (relative to the observed "
            "state): policy.chunk_reference: commanded is refused for it; use measured"
        )
    state, action = _state_labels(policy_cfg), _action_labels(policy_cfg)
    for i, relative in enumerate(mask):
        if relative and (i >= len(state) or state[i] != action[i]):
            got = state[i] if i < len(state) else "nothing (the state is shorter)"
            raise PolicyLoadError(
                f"{config_path}: the checkpoint was trained with use_relative_actions: action[{i}] ({action[i]}) "
                f"gets observation.state[{i}] added, which is {got} in policy.features.state; the state must "
                "start with the action's pose layout (or name the dimension in relative_exclude_joints)"
            )


def apply_torch_threads(policy_cfg: PolicyConfig) -> None:
    """policy.torch_threads (0: torch's default), set where the policy is built, once for every caller."""
    if policy_cfg.torch_threads:
        torch.set_num_threads(policy_cfg.torch_threads)


def load_policy(policy_cfg: PolicyConfig) -> LoadedPolicy:
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import make_pre_post_processors
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    apply_torch_threads(policy_cfg)
    ckpt = resolve(policy_cfg.checkpoint_dir)
    if not ckpt.is_dir():
        raise PolicyLoadError(
            f"{ckpt}: checkpoint directory not found (policy.checkpoint_dir); "
            "for the simulation model run `nova-uad make-tiny-policy models/tiny-pi05`"
        )
    for name in REQUIRED_FILES:
        if not (ckpt / name).is_file():
            raise PolicyLoadError(
                f"{ckpt / name}: missing; a pi0.5 checkpoint directory needs {', '.join(REQUIRED_FILES)}"
            )
    try:
        raw = json.loads((ckpt / "config.json").read_text())
    except json.JSONDecodeError as exc:
        raise PolicyLoadError(f"{ckpt / 'config.json'}: not valid JSON ({exc.msg} at line {exc.lineno})") from None
    if raw.get("type") != "pi05":
        raise PolicyLoadError(f"{ckpt / 'config.json'}: policy type is {raw.get('type')!r}, expected 'pi05'")

    config = PreTrainedConfig.from_pretrained(str(ckpt), local_files_only=True)
    assert isinstance(config, PI05Config)
    check_feature_mapping(config, policy_cfg, ckpt / "config.json")
    config.device = policy_cfg.device
    config.dtype = policy_cfg.dtype
    tokenizer = load_tokenizer(resolve(policy_cfg.tokenizer_dir))
    if tokenizer.vocab_size > _vocab_size(ckpt, config):
        raise PolicyLoadError(
            f"{resolve(policy_cfg.tokenizer_dir)}: tokenizer has {tokenizer.vocab_size} tokens, more than the "
            f"checkpoint's embedding ({_vocab_size(ckpt, config)})"
        )

    _read_weight_index(ckpt / "model.safetensors")
    arch = Architecture.load(ckpt)
    chatter = io.StringIO()  # LeRobot prints its loading progress; keep it off the operator's terminal
    quiet = _QuietLoadWarnings()
    root = logging.getLogger()
    root.addFilter(quiet)
    try:
        with custom_architecture(arch), contextlib.redirect_stdout(chatter):
            policy = PI05Policy.from_pretrained(str(ckpt), config=config, local_files_only=True, strict=True)
    finally:
        root.removeFilter(quiet)
    log.debug("pi0.5 loading: %s", chatter.getvalue())
    _check_weights_loaded(policy, ckpt)
    policy.eval()

    device = policy_cfg.device
    preprocessor, postprocessor = make_pre_post_processors(
        config,
        pretrained_path=str(ckpt),
        preprocessor_overrides={
            "tokenizer_processor": {"tokenizer": tokenizer},
            "device_processor": {"device": device},
        },
    )
    mask = relative_mask(config, policy_cfg.features.action_dim)
    _check_saved_relative_step(preprocessor, mask, policy_cfg.features.action_dim, ckpt)
    return LoadedPolicy(policy, preprocessor, postprocessor, ckpt, arch, mask)


def _check_saved_relative_step(preprocessor, mask, action_dim: int, ckpt: Path) -> None:
    """The saved pipeline is what runs: its relative step must agree with the checkpoint's config."""
    from lerobot.processor.relative_action_processor import RelativeActionsProcessorStep

    step = next((s for s in preprocessor.steps if isinstance(s, RelativeActionsProcessorStep)), None)
    saved = tuple(step._build_mask(action_dim)) if step is not None and step.enabled else None
    if saved != mask:
        raise PolicyLoadError(
            f"{ckpt / PREPROCESSOR_FILE}: its relative-actions step ({_describe(saved)}) disagrees with "
            f"config.json's use_relative_actions ({_describe(mask)})"
        )


def _describe(mask: tuple[bool, ...] | None) -> str:
    return "off" if mask is None else f"relative dims {[i for i, m in enumerate(mask) if m]}"


def _vocab_size(ckpt: Path, config) -> int:
    arch = Architecture.load(ckpt)
    return arch.vocab_size if arch is not None else 257152


# A few tensors whose presence proves the checkpoint's weights, not fresh initial values, are in
# the model (LeRobot's from_pretrained only warns and returns an unloaded model on a read error).
WEIGHT_PROBES = ("time_mlp_in.weight", "action_out_proj.weight", "gemma_expert.model.norm.dense.weight")


def _read_weight_index(path: Path) -> list[str]:
    from safetensors import SafetensorError, safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            return list(f.keys())
    except (SafetensorError, OSError) as exc:
        raise PolicyLoadError(f"{path}: not a readable safetensors file ({exc})") from None


def _check_weights_loaded(policy, ckpt: Path) -> None:
    from safetensors import safe_open

    params = dict(policy.named_parameters())
    path = ckpt / "model.safetensors"
    with safe_open(str(path), framework="pt") as f:
        keys = list(f.keys())
        for probe in WEIGHT_PROBES:
            key = next((k for k in keys if k.endswith(probe)), None)
            if key is None:
                raise PolicyLoadError(f"{path}: has no {probe}; not a pi0.5 checkpoint")
            name = key if key.startswith("model.") else f"model.{key}"
            saved = f.get_tensor(key).to(torch.float32)
            loaded = params[name].detach().to("cpu", torch.float32) if name in params else None
            if loaded is None or loaded.shape != saved.shape or not torch.allclose(loaded, saved, atol=1e-2, rtol=1e-2):
                raise PolicyLoadError(f"{path}: {probe} did not load into the model (incompatible checkpoint)")
