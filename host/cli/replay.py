"""`thimble-host replay RECORDING.mcap [--out DIR] [--json]`: a recording back into figures.

Reads a session recording (docs/session.md) and writes the same figures (velocity desired vs
actual with the error, like Fig. 9; internal force vs the FSR finger force, like Fig. 10) and
the same metrics JSON as the live run (host.experiments.session_report), which computes them
from the recording in both cases — against the emulated fingers' ground truth too, from the
truth files the recording's metadata names (when they are still there).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pi_thimble.errors import ConfigError

from host.cli.common import input_file, output_dir
from host.experiments import felt_truth, session_report
from host.experiments.outcome import clean
from host.recording.recorder import MCAP_MAGIC, is_complete, read_recording


def register(sub: argparse._SubParsersAction) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "replay", help="play a session recording back into figures",
        description="Play a session recording (MCAP) back into the figures and metrics of "
        "the live run.")
    p.add_argument("recording", type=Path, help="the .mcap file of a session")
    p.add_argument("--out", type=Path, default=None,
                   help="output folder (default: <recording>-replay/ next to it)")
    p.add_argument("--json", action="store_true", help="print the metrics as one JSON object")
    p.add_argument("--partial", action="store_true",
                   help="accept an incomplete recording (a session that died before closing "
                   "it): the figures cover what is there and the command exits 0 (without "
                   "--partial: the same figures, a warning, exit 1)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:

    path: Path = input_file("RECORDING", args.recording, "an .mcap recording")
    with open(path, "rb") as f:
        if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
            raise ConfigError("RECORDING", str(path), "an MCAP recording of thimble-host run/"
                              "demo/experiment iv (this file is not MCAP)")
    out = output_dir("--out", args.out or path.with_name(path.stem + "-replay"))
    complete, why = is_complete(path)
    rec = read_recording(path)
    missing = [c for c in ("/subtask/state", "/session/info") if c not in rec]
    if missing:
        raise ConfigError("RECORDING", str(path), "a session recording of thimble-host run/"
                          f"demo/experiment iv (this one has no {', '.join(missing)} channel)")
    m = session_report.report(rec, out, path.stem, title=f"Replay of {path.name}"
                              + ("" if complete else " (INCOMPLETE)"),
                              truth=felt_truth.recorded_truth_files(path))
    m["recording"] = str(path)
    m["complete"] = complete
    t_all = [t for msgs in rec.values() for t, _ in msgs]
    m["recorded_span_s"] = [round(min(t_all), 3), round(max(t_all), 3)] if t_all else None
    if not complete:
        m["incomplete_reason"] = why
    m["channels"] = {c: len(v) for c, v in sorted(rec.items())}
    figures = clean(m)
    (out / f"{path.stem}.json").write_text(json.dumps(figures, indent=2) + "\n")
    if args.json:
        print(json.dumps(figures))
    else:
        for k, v in figures.items():
            if isinstance(v, dict):
                continue
            print(f"  {k:<34} {v}")
        print(f"figures and metrics in {out}/")
    if not complete:
        span = m["recorded_span_s"]
        print(f"thimble-host replay: {'warning' if args.partial else 'FAILED'}: {path} is "
              f"incomplete ({why}); the figures and metrics cover only t = {span[0]:g} .. "
              f"{span[1]:g} s of the session{'' if args.partial else ' (--partial accepts it)'}",
              file=sys.stderr)
        return 0 if args.partial else 1
    return 0
