"""Where the shipped U-net weights live (one file per input mode, with a model card)."""

from pathlib import Path

SHIPPED_WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
DEFAULT_MODE = "rgbpoints"  # the input of the station's default weights


def shipped_weights_path(mode: str) -> Path:
    """The shipped weights file of an input mode (``rgbpoints``, the default, or
    ``rgbpoints_curvature``; any other mode's file is a user's to train)."""
    return SHIPPED_WEIGHTS_DIR / f"{mode}.pt"
