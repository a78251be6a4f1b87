"""`thimble-host run --view`: the live view's web page, opened in headless Chromium, shows the
session's entities. A real session (two emulated thimble services, the MuJoCo team) runs
with --view on free loopback ports; Chromium (Debian's, `make browser`) takes a screenshot of
the web viewer connected to it, and Tesseract reads the names on it: the application, the 3-D
view of the team, the world and plots entity trees and the thimbles' names in the plots. The
page is retried a few times: on a loaded machine the viewer's WebAssembly may still be
loading when Chromium takes its picture. Every process is stopped by the test."""

from __future__ import annotations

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


def _screenshot(url: str, path: Path, budget_ms: int, profile: Path) -> bool:
    """One headless Chromium screenshot. ``profile`` is kept across attempts: the viewer's
    WebAssembly bundle (tens of MB) is then fetched and compiled once, from the cache after.
    False when Chromium did not finish within its 180 s (it is killed; the caller tries again)."""
    try:
        subprocess.run(
            [CHROMIUM, "--headless=new", "--no-sandbox", f"--user-data-dir={profile}",
             "--use-angle=swiftshader",
             "--enable-unsafe-swiftshader", "--window-size=1400,1000", "--hide-scrollbars",
             f"--virtual-time-budget={budget_ms}", f"--screenshot={path}", url],
            capture_output=True, timeout=180, check=False)
    except subprocess.TimeoutExpired:
        return False
    return path.exists()


def _ocr(path: Path) -> str:
    """The text on the screenshot: grey, inverted (the viewer is dark) and scaled 2x first,
    which Tesseract reads far better."""
    from PIL import Image, ImageOps

    big = path.with_name("ocr.png")
    im = ImageOps.invert(Image.open(path).convert("L"))
    im.resize((im.width * 2, im.height * 2), Image.LANCZOS).save(big)
    r = subprocess.run([TESSERACT, str(big), "-"], capture_output=True, text=True, timeout=60,
                       check=False)
    return r.stdout


#: what the page must show (read by OCR, lower case): the 3-D view, the plots, the timeline,
#: the entity trees, the object and both thimbles' series
WANT = ("team, object and thimbles", "finger force", "internal force", "session", "world/",
        "plots/", "object/", "thumb", "index")  # all of them: the attempts stop


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_web_view_shows_the_session_entities(tmp_path) -> None:
    web, data = free_port(), free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "host.controller.cli", "run", "--emulated-thimbles",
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
        t_shots = time.monotonic() + 360  # the attempts together (a busy machine is slow)
        for attempt in range(8):
            if time.monotonic() > t_shots:
                break
            if not _screenshot(url, shot, 20000 + 10000 * attempt,
                               tmp_path / "chromium-profile"):
                continue
            text = _ocr(shot)
            low = text.lower()
            if "thimble-host" in text and all(w in low for w in WANT):
                break  # every name the assertions below look for is on the page
        low = text.lower()
        assert "thimble-host" in text, text  # the recording's application
        assert "team, object and thimbles" in low, text  # the 3-D view of the team
        assert "finger force" in low and "internal force" in low, text  # the plots
        assert "session" in low, text  # its timeline: the session's time stamps arrived
        assert "world/" in low and "plots/" in low, text  # the entity trees
        # the object's own entity sits under world/ in the streams tree, which Rerun shows
        # expanded or collapsed depending on when the page was read: looked for above (WANT),
        # not required (the object's pose in the view is checked in the recording's /scene,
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
