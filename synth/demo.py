"""The embedded demo dataset: one small scanned room made by the synthetic generator.

The committed ``demo/`` folder was made by :data:`DEMO_COMMAND` (its README says so too). It skips the fused volume (.vox) to stay a few megabytes; the
scan mesh, annotations and CAD models are those of a full dataset.
"""
from __future__ import annotations

from pathlib import Path

from .dataset import SynthSettings, make_dataset

DEMO_SCAN_ID = "scene0000_00"
DEMO_SETTINGS = SynthSettings(scenes=1, seed=2, models_per_family=3, frames=200, kinds=["office"], write_vox=False)
DEMO_COMMAND = ("scan2cad synth --out demo --scenes 1 --seed 2 --models-per-family 3 --frames 200 "
                "--kinds office --no-vox --overwrite")


def make_demo_dataset(out: str | Path) -> Path:
    return make_dataset(out, DEMO_SETTINGS, workers=1, overwrite=True, progress=False)
