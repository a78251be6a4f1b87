"""A fork server for CLI tests: imports both tools (and their heavy dependencies) once, then
runs each request in a forked child process, a real process with its own exit status, stdout
and stderr, current directory and environment.

Protocol (one JSON object per line): request ``{"tool": "thimble-host" | "pi-thimble",
"argv": [...], "cwd": DIR, "env": {...}, "timeout": S}`` on stdin; answer ``{"rc": N,
"stdout": "...", "stderr": "...", "timed_out": bool}`` on stdout. EOF on stdin ends it.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import tempfile
import time

# imported before any fork, so that each child starts in milliseconds (nothing here opens a
# Zenoh session, a thread or a file that a child could inherit in a bad state)
import matplotlib  # noqa: F401
import mujoco  # noqa: F401
import numpy  # noqa: F401
import zenoh  # noqa: F401
from pi_thimble.cli import main as pi_cli

from host.cli import main as host_cli

MAINS = {"thimble-host": host_cli.main, "pi-thimble": pi_cli.main}


def child(req: dict, out_path: str, err_path: str) -> None:
    try:
        os.setsid()
        for fd, path in ((1, out_path), (2, err_path)):
            f = os.open(path, os.O_WRONLY | os.O_TRUNC)
            os.dup2(f, fd)
            os.close(f)
        devnull = os.open(os.devnull, os.O_RDONLY)
        os.dup2(devnull, 0)
        sys.stdin = open(0, closefd=False)  # noqa: SIM115
        sys.stdout = open(1, "w", closefd=False)  # noqa: SIM115
        sys.stderr = open(2, "w", closefd=False)  # noqa: SIM115
        os.chdir(req["cwd"])
        os.environ.update(req.get("env", {}))
        sys.argv = [req["tool"], *req["argv"]]
        try:
            rc = MAINS[req["tool"]](list(req["argv"]))
        except SystemExit as exc:  # argparse
            rc = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(int(rc or 0))
    except BaseException:  # noqa: BLE001 - report it as the child's own traceback
        import traceback

        traceback.print_exc()
        sys.stderr.flush()
        os._exit(99)


def serve() -> None:
    for line in sys.stdin:
        if not line.strip():
            continue
        req = json.loads(line)
        with tempfile.TemporaryDirectory(prefix="cli-") as d:
            out_path, err_path = os.path.join(d, "out"), os.path.join(d, "err")
            open(out_path, "w").close()
            open(err_path, "w").close()
            pid = os.fork()
            if pid == 0:
                child(req, out_path, err_path)
            deadline = time.monotonic() + float(req.get("timeout", 60))
            timed_out = False
            while True:
                done, status = os.waitpid(pid, os.WNOHANG)
                if done:
                    break
                if time.monotonic() > deadline:
                    timed_out = True
                    os.killpg(pid, signal.SIGKILL)
                    _, status = os.waitpid(pid, 0)
                    break
                time.sleep(0.01)
            rc = os.waitstatus_to_exitcode(status)
            with open(out_path) as fo, open(err_path) as fe:
                ans = {"rc": rc, "stdout": fo.read(), "stderr": fe.read(),
                       "timed_out": timed_out}
        sys.stdout.write(json.dumps(ans) + "\n")
        sys.stdout.flush()


if __name__ == "__main__":
    serve()
