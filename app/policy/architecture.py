"""Building pi0.5 at sizes other than LeRobot's two fixed Gemma variants.

LeRobot 0.6.1's ``PI05Config`` knows only ``gemma_2b`` / ``gemma_300m`` and writes the SigLIP
and vocabulary sizes into ``PaliGemmaWithExpertModel.__init__``. A checkpoint built at other
sizes (the tiny test model) records them in ``ARCHITECTURE_FILE``; while such a policy is
constructed, :func:`custom_architecture` makes LeRobot's constructor see those sizes, and
restores it afterwards. A real pi0.5 checkpoint has no such file and is built untouched.
"""

from __future__ import annotations

import contextlib
import json
import threading
from dataclasses import asdict, dataclass
from pathlib import Path

from lerobot.policies.pi05 import modeling_pi05

ARCHITECTURE_FILE = "nova_uad_architecture.json"
_BUILD_LOCK = threading.Lock()


@dataclass(frozen=True)
class GemmaSize:
    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int


@dataclass(frozen=True)
class VisionSize:
    hidden_size: int
    num_hidden_layers: int
    num_attention_heads: int
    intermediate_size: int
    patch_size: int


@dataclass(frozen=True)
class Architecture:
    vlm: GemmaSize
    expert: GemmaSize
    vision: VisionSize
    vocab_size: int

    def __post_init__(self):
        # The VLM and the expert share the per-layer KV cache.
        for name in ("depth", "num_heads", "num_kv_heads", "head_dim"):
            if getattr(self.vlm, name) != getattr(self.expert, name):
                raise ValueError(f"VLM and expert must share {name}")

    def save(self, directory: Path) -> None:
        (Path(directory) / ARCHITECTURE_FILE).write_text(json.dumps(asdict(self), indent=2) + "\n")

    @classmethod
    def load(cls, directory: Path) -> Architecture | None:
        path = Path(directory) / ARCHITECTURE_FILE
        if not path.exists():
            return None
        data = json.loads(path.read_text())
        return cls(
            vlm=GemmaSize(**data["vlm"]),
            expert=GemmaSize(**data["expert"]),
            vision=VisionSize(**data["vision"]),
            vocab_size=int(data["vocab_size"]),
        )


TINY = Architecture(
    vlm=GemmaSize(width=64, depth=2, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=8),
    expert=GemmaSize(width=32, depth=2, mlp_dim=64, num_heads=8, num_kv_heads=1, head_dim=8),
    vision=VisionSize(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64, patch_size=14),
    vocab_size=1024,
)


@contextlib.contextmanager
def custom_architecture(arch: Architecture | None):
    """While active, ``PI05Policy(config)`` builds a model of ``arch``'s sizes (None: no change)."""
    if arch is None:
        yield
        return
    sizes = {"gemma_2b": arch.vlm, "gemma_300m": arch.expert}
    vision = {**asdict(arch.vision), "projection_dim": arch.vlm.width}
    build_vlm = modeling_pi05.PaliGemmaForConditionalGenerationWithPiGemma
    build_expert = modeling_pi05.PiGemmaForCausalLM

    def get_gemma_config(variant: str):
        return modeling_pi05.GemmaConfig(**asdict(sizes[variant]))

    # Applied after LeRobot has written its fixed SigLIP and vocabulary sizes into the configs.
    def tiny_vlm(config):
        for key, value in vision.items():
            setattr(config.vision_config, key, value)
        config.text_config.vocab_size = arch.vocab_size
        return build_vlm(config=config)

    def tiny_expert(config):
        config.vocab_size = arch.vocab_size
        return build_expert(config=config)

    patched = {
        "get_gemma_config": get_gemma_config,
        "PaliGemmaForConditionalGenerationWithPiGemma": tiny_vlm,
        "PiGemmaForCausalLM": tiny_expert,
    }
    with _BUILD_LOCK:
        saved = {name: getattr(modeling_pi05, name) for name in patched}
        for name, value in patched.items():
            setattr(modeling_pi05, name, value)
        try:
            yield
        finally:
            for name, value in saved.items():
                setattr(modeling_pi05, name, value)
