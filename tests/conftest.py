"""Shared fixtures: the real-data folder (skipped with a reason when absent) and simulated bags."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# A private DDS domain for this test run, on this machine only, inherited by every process the tests start.
os.environ["ROS_DOMAIN_ID"] = os.environ.get("OCCMAE_TEST_DOMAIN_ID", str(1 + os.getpid() % 100))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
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
