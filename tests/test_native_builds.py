"""Every build of the native kernels that can run on this machine, checked against float64 references: the one
for this processor, the AVX2 one (x86-64-v3) on any x86-64 processor, the AVX-512 one (x86-64-v4) where the
processor has AVX-512, and the aarch64 one under qemu where Debian's cross compiler and qemu-user are installed
(``.ci/run`` installs them). ``tests/native/check_kernels.cpp`` holds the references: brute-force neighbour
search, and the convolutions' sums as defined, on asymmetric grids."""
from __future__ import annotations

import os
import platform
import shutil
import subprocess
from pathlib import Path

import pytest

from occmae_core.model import native

CHECK = Path(__file__).resolve().parent / "native" / "check_kernels.cpp"
FLAGS = ["-O2", "-std=c++17", "-fopenmp", "-ffp-contract=fast"]


def _flags_of_processor() -> str:
    try:
        return next(ln for ln in open("/proc/cpuinfo") if ln.startswith(("flags", "Features")))
    except (OSError, StopIteration):
        return ""


def _run_check(tmp_path: Path, compiler: str, flags: list[str], runner: list[str] | None = None) -> str:
    exe = tmp_path / "check_kernels"
    build = subprocess.run([compiler, *FLAGS, *flags, str(CHECK), str(native.SOURCE), "-o", str(exe)],
                           capture_output=True, text=True)
    assert build.returncode == 0, f"{compiler} {' '.join(flags)} failed:\n{build.stderr[-3000:]}"
    run = subprocess.run([*(runner or []), str(exe)], capture_output=True, text=True, timeout=600)
    assert run.returncode == 0 and run.stdout.rstrip().endswith(" 0 failed"), run.stdout[-3000:] + run.stderr
    return run.stdout


def _native_compiler() -> str:
    compiler = os.environ.get("CXX") or shutil.which("g++") or shutil.which("c++")
    if compiler is None:
        pytest.skip("no C++ compiler (g++ or $CXX) on PATH")
    return compiler


def test_the_native_build_loads_wherever_a_compiler_is_there():
    """With a compiler on PATH, the build must succeed: a failure would otherwise only show as the native tests
    skipping and the node falling back to PyTorch."""
    _native_compiler()
    if os.environ.get("OCCMAE_NATIVE", "1") == "0":
        pytest.skip("native kernels turned off by OCCMAE_NATIVE=0")
    assert native.library() is not None, native.unavailable_reason()
    expected = {"x86_64": ("avx2", "avx512", "avx512-bf16", "portable"), "aarch64": ("neon",)}
    assert native.isa() in expected.get(platform.machine(), (native.isa(),))


@pytest.mark.parametrize("target, isa", [("native", None), ("x86-64-v3", "avx2"), ("x86-64-v4", "avx512")])
def test_each_x86_build_gives_the_references_answers(target, isa, tmp_path):
    compiler = _native_compiler()
    if target != "native" and platform.machine() != "x86_64":
        pytest.skip(f"-march={target} is an x86-64 target; this machine is {platform.machine()}")
    if target == "x86-64-v4" and " avx512f" not in _flags_of_processor():
        pytest.skip("the processor has no AVX-512: the x86-64-v4 build cannot run here")
    out = _run_check(tmp_path, compiler, [f"-march={target}"])
    if isa:
        assert out.startswith(f"isa {isa},"), out.splitlines()[0]


def test_the_aarch64_build_gives_the_references_answers_under_qemu(tmp_path):
    """The portable vector code as NEON: built by Debian's cross compiler, run by qemu-user (correctness only)."""
    compiler, qemu = shutil.which("aarch64-linux-gnu-g++"), shutil.which("qemu-aarch64")
    if not (compiler and qemu):
        pytest.skip("needs Debian's g++-aarch64-linux-gnu and qemu-user (apt-get install g++-aarch64-linux-gnu "
                    "qemu-user; .ci/run installs them)")
    out = _run_check(tmp_path, compiler, ["-static"], [qemu])
    assert out.startswith("isa neon,"), out.splitlines()[0]
