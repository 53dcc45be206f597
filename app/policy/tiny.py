"""`nova-uad make-tiny-policy DIR`: a tiny, randomly initialised pi0.5 for tests and the mock.

It is saved through the same ``save_pretrained`` paths as a real checkpoint (policy, pre- and
post-processor) and loads through :func:`app.policy.loading.load_policy`. Its only extra file is
the architecture record (LeRobot cannot name these sizes). The time-conditioning weights are
randomised, since LeRobot zero-initialises adaRMSNorm's modulation and a fresh model would
ignore time. The tokenizer is a small byte-level BPE trained here on prompt-like text.

``relative_actions=True`` saves it as LeRobot's ``use_relative_actions`` training would: action
names from the layout, the gripper in ``relative_exclude_joints`` (kept absolute), and the action
statistics in relative space (the pose dimensions centred on zero, as :func:`tiny_stats` has them).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from app.config import Config
from app.policy.architecture import TINY, custom_architecture

TINY_IMAGE_PX = 28
TINY_PROMPT_TOKENS = 48
TOKENIZER_SUBDIR = "tokenizer"


def build_tokenizer(directory: Path, vocab_size: int = 512):
    """Train and save a byte-level BPE tokenizer, wrapped as a Hugging Face fast tokenizer."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE(unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(
        vocab_size=vocab_size,
        show_progress=False,
        special_tokens=["<pad>", "<eos>", "<bos>", "<unk>"],
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
    )
    words = [
        "Task:",
        "State:",
        "Action:",
        "press",
        "the",
        "button",
        "pick",
        "grapes",
        "place",
        "flower",
        "vase",
        "tidy",
        "up",
        "table",
        "stack",
        "cups",
        "blocks",
        "put",
        "in",
        "on",
        "bowl",
        "red",
        "blue",
    ]
    corpus = [" ".join(words)] + [" ".join(str(i) for i in range(j, 256, 7)) for j in range(7)]
    tok.train_from_iterator(corpus * 4, trainer=trainer)
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token="<pad>", eos_token="<eos>", bos_token="<bos>", unk_token="<unk>"
    )
    directory.mkdir(parents=True, exist_ok=True)
    fast.save_pretrained(str(directory))
    return fast


def tiny_stats(cfg: Config) -> dict[str, dict[str, np.ndarray]]:
    """Normalisation statistics for the sim feature mapping, in robot units."""
    state, action = [], []
    for comp in cfg.policy.features.state:
        span = {"m": 0.6, "axis_angle_rad": np.pi, "rad": np.pi, "rad_s": 1.5, "fraction": 0.5}[comp.unit]
        centre = 0.5 if comp.unit == "fraction" else 0.0
        state += [(centre, span)] * comp.size
    layout = cfg.policy.features.action_layout
    for i in range(cfg.policy.features.action_dim):
        # Small spans: a random network's outputs reach a few times q01..q99, and the mock arm should
        # wander around its start pose, not leap across the workspace.
        if i in layout.translation:
            action.append((0.0, 0.005))  # chunk-relative metres
        elif i in layout.rotation:
            action.append((0.0, 0.02))
        elif i in layout.gripper:
            action.append((0.5, 0.5))
        else:
            action.append((0.0, 0.5))

    def stats(pairs):
        centre = np.array([c for c, _ in pairs], dtype=np.float32)
        span = np.array([s for _, s in pairs], dtype=np.float32)
        return {
            "mean": centre,
            "std": span / 2,
            "min": centre - span,
            "max": centre + span,
            "q01": centre - span,
            "q99": centre + span,
            "q10": centre - span / 2,
            "q90": centre + span / 2,
        }

    return {"observation.state": stats(state), "action": stats(action)}


def dataset_stats(cfg: Config, root: Path, repo_id: str | None = None, relative_actions: bool = False) -> dict:
    """Normalisation statistics of observation.state and action from a recorded dataset, as LeRobot computed
    them (for ``relative_actions``, LeRobot's relative-action statistics over every chunk of the dataset);
    UserError when the dataset's features are not the config's feature mapping."""
    from lerobot.datasets import LeRobotDataset
    from lerobot.datasets.compute_stats import compute_relative_action_stats

    from app.errors import UserError
    from app.logging.recorder import action_names, state_names

    if not (root / "meta" / "info.json").is_file():
        raise UserError(f"--dataset {root}: not a LeRobot dataset (no meta/info.json)")
    dataset = LeRobotDataset(repo_id or f"local/{root.name}", root=root)
    features, mapping = dataset.meta.features, cfg.policy.features
    expected = {
        "observation.state": state_names(mapping),
        "action": action_names(mapping.action_layout, mapping.action_dim),
    }
    for key, names in expected.items():
        if key not in features or list(features[key].get("names") or []) != names:
            got = features.get(key, {}).get("names")
            raise UserError(f"--dataset {root}: {key} holds {got}, the config's feature mapping {names}")
    images = {k.removeprefix("observation.images.") for k in features if k.startswith("observation.images.")}
    if images != set(mapping.images):
        wanted = sorted(mapping.images)
        raise UserError(f"--dataset {root}: images {sorted(images)}, the config's feature mapping {wanted}")
    stats = {key: {name: np.asarray(value, dtype=np.float32) for name, value in dataset.meta.stats[key].items()}
             for key in expected}  # fmt: skip
    if relative_actions:
        relative = compute_relative_action_stats(dataset.hf_dataset, features, cfg.policy.chunk_size, ["gripper"])
        stats["action"] = {name: np.asarray(value, dtype=np.float32) for name, value in relative.items()}
    return stats


def make_tiny_policy(directory: str | Path, cfg: Config, seed: int = 0, relative_actions: bool = False,
                     stats: dict | None = None) -> Path:  # fmt: skip
    """``stats``: normalisation statistics to save (:func:`dataset_stats`), else :func:`tiny_stats`."""
    from lerobot.configs.types import FeatureType, PolicyFeature
    from lerobot.policies.pi05 import processor_pi05
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    features = cfg.policy.features
    state_dim = sum(c.size for c in features.state)
    inputs = {
        f"observation.images.{key}": PolicyFeature(FeatureType.VISUAL, (3, TINY_IMAGE_PX, TINY_IMAGE_PX))
        for key in features.images
    }
    inputs["observation.state"] = PolicyFeature(FeatureType.STATE, (state_dim,))
    config = PI05Config(
        image_resolution=(TINY_IMAGE_PX, TINY_IMAGE_PX),
        tokenizer_max_length=TINY_PROMPT_TOKENS,
        chunk_size=cfg.policy.chunk_size,
        n_action_steps=cfg.policy.chunk_size,
        num_inference_steps=cfg.uad.num_steps,
        device="cpu",
        input_features=inputs,
        output_features={"action": PolicyFeature(FeatureType.ACTION, (features.action_dim,))},
    )
    if relative_actions:
        from app.logging.recorder import action_names

        config.use_relative_actions = True
        config.relative_exclude_joints = ["gripper"]
        config.action_feature_names = action_names(features.action_layout, features.action_dim)
    torch.manual_seed(seed)
    with custom_architecture(TINY):
        policy = PI05Policy(config)
    randomise_time_conditioning(policy, seed)
    policy.save_pretrained(str(directory))
    TINY.save(directory)

    tokenizer = build_tokenizer(directory / TOKENIZER_SUBDIR)
    original = processor_pi05.TokenizerProcessorStep

    def local_tokenizer_step(**kwargs):
        kwargs.pop("tokenizer_name", None)
        return original(tokenizer=tokenizer, **kwargs)

    processor_pi05.TokenizerProcessorStep = local_tokenizer_step
    try:
        pre, post = processor_pi05.make_pi05_pre_post_processors(config, dataset_stats=stats or tiny_stats(cfg))
    finally:
        processor_pi05.TokenizerProcessorStep = original
    pre.save_pretrained(str(directory))
    post.save_pretrained(str(directory))
    return directory


def randomise_time_conditioning(policy, seed: int = 0) -> None:
    """Give adaRMSNorm's modulation and the time MLP random weights so flow time matters."""
    gen = torch.Generator().manual_seed(seed + 1)
    model = policy.model
    with torch.no_grad():
        for name, param in model.named_parameters():
            if ".dense." in name or name.startswith(("time_mlp_in", "time_mlp_out")):
                param.copy_(torch.randn(param.shape, generator=gen) * 0.2)
