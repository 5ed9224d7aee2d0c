"""Robot, bin and object models of the station, authored in this repo (no network)."""
from pathlib import Path

MODELS_DIR = Path(__file__).resolve().parent
WIDOWX_SDF = MODELS_DIR / "wx250s_suction.sdf"
