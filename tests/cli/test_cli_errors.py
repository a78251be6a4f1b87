"""Every subcommand of both tools, given bad input: no traceback, the documented exit code
(docs/cli.md: 2 usage/configuration, 1 failure at run time), a message naming the argument,
the value and what is allowed or what to do; and nothing on disk changed by a refusal.

Each case is a real process: a fork server (tests/cli/forkserver.py) imports the tools once
and forks one child per invocation, so the ~80 invocations take seconds, not minutes. The
children run in a scratch folder that is also their HOME; network cases use loopback ports
that nothing listens on (free a moment before), and multicast scouting stays off.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from pi_thimble.net import free_port as _free_port

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[1]


class ForkServer:
    def __init__(self, scratch: Path) -> None:
        self.scratch = scratch
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(
            [str(REPO), str(REPO / "firmware"), os.environ.get("PYTHONPATH", "")])}
        self.proc = subprocess.Popen([sys.executable, str(HERE / "forkserver.py")],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.PIPE, text=True, env=env, cwd=scratch)

    def __call__(self, tool: str, *argv: str, timeout: float = 60.0) -> dict:
        env = {"HOME": str(self.scratch), "THIMBLE_KEYS_DIR": str(self.scratch / "keys"),
               "COLUMNS": "200"}
        req = {"tool": tool, "argv": list(argv), "cwd": str(self.scratch), "env": env,
               "timeout": timeout}
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"fork server died: {self.proc.stderr.read()}")  # type: ignore
        return json.loads(line)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()  # type: ignore[union-attr]
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


@pytest.fixture(scope="module")
def scratch(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("cli")
    (d / "notes.txt").write_text("not a recording\n")
    (d / "afolder").mkdir()
    (d / "serial.toml").write_text(
        '[[links]]\ntype = "serial"\nurl = "serial:///dev/ttyNOPE0"\n\n'
        '[hardware]\nbackend = "emulated"\n')
    return d


@pytest.fixture(scope="module")
def cli(scratch):
    fs = ForkServer(scratch)
    try:
        yield fs
    finally:
        fs.close()


@pytest.fixture(scope="module")
def recording(cli, scratch) -> Path:
    """A short real session recording (and, from it, a truncated copy)."""
    rec = scratch / "rec" / "s.mcap"
    r = cli("thimble-host", "run", "--thimbles", "none", "--duration", "1.5", "--no-realtime",
            "--no-progress", "--record", str(rec), timeout=120)
    assert r["rc"] == 0, r["stderr"]
    data = rec.read_bytes()
    (scratch / "rec" / "cut.mcap").write_bytes(data[: len(data) * 2 // 3])
    return rec


def snapshot(root: Path) -> dict[str, tuple[int, int]]:
    out = {}
    for p in root.rglob("*"):
        st = p.lstat()
        out[str(p.relative_to(root))] = (st.st_size, st.st_mtime_ns)
    return out


# (tool, argv, exit code, substrings every one of which the stderr must contain)
# {port} is a loopback port nothing listens on; {rec}/{cut} a recording and a truncated one
CASES: list[tuple[str, list[str], int, list[str]]] = [
    # --- thimble-host: the dispatcher
    ("thimble-host", ["nope"], 2, ["invalid choice", "nope"]),
    ("thimble-host", ["run", "-v", "--robots", "1"], 2, ["--robots 1", "2..8"]),
    # --- experiment
    ("thimble-host", ["experiment", "i", "--duration", "0"], 2, ["--duration 0.0", "> 0"]),
    ("thimble-host", ["experiment", "i", "--duration", "-5"], 2, ["--duration -5.0", "> 0"]),
    ("thimble-host", ["experiment", "iv", "--viewer"], 2, ["--viewer", "i, ii, iii"]),
    ("thimble-host", ["experiment", "ii", "--robots", "9"], 2, ["--robots 9", "2..8"]),
    ("thimble-host", ["experiment", "i", "--out", "notes.txt"], 2,
     ["--out 'notes.txt'", "a folder"]),
    ("thimble-host", ["experiment", "i", "--out", "/proc/nope"], 2,
     ["--out '/proc/nope'", "can write"]),
    ("thimble-host", ["experiment", "v"], 2, ["invalid choice", "'v'"]),
    ("thimble-host", ["experiment", "i", "--robots", "x"], 2, ["--robots", "invalid int", "x"]),
    ("thimble-host", ["experiment", "iv", "--hold", "-1"], 2, ["--hold -1.0", "0..3600 s"]),
    ("thimble-host", ["experiment", "i", "--hold", "5"], 2, ["--hold 5.0", "experiment iv"]),
    # --- run
    ("thimble-host", ["run", "--operator", "replay:/nope.mcap"], 2,
     ["--operator 'replay:/nope.mcap'", "exists"]),
    ("thimble-host", ["run", "--operator", "replay:notes.txt"], 2,
     ["--operator 'replay:notes.txt'", "not MCAP"]),
    ("thimble-host", ["run", "--operator", "replay:afolder"], 2,
     ["--operator 'replay:afolder'", "folder"]),
    ("thimble-host", ["run", "--operator", "foo"], 2,
     ["--operator 'foo'", "scripted", "qualisys:HOST"]),
    ("thimble-host", ["run", "--operator", "qualisys:h:0"], 2,
     ["--operator 'qualisys:h:0'", "1..65535"]),
    ("thimble-host", ["run", "--robots", "9"], 2, ["--robots 9", "2..8"]),
    ("thimble-host", ["run", "--duration", "0"], 2, ["--duration 0.0", "> 0"]),
    ("thimble-host", ["run", "--wait", "-1"], 2, ["--wait -1.0", "> 0"]),
    ("thimble-host", ["run", "--operator", "keyboard", "--hold", "5"], 2,
     ["--hold 5.0", "--operator scripted"]),
    ("thimble-host", ["run", "--phases", "carry=0"], 2,
     ["--phases 'carry=0'", "approach, close, lift, carry, place, open", "(0, 60] s"]),
    ("thimble-host", ["run", "--phases", "grip=2"], 2, ["--phases 'grip=2'", "NAME=S"]),
    ("thimble-host", ["run", "--phases", "lift=1,lift=2"], 2, ["--phases 'lift=1,lift=2'"]),
    ("thimble-host", ["run", "--phases", "lift=x"], 2, ["--phases 'lift=x'", "NAME=S"]),
    ("thimble-host", ["run", "--operator", "keyboard", "--phases", "lift=1"], 2,
     ["--phases 'lift=1'", "--operator scripted"]),
    ("thimble-host", ["run", "--thimbles", "thumb=x"], 2, ["--thimbles 'thumb=x'", "NAME=ID"]),
    ("thimble-host", ["run", "--record", "/proc/nope/r.mcap"], 2,
     ["--record '/proc/nope/r.mcap'", "can write"]),
    ("thimble-host", ["run", "--record", "afolder"], 2, ["--record 'afolder'", "file path"]),
    ("thimble-host", ["run", "--connect", "foo"], 2, ["--connect 'foo'", "<protocol>/"]),
    ("thimble-host", ["run", "--connect", "tcp/10.0.0.1:7447", "--thimbles", "none"], 2,
     ["--connect 'tcp/10.0.0.1:7447'", "--insecure", "--tls-dir"]),
    ("thimble-host", ["run", "--mode", "bogus"], 2, ["--mode", "invalid choice", "bogus"]),
    ("thimble-host", ["run", "--mode", "client", "--connect", "tcp/127.0.0.1:{port}",
                      "--thimbles", "none", "--operator", "zenoh", "--no-record"], 1,
     ["cannot open the Zenoh session", "tcp/127.0.0.1:{port}", "router"]),
    ("thimble-host", ["run", "--connect", "tcp/127.0.0.1:{port}", "--wait", "0.5",
                      "--no-record"], 1,
     ["no state from thimble", "tcp/127.0.0.1:{port}", "pi-thimble run", "--emulated-thimbles"]),
    ("thimble-host", ["run", "--operator", "qualisys:127.0.0.1:{port}", "--thimbles", "none",
                      "--duration", "0.5", "--no-realtime", "--no-record", "--no-progress"], 1,
     ["qualisys:127.0.0.1:{port}", "never delivered a sample"]),
    # --- demo
    ("thimble-host", ["demo", "--out", "notes.txt"], 2, ["--out 'notes.txt'", "a folder"]),
    ("thimble-host", ["demo", "--out", "/proc/nope"], 2, ["--out '/proc/nope'", "can write"]),
    ("thimble-host", ["demo", "--robots", "1"], 2, ["--robots 1", "2..8"]),
    ("thimble-host", ["demo", "--hold", "nan"], 2, ["--hold nan", "0..3600 s"]),
    # --- devices
    ("thimble-host", ["devices", "--seconds", "0"], 2, ["--seconds 0.0", "> 0"]),
    ("thimble-host", ["devices", "--mode", "client", "--connect", "tcp/127.0.0.1:{port}"], 1,
     ["cannot open the Zenoh session", "tcp/127.0.0.1:{port}", "router"]),
    ("thimble-host", ["devices", "--listen", "nope"], 2, ["--listen 'nope'", "<protocol>/"]),
    ("thimble-host", ["devices", "--tls-ca", "x.pem"], 2, ["--tls-cert", "--tls-dir"]),
    # --- bridge
    ("thimble-host", ["bridge", "serial://"], 2, ["URL 'serial://'", "no port"]),
    ("thimble-host", ["bridge", "can://socketcan/bogus0"], 2,
     ["URL 'can://socketcan/bogus0'", "bogus0 does not exist", "can://virtual/"]),
    ("thimble-host", ["bridge", "serial:///dev/ttyNOPE0"], 2,
     ["URL 'serial:///dev/ttyNOPE0'", "does not exist"]),
    ("thimble-host", ["bridge", "foo://x"], 2, ["URL 'foo://x'", "serial://<port>"]),
    ("thimble-host", ["bridge", "loop://", "--device-id", "70000"], 2,
     ["--device-id 70000", "0..65535"]),
    ("thimble-host", ["bridge", "can://virtual/t", "--baud", "9600"], 2,
     ["--baud 9600", "serial"]),
    ("thimble-host", ["bridge", "loop://", "--silence", "0"], 2, ["--silence 0.0", "> 0"]),
    # --- router
    ("thimble-host", ["router", "--listen", "foo"], 2, ["--listen 'foo'", "<protocol>/"]),
    ("thimble-host", ["router", "--mode", "peer"], 2, ["--mode 'peer'", "router"]),
    ("thimble-host", ["router", "--status-every", "-1"], 2, ["--status-every -1.0", ">= 0"]),
    # --- replay
    ("thimble-host", ["replay", "/nope.mcap"], 2, ["RECORDING '/nope.mcap'", "exists"]),
    ("thimble-host", ["replay", "afolder"], 2, ["RECORDING 'afolder'", "folder"]),
    ("thimble-host", ["replay", "notes.txt"], 2, ["RECORDING 'notes.txt'", "not MCAP"]),
    ("thimble-host", ["replay", "{rec}", "--out", "/proc/nope"], 2,
     ["--out '/proc/nope'", "can write"]),
    ("thimble-host", ["replay", "{rec}", "--out", "notes.txt"], 2, ["--out", "a folder"]),
    ("thimble-host", ["replay", "{cut}", "--out", "cut-replay"], 1,
     ["incomplete", "cover only", "--partial"]),
    # --- bench
    ("thimble-host", ["bench"], 2, ["TARGET", "required"]),
    ("thimble-host", ["bench", "control", "--robots", "1"], 2, ["--robots '1'", ">= 2"]),
    ("thimble-host", ["bench", "control", "--robots", "x"], 2, ["--robots 'x'", "integers"]),
    ("thimble-host", ["bench", "control", "--steps", "1"], 2, ["--steps 1", ">= 10"]),
    ("thimble-host", ["bench", "control", "--ticks", "-1"], 2, ["--ticks -1", ">= 0"]),
    ("thimble-host", ["bench", "latency", "--seconds", "0"], 2, ["--seconds 0.0", "> 0"]),
    ("thimble-host", ["bench", "latency", "--rate", "0"], 2, ["--rate 0.0", "1..500"]),
    ("thimble-host", ["bench", "latency", "--realtime-priority", "99"], 2,
     ["--realtime-priority 99", "0..90"]),
    ("thimble-host", ["bench", "latency", "--repeat", "0"], 2, ["--repeat 0", ">= 1"]),
    ("thimble-host", ["bench", "latency", "--tls-dir", "/nope"], 2,
     ["--connect", "plain loopback"]),
    ("thimble-host", ["bench", "latency", "--connect", "tcp/127.0.0.1:1", "--connect",
                      "tcp/127.0.0.1:2"], 2, ["--connect", "one endpoint"]),
    ("thimble-host", ["bench", "latency", "--config", "/nope.toml"], 2,
     ["--config '/nope.toml'", "exists"]),
    # --- deploy (refused before any SSH)
    ("thimble-host", ["deploy", "pi@h", "--port", "0"], 2, ["--port 0", "1..65535"]),
    ("thimble-host", ["deploy", "pi@h", "--alive-timeout", "0"], 2,
     ["--alive-timeout 0.0", "> 0"]),
    ("thimble-host", ["deploy", "pi@h", "--target-dir", "rel"], 2,
     ["--target-dir 'rel'", "absolute"]),
    ("thimble-host", ["deploy", "pi@h", "--config", "/nope.toml"], 2,
     ["--config '/nope.toml'", "readable TOML"]),
    ("thimble-host", ["deploy", "pi@h", "--init", "rc"], 2, ["--init", "invalid choice", "rc"]),
    # --- keys
    ("thimble-host", ["keys"], 2, ["ACTION"]),
    ("thimble-host", ["keys", "issue", "--dir", "k"], 2, ["DEVICE", "--host"]),
    ("thimble-host", ["keys", "issue", "bad name!", "--dir", "k"], 2,
     ["'bad name!'", "characters"]),
    ("thimble-host", ["keys", "init", "--dir", "k", "--host-san", "not a name!"], 2,
     ["--host-san 'not a name!'", "IP address or a DNS name"]),
    # --- pi-thimble
    ("pi-thimble", ["nope"], 2, ["invalid choice", "nope"]),
    ("pi-thimble", ["check", "-v", "--config", "/nope.toml"], 2,
     ["--config '/nope.toml'", "readable TOML"]),
    ("pi-thimble", ["check", "--config", "serial.toml"], 1,
     ["/dev/ttyNOPE0 does not exist"]),
    ("pi-thimble", ["check", "--hardware", "x"], 2, ["--hardware", "invalid choice", "x"]),
    ("pi-thimble", ["run", "--config", "/nope.toml"], 2, ["--config '/nope.toml'"]),
    ("pi-thimble", ["run", "--hardware", "emulated", "--connect", "foo"], 2,
     ["--connect 'foo'", "<protocol>/"]),
    ("pi-thimble", ["calibrate", "--hardware", "emulated", "--non-interactive", "--output",
                    "/proc/nope/c.json"], 2, ["--output '/proc/nope/c.json'", "can write"]),
    ("pi-thimble", ["calibrate", "--hardware", "emulated", "--non-interactive", "--output",
                    "afolder"], 2, ["--output 'afolder'", "file path"]),
    ("pi-thimble", ["calibrate", "--weights", "0,1"], 2, ["--weights '0,1'", "positive"]),
    ("pi-thimble", ["calibrate", "--weights", "a,b"], 2, ["--weights 'a,b'", "numbers"]),
    ("pi-thimble", ["calibrate", "--samples", "1"], 2, ["--samples 1", ">= 5"]),
    ("pi-thimble", ["calibrate", "--hardware", "pi", "--non-interactive"], 2,
     ["--non-interactive", "emulated"]),
    ("pi-thimble", ["calibrate", "--unit", "lb"], 2, ["--unit", "invalid choice", "lb"]),
    ("pi-thimble", ["info", "--timeout", "0"], 2, ["--timeout 0.0", "> 0"]),
    ("pi-thimble", ["info", "--remote", "--connect", "tcp/127.0.0.1:{port}", "--timeout",
                    "0.5"], 1, ["no answer from device 1", "tcp/127.0.0.1:{port}"]),
    ("pi-thimble", ["bench", "--seconds", "0"], 2, ["--seconds 0.0", "> 0"]),
    ("pi-thimble", ["bench", "--rate", "0"], 2, ["--rate 0.0", "1..1000"]),
    ("pi-thimble", ["bench", "--realtime-priority", "99"], 2,
     ["--realtime-priority 99", "0..90"]),
    ("pi-thimble", ["bench", "--config", "/nope.toml"], 2, ["--config '/nope.toml'"]),
]


def _ids() -> list[str]:
    return [f"{t}-{' '.join(a)}"[:70] for t, a, _, _ in CASES]


@pytest.mark.parametrize("tool,argv,code,needles", CASES, ids=_ids())
def test_bad_input(cli, scratch, recording, tool, argv, code, needles) -> None:
    port = str(_free_port())
    sub = {"{port}": port, "{rec}": str(recording),
           "{cut}": str(recording.with_name("cut.mcap"))}

    def fill(x: str) -> str:
        for k, v in sub.items():
            x = x.replace(k, v)
        return x

    argv = [fill(a) for a in argv]
    before = snapshot(scratch)
    r = cli(tool, *argv)
    err = r["stderr"]
    assert not r["timed_out"], f"{tool} {argv} did not finish: {err}"
    assert "Traceback" not in err + r["stdout"], err
    assert r["rc"] == code, f"{tool} {argv}: exit {r['rc']}, expected {code}\n{err}"
    for n in needles:
        assert fill(n) in err, f"{tool} {argv}: {fill(n)!r} not in stderr:\n{err}"
    if code == 2:  # refused: nothing on disk changed
        assert snapshot(scratch) == before, f"{tool} {argv} changed the scratch folder"


def test_partial_replay_and_the_good_paths(cli, scratch, recording) -> None:
    """The same tools say 0 when they did what they said: --version, replay (also of the
    incomplete file with --partial, marked incomplete), and `run` wrote its figures."""
    for tool in ("thimble-host", "pi-thimble"):
        r = cli(tool, "--version")
        assert r["rc"] == 0 and r["stdout"].startswith(tool), r
    figs = [recording.with_name("s_velocity.png"), recording.with_name("s_force.png"),
            recording.with_suffix(".json")]
    assert all(p.stat().st_size > 0 for p in figs)
    r = cli("thimble-host", "replay", str(recording), "--json", "--out", "ok-replay")
    assert r["rc"] == 0, r["stderr"]
    assert json.loads(r["stdout"])["complete"] is True
    r = cli("thimble-host", "replay", str(recording.with_name("cut.mcap")), "--partial",
            "--json", "--out", "cut-partial")
    assert r["rc"] == 0, r["stderr"]
    m = json.loads(r["stdout"])
    assert m["complete"] is False and m["recorded_span_s"][1] < 1.5
    assert "incomplete" in r["stderr"]
