"""Where the tests find the repository's files: samples, real recordings, docs."""

from __future__ import annotations

from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SAMPLES = ROOT / "data_samples"
REAL = SAMPLES / "real"
DOCS = ROOT / "docs"
