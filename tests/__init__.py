"""The test suite; its layout mirrors the admap package."""
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
