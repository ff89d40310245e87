"""Shared fixtures: the real-data folder (skipped with a reason when absent) and simulated bags."""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# scripts/test.sh runs the suite on two pytest-xdist workers. Each worker and every process it starts computes on
# one thread: two workers of two threads each on two cores took the longest test 90 -> 260 s (torch's threads
# spin while they wait for each other).
WORKER = os.environ.get("PYTEST_XDIST_WORKER")  # "gw0", "gw1", ...; None outside xdist
if WORKER:
    os.environ["OMP_NUM_THREADS"] = "1"
    # The few tests that compute on two threads share the cores with the other worker: OpenMP threads that spin
    # while they wait for a descheduled partner take the cores from it (a training run beside another job fell
    # from 1.7 to 0.25 steps/s); waiting passively they sleep.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# A private DDS domain for this test run, on this machine only, inherited by every process the tests start: one per
# worker, so that two workers' nodes never hear each other's topics.
if WORKER:
    run = int(os.environ.get("PYTEST_XDIST_TESTRUNUID", "0")[:8] or "0", 16)
    _domain = 1 + (run % 25) * 4 + int(WORKER[2:]) % 4
else:
    _domain = 1 + os.getpid() % 100
os.environ["ROS_DOMAIN_ID"] = os.environ.get("OCCMAE_TEST_DOMAIN_ID", str(_domain))
os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
# The shared source index of pretraining (occmae_core.sources.index) in a folder of this run, never the user's.
os.environ.setdefault("OCCMAE_CACHE", tempfile.mkdtemp(prefix="occmae-test-cache-"))
REALDATA = Path(os.environ.get("OCCMAE_REALDATA", str(ROOT.parent / "shared" / "realdata")))
SAMPLE_BAG = ROOT / "bags" / "sample_vlp16"


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Tests marked ``long`` (a minute or more of CPU) first, so that the workers end together instead of one
    starting a long test when the other has run out of work."""
    items.sort(key=lambda item: item.get_closest_marker("long") is None)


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


WHEELS = ROOT.parent / "shared" / "wheels" / "ros2cli"


@pytest.fixture(scope="session")
def ros2cli(tmp_path_factory) -> Path:
    """The real ``ros2`` command line (ros2cli wheels, not on PyPI) installed beside this environment, never into
    it: a folder put on PYTHONPATH. Skips where the wheels are absent (a user's clone)."""
    wheels = sorted(Path(os.environ.get("OCCMAE_ROS2CLI_WHEELS", WHEELS)).glob("*.whl"))
    if not wheels:
        pytest.skip(f"the ros2cli wheels are not at {WHEELS} (set OCCMAE_ROS2CLI_WHEELS)")
    target = tmp_path_factory.mktemp("ros2cli")
    res = subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(target),
                          *map(str, wheels), "psutil", "argcomplete"], capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr[-2000:]
    return target
