"""nova-uad: pi0.5 with Urgency-Aware Denoising on a Dobot Nova 2."""

import logging
import os

# Nothing is ever downloaded at run time: checkpoints and tokenizers come from local directories.
# Set before any Hugging Face library is imported (they read these once, at import).
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")


class _TorchcodecFallback(logging.Filter):
    """LeRobot's datasets fall back to PyAV (which brings its own FFmpeg) when torchcodec finds no system
    FFmpeg, and log torchcodec's whole load failure, a traceback per FFmpeg version, while doing so."""

    def filter(self, record: logging.LogRecord) -> bool:
        if "'torchcodec' is installed but cannot be loaded" in record.getMessage():
            record.msg, record.args = "torchcodec cannot load (no system FFmpeg): videos are decoded with PyAV", ()
        return True


logging.getLogger("lerobot.utils.import_utils").addFilter(_TorchcodecFallback())
