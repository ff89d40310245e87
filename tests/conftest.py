"""Shared fixtures: the real-data folder (skipped with a reason when absent) and simulated bags."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
REALDATA = Path(os.environ.get("OCCMAE_REALDATA", str(ROOT.parent / "shared" / "realdata")))
SAMPLE_BAG = ROOT / "bags" / "sample_vlp16"


@pytest.fixture(scope="session")
def realdata() -> Path:
    """``$OCCMAE_REALDATA`` (default ``../shared/realdata``); skips when the folder is absent."""
    if not (REALDATA / "README.md").exists():
        pytest.skip(f"real data not found at {REALDATA} (set OCCMAE_REALDATA to the shared/realdata folder)")
    return REALDATA


@pytest.fixture(scope="session")
def sim_bag(tmp_path_factory) -> Path:
    """A 5-frame simulated HDL-64E bag with /tf and /tf_static."""
    from occmae_core.simulate import write_simulated_bag

    return write_simulated_bag(tmp_path_factory.mktemp("sim") / "hdl64", "hdl64", 5, seed=3, progress=False)
