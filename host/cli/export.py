"""`thimble-host export RECORDING --to rosbag2|lerobot OUT [--fps HZ] [--force] [--json]`:
a session recording as a rosbag2 bag or a LeRobot v3.0 dataset (host.export, docs/export.md).

Refused before anything is written (exit 2): a missing file, a file that is not a whole
recording (not MCAP, truncated), an unknown format, an output that exists without ``--force``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pi_thimble.errors import ConfigError

from host.export.common import check_output, open_recording

FORMATS = ("rosbag2", "lerobot")


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser("export", help="export a session recording as a rosbag2 bag or a "
                       "LeRobot dataset",
                       description="Export a session recording: --to rosbag2 (a bag of "
                       "standard ROS 2 messages, MCAP storage) or --to lerobot (a LeRobot "
                       "v3.0 dataset at a fixed rate). docs/export.md.")
    p.add_argument("recording", type=Path, metavar="RECORDING", help="an MCAP recording")
    p.add_argument("--to", required=True, choices=FORMATS, help="the output format")
    p.add_argument("out", type=Path, metavar="OUT", help="the bag or dataset folder to write")
    p.add_argument("--fps", type=float, default=50.0,
                   help="lerobot: frames per second, 1..200 (default 50)")
    p.add_argument("--force", action="store_true", help="replace OUT if it exists")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    if not (1.0 <= args.fps <= 200.0):
        raise ConfigError("--fps", args.fps, "1..200 frames per second")
    out = check_output(args.out, args.force)
    rec = open_recording(args.recording)
    if args.to == "rosbag2":
        from host.export.rosbag2 import export_rosbag2  # deferred: rosbags, this format only

        r = export_rosbag2(rec, out)
    else:
        from host.export.lerobot import export_lerobot  # deferred: pyarrow, this format only

        r = export_lerobot(rec, out, fps=args.fps)
    if args.json:
        print(json.dumps(r))
    else:
        print(f"thimble-host export: {rec.path} -> {out} ({args.to}: " + (
            f"{r['messages']} messages on {len(r['topics'])} topics" if args.to == "rosbag2"
            else f"{r['frames']} frames at {r['fps']:g} Hz") + ")")
    return 0
