"""Weights shipped with the package (loaded by default by :class:`model.encoder.Encoder`)."""

from pathlib import Path

WEIGHTS_DIR = Path(__file__).resolve().parent
DEFAULT_WEIGHTS = WEIGHTS_DIR / "rprnet.pt"
