"""nova-uad: pi0.5 with Urgency-Aware Denoising on a Dobot Nova 2."""

import os

# Nothing is ever downloaded at run time: checkpoints and tokenizers come from local directories.
# Set before any Hugging Face library is imported (they read these once, at import).
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
