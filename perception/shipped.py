"""Where the shipped U-net weights live (one file per input mode, with a model card)."""

from pathlib import Path

SHIPPED_WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"


def shipped_weights_path(mode: str) -> Path:
    """The shipped weights file of an input mode (``rgb``, ``rgbd`` or ``rgbpoints``)."""
    return SHIPPED_WEIGHTS_DIR / f"{mode}.pt"
