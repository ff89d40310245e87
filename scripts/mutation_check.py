#!/usr/bin/env python3
"""Mutation check: one small deliberate bug at a time in a scratch copy of the project, then the tests that
should catch it. Prints a table (caught or survived) and the catch rate.

    .venv/bin/python scripts/mutation_check.py            # every mutation
    .venv/bin/python scripts/mutation_check.py -k slerp   # those whose name contains "slerp"

Each mutation replaces one exact snippet of one file (it must occur exactly once, or the script says so). The
scratch copy is imported ahead of the editable install through PYTHONPATH, in the tests and in the processes
they start. The named tests run first on the unmutated copy: a mutation only counts as caught when those tests
pass without it and fail with it.
"""
from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutation:
    name: str
    path: str
    old: str
    new: str
    tests: tuple[str, ...]


M = Mutation
MUTATIONS = [
    # --- poses and multi-frame targets
    M("fused target: rotation not transposed", "occmae_core/train/dataset.py",
      "parts.append(f.xyz.astype(np.float64) @ m[:3, :3].T + m[:3, 3])",
      "parts.append(f.xyz.astype(np.float64) @ m[:3, :3] + m[:3, 3])", ("tests/test_poses.py",)),
    M("fused target: pose @ inv instead of inv @ pose", "occmae_core/train/dataset.py",
      "m = inv @ f.pose", "m = f.pose @ inv", ("tests/test_poses.py",)),
    M("kitti poses without Tr", "occmae_core/sources/kitti.py",
      "inv_tr @ _homogeneous(p) @ tr for p in cam", "_homogeneous(p) for p in cam", ("tests/test_poses.py",)),
    M("kitti poses: Tr and inv(Tr) swapped", "occmae_core/sources/kitti.py",
      "inv_tr @ _homogeneous(p) @ tr for p in cam", "tr @ _homogeneous(p) @ inv_tr for p in cam",
      ("tests/test_poses.py",)),
    M("slerp arguments swapped", "occmae_core/sources/poses.py",
      "pose_matrix(trans, slerp(self.rotations[a], self.rotations[b], u))",
      "pose_matrix(trans, slerp(self.rotations[b], self.rotations[a], u))", ("tests/test_poses.py",)),
    M("slerp weights swapped", "occmae_core/sources/poses.py",
      "(np.sin((1 - u) * theta) * q0 + np.sin(u * theta) * q1)", "(np.sin(u * theta) * q0 + np.sin((1 - u) * theta) * q1)",
      ("tests/test_poses.py",)),
    M("translation interpolated backwards", "occmae_core/sources/poses.py",
      "trans = (1 - u) * self.translations[a] + u * self.translations[b]",
      "trans = u * self.translations[a] + (1 - u) * self.translations[b]", ("tests/test_poses.py",)),
    M("static transform never replaced by dynamic ones", "occmae_core/sources/poses.py",
      "if edge is None or edge.static != static:", "if edge is None:", ("tests/test_poses.py",)),
    M("parent change drops history", "occmae_core/sources/poses.py",
      "        if self.parents[a] != self.parents[b]:\n            return self.parents[a],",
      "        if self.parents[a] != self.parents[b]:\n            return self.parents[b],", ("tests/test_poses.py",)),
]


def copy_tree(dst: Path) -> None:
    ignore = shutil.ignore_patterns(".venv", ".git", "out", "__pycache__", ".pytest_cache", ".hypothesis", "build",
                                    "install", "log", "*.egg-info")
    shutil.copytree(ROOT, dst, ignore=ignore)


def run_tests(copy: Path, tests: tuple[str, ...], timeout: float) -> tuple[int, float]:
    env = dict(os.environ, PYTHONPATH=str(copy), OCCMAE_REALDATA=os.environ.get(
        "OCCMAE_REALDATA", str(ROOT.parent / "shared" / "realdata")))
    t0 = time.time()
    try:
        rc = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", *tests],
                            cwd=copy, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            timeout=timeout).returncode
    except subprocess.TimeoutExpired:
        rc = -1
    return rc, time.time() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-k", default="", help="only mutations whose name contains this text")
    ap.add_argument("--timeout", type=float, default=900, help="seconds per test run (default 900)")
    args = ap.parse_args()
    chosen = [m for m in MUTATIONS if args.k in m.name]
    with tempfile.TemporaryDirectory(prefix="occmae-mutants-") as tmp:
        copy = Path(tmp) / "occmae"
        copy_tree(copy)
        baseline: dict[tuple[str, ...], int] = {}
        rows, caught = [], 0
        for m in chosen:
            target = copy / m.path
            text = target.read_text()
            n = text.count(m.old)
            if n != 1:
                rows.append((m.name, f"snippet found {n} times in {m.path}", ""))
                continue
            if m.tests not in baseline:
                baseline[m.tests], _ = run_tests(copy, m.tests, args.timeout)
            if baseline[m.tests] != 0:
                rows.append((m.name, f"tests fail without the mutation (rc {baseline[m.tests]})", ""))
                continue
            target.write_text(text.replace(m.old, m.new))
            try:
                rc, secs = run_tests(copy, m.tests, args.timeout)
            finally:
                target.write_text(text)
            ok = rc != 0
            caught += ok
            rows.append((m.name, "caught" if ok else "SURVIVED", f"{secs:.0f} s"))
            print(f"{'caught  ' if ok else 'SURVIVED'} {m.name}", flush=True)
    width = max(len(r[0]) for r in rows)
    print(f"\n| {'mutation':<{width}} | result | time |\n|{'-' * (width + 2)}|--------|------|")
    for name, result, secs in rows:
        print(f"| {name:<{width}} | {result} | {secs} |")
    print(f"\ncaught {caught} of {len(chosen)} mutations ({100 * caught / max(len(chosen), 1):.0f} %)")
    return 0 if caught == len(chosen) else 1


if __name__ == "__main__":
    sys.exit(main())
