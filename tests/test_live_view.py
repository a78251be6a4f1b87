"""`thimble-host run --view`: the live view's web page, opened in headless Chromium, shows the
session's entities. A real session (two emulated thimble services, the MuJoCo team) runs
with --view on free loopback ports; Chromium (Debian's, `make browser`) takes a screenshot of
the web viewer connected to it, and Tesseract reads the names on it: the application, the 3-D
view of the team, the world and plots entity trees and the thimbles' names in the plots. The
page stays open in one Chromium, driven over its DevTools protocol, and is read again every
few seconds until every name is there (on a loaded machine the viewer's WebAssembly takes a
while to load). Every process is stopped by the test."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pi_thimble.net import free_port

CHROMIUM = shutil.which("chromium")
TESSERACT = shutil.which("tesseract")

pytestmark = pytest.mark.skipif(
    CHROMIUM is None or TESSERACT is None,
    reason="chromium and tesseract-ocr are needed (`make browser` installs them as root)")


class _Browser:
    """Headless Chromium holding the page open, driven over its DevTools protocol (a loopback
    WebSocket; ``websockets`` is in the lock): the viewer's WebAssembly loads and compiles once,
    and screenshots are taken in real time until the page shows what is wanted (a virtual-time
    screenshot of a fresh browser races the compile on a slow machine)."""

    def __init__(self, url: str, profile: Path) -> None:
        self.port = free_port()
        self.proc = subprocess.Popen(
            [CHROMIUM, "--headless=new", "--no-sandbox", f"--user-data-dir={profile}",
             "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
             "--window-size=1400,1000", "--hide-scrollbars", "--remote-debugging-address=127.0.0.1",
             f"--remote-debugging-port={self.port}", url],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        self._ws = None
        self._stack = contextlib.ExitStack()  # the WebSocket, closed by close()
        self._id = 0

    def _connect(self, timeout: float) -> None:
        import json
        import urllib.request

        from websockets.sync.client import connect

        deadline = time.monotonic() + timeout
        while True:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{self.port}/json/list",
                                            timeout=5) as r:
                    pages = [p for p in json.load(r) if p.get("type") == "page"]
                if pages:
                    self._ws = self._stack.enter_context(connect(
                        pages[0]["webSocketDebuggerUrl"], max_size=None, open_timeout=10))
                    return
            except OSError:
                pass
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise AssertionError("Chromium's DevTools endpoint did not come up")
            time.sleep(0.5)

    def screenshot(self, path: Path, timeout: float = 60.0) -> bool:
        """One screenshot of the page as it is now; False if Chromium did not answer."""
        import base64
        import json

        if self._ws is None:
            self._connect(timeout)
        ws = self._ws
        assert ws is not None
        self._id += 1
        ws.send(json.dumps({"id": self._id, "method": "Page.captureScreenshot",
                            "params": {"format": "png"}}))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                msg = json.loads(ws.recv(timeout=max(0.1, deadline - time.monotonic())))
            except TimeoutError:
                return False
            if msg.get("id") == self._id:
                if "result" not in msg:
                    return False
                path.write_bytes(base64.b64decode(msg["result"]["data"]))
                return True
        return False

    def close(self) -> None:
        self._stack.close()
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(5)


def _ocr(path: Path) -> str:
    """The text on the screenshot: grey, inverted (the viewer is dark) and scaled 2x first,
    which Tesseract reads far better."""
    from PIL import Image, ImageOps

    big = path.with_name("ocr.png")
    im = ImageOps.invert(Image.open(path).convert("L"))
    im.resize((im.width * 2, im.height * 2), Image.LANCZOS).save(big)
    try:  # (under `make test` this test gets only the CPU the real-time tests leave idle)
        r = subprocess.run([TESSERACT, str(big), "-"], capture_output=True, text=True,
                           timeout=120, check=False)
    except subprocess.TimeoutExpired:
        return ""  # not read this time: the caller takes another screenshot
    return r.stdout


#: what the page must show (read by OCR, lower case): the 3-D view, the plots, the timeline,
#: the entity trees and both thimbles' series (the assertions below; the reading stops when
#: all are there)
WANT = ("team, object and thimbles", "finger force", "internal force", "session", "world/",
        "plots/", "thumb", "index")


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_web_view_shows_the_session_entities(tmp_path) -> None:
    web, data = free_port(), free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "host.cli.main", "run", "--emulated-thimbles",
         "--duration", "600", "--no-record", "--view", "--view-port", str(web),
         "--view-data-port", str(data)],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        env={**os.environ, "HOME": str(tmp_path)}, start_new_session=True)
    try:
        lines: list[str] = []

        def drain(stream) -> None:  # keep the pipes empty (a full one would stall the run)
            for line in stream:
                lines.append(line)

        for stream in (proc.stdout, proc.stderr):
            threading.Thread(target=drain, args=(stream,), daemon=True).start()
        url = None
        deadline = time.monotonic() + 150
        while url is None and time.monotonic() < deadline and proc.poll() is None:
            m = next((re.search(r"live view: open (\S+)", ln) for ln in lines
                      if "live view: open" in ln), None)
            url = m.group(1) if m else None
            time.sleep(0.2)
        assert url is not None and f"127.0.0.1:{web}" in url, "".join(lines)[-2000:]
        time.sleep(5)  # the session is under way: thimbles, team and plots have data
        text = ""
        shot = tmp_path / "view.png"
        browser = _Browser(url, tmp_path / "chromium-profile")
        try:
            t_end = time.monotonic() + 360  # a busy machine compiles the viewer slowly
            while time.monotonic() < t_end:
                if browser.screenshot(shot):
                    text = _ocr(shot)
                    low = text.lower()
                    if "thimble-host" in text and all(w in low for w in WANT):
                        break  # every name the assertions below look for is on the page
                time.sleep(3)
        finally:
            browser.close()
        low = text.lower()
        assert "thimble-host" in text, text  # the recording's application
        assert "team, object and thimbles" in low, text  # the 3-D view of the team
        assert "finger force" in low and "internal force" in low, text  # the plots
        assert "session" in low, text  # its timeline: the session's time stamps arrived
        assert "world/" in low and "plots/" in low, text  # the entity trees
        # the object's own entity sits under world/ in the streams tree, which Rerun shows
        # expanded or collapsed depending on when the page was read: not required (the
        # object's pose in the view is checked in the recording's /scene,
        # tests/bridge/test_recording_foxglove.py)
        assert "thumb" in low and "index" in low, text  # both thimbles' series
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)  # a clean stop (the viewer goes with it)
            try:
                proc.communicate(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.communicate()
