"""``occmae``: the offline tool. Each subcommand parses its arguments and calls one module."""
from __future__ import annotations

import argparse
import json
import logging
import sys
from typing import Sequence

from occmae_core.pointcloud2 import PointCloudLayoutError
from occmae_core.sources import BagReadError, PointFileError, SourceError

#: Errors that mean "this input is bad", reported as one line without a traceback.
INPUT_ERRORS = (BagReadError, PointFileError, SourceError, PointCloudLayoutError, FileExistsError, ValueError)


def _info(args: argparse.Namespace) -> int:
    from occmae_core import info

    reports = info.info(args.paths, args.topic)
    print(json.dumps(info.to_json(reports), indent=2) if args.json else info.format_text(reports))
    return 0


def _simulate(args: argparse.Namespace) -> int:
    from occmae_core.simulate import write_simulated_bag

    path = write_simulated_bag(args.out, args.sensor, args.frames, args.seed, args.topic)
    print(f"wrote {args.frames} {args.sensor} frames to {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from occmae_core.simulate.lidar import SENSORS

    p = argparse.ArgumentParser(prog="occmae", description="Occupancy-MAE for LiDAR recordings.")
    p.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    sub = p.add_subparsers(dest="command", required=True)

    q = sub.add_parser("info", help="topics, layouts and statistics of bags and point cloud files")
    q.add_argument("paths", nargs="+", help="bags (folders, .mcap, .db3, .bag), .bin/.pcd files, folders, globs")
    q.add_argument("--topic", help="only this PointCloud2 topic gets statistics")
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.set_defaults(func=_info)

    q = sub.add_parser("simulate", help="write a simulated street drive as a rosbag2 MCAP")
    q.add_argument("--sensor", choices=sorted(SENSORS), default="vlp16")
    q.add_argument("--frames", type=int, default=10, help="sweeps at 10 Hz")
    q.add_argument("--seed", type=int, default=0)
    q.add_argument("--topic", help="PointCloud2 topic (default: the sensor driver's)")
    q.add_argument("--out", required=True, help="bag folder to create")
    q.set_defaults(func=_simulate)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except INPUT_ERRORS as exc:
        print(f"occmae {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
