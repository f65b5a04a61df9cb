"""The report in a real browser: headless Chromium loads it with every image shown and no console error.

Talks to Chromium over the DevTools protocol on a pipe (``--remote-debugging-pipe``,
file descriptors 3 and 4, NUL-terminated JSON messages) with the standard
library only.  Skips when no chromium binary is installed (``apt-get install
chromium``; .ci/run installs it).
"""

from __future__ import annotations

import json
import os
import select
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

CHROMIUM = next((shutil.which(n) for n in ("chromium", "chromium-browser", "google-chrome", "chrome")
                 if shutil.which(n)), None)

pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install -y chromium); "
                                                         "the real-browser test of the report is skipped")


class DevTools:
    """A minimal DevTools-protocol client over --remote-debugging-pipe."""

    def __init__(self, binary: str, profile: str):
        r_in, w_in = os.pipe()    # we write commands -> chromium reads fd 3
        r_out, w_out = os.pipe()  # chromium writes fd 4 -> we read
        args = [binary, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                "--disable-background-networking", "--disable-component-update", "--disable-sync",
                "--disable-extensions", "--disable-default-apps", "--mute-audio",
                f"--user-data-dir={profile}", "--remote-debugging-pipe", "--window-size=1280,2000", "about:blank"]

        def child():
            os.dup2(r_in, 3)
            os.dup2(w_out, 4)

        self.proc = subprocess.Popen(args, preexec_fn=child, pass_fds=(3, 4), stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL, close_fds=True)
        os.close(r_in)
        os.close(w_out)
        self.w, self.r = w_in, r_out
        self.buf = b""
        self.next_id = 0
        self.events: list[dict] = []

    def _read(self, timeout: float) -> dict | None:
        end = time.monotonic() + timeout
        while b"\0" not in self.buf:
            left = end - time.monotonic()
            if left <= 0:
                return None
            ready, _, _ = select.select([self.r], [], [], left)
            if not ready:
                return None
            chunk = os.read(self.r, 1 << 20)
            if not chunk:
                raise RuntimeError("chromium closed the DevTools pipe")
            self.buf += chunk
        msg, self.buf = self.buf.split(b"\0", 1)
        return json.loads(msg)

    def send(self, method: str, params: dict | None = None, session: str | None = None, timeout: float = 30.0):
        self.next_id += 1
        mid = self.next_id
        msg = {"id": mid, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self.w, json.dumps(msg).encode() + b"\0")
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self._read(end - time.monotonic())
            if m is None:
                break
            if m.get("id") == mid:
                if "error" in m:
                    raise RuntimeError(f"{method}: {m['error']}")
                return m.get("result", {})
            self.events.append(m)
        raise TimeoutError(f"{method}: no answer in {timeout} s")

    def wait_event(self, method: str, timeout: float = 30.0) -> dict:
        for e in self.events:
            if e.get("method") == method:
                return e
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self._read(end - time.monotonic())
            if m is None:
                break
            self.events.append(m)
            if m.get("method") == method:
                return m
        raise TimeoutError(f"event {method} not seen in {timeout} s")

    def drain(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            m = self._read(end - time.monotonic())
            if m is None:
                break
            self.events.append(m)

    def close(self):
        try:
            self.send("Browser.close", timeout=5)
        except Exception:  # noqa: BLE001 - closing anyway
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        os.close(self.w)
        os.close(self.r)


def load_in_chromium(html_path: Path, screenshot: Path | None = None) -> dict:
    """Open ``html_path`` in headless Chromium; the image check, console errors and exceptions."""
    profile = tempfile.mkdtemp(prefix="microcal-chromium-")
    dt = DevTools(CHROMIUM, profile)
    try:
        tid = dt.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        sid = dt.send("Target.attachToTarget", {"targetId": tid, "flatten": True})["sessionId"]
        for dom in ("Page", "Runtime", "Log", "Network"):
            dt.send(f"{dom}.enable", session=sid)
        dt.events.clear()
        dt.send("Page.navigate", {"url": html_path.resolve().as_uri()}, session=sid)
        dt.wait_event("Page.loadEventFired", timeout=60)
        dt.drain(0.5)
        expr = ("JSON.stringify({n: document.images.length, bad: Array.from(document.images)"
                ".filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.alt),"
                " widths: Array.from(document.images).map(i => i.naturalWidth),"
                " title: document.title, h2: Array.from(document.querySelectorAll('h2')).map(h => h.textContent),"
                " text: document.body.innerText.length})")
        val = dt.send("Runtime.evaluate", {"expression": expr, "returnByValue": True}, session=sid)
        check = json.loads(val["result"]["value"])
        if screenshot is not None:
            import base64

            shot = dt.send("Page.captureScreenshot", {"format": "png"}, session=sid)
            screenshot.write_bytes(base64.b64decode(shot["data"]))
        dt.drain(0.3)
        errors = []
        requests = []
        for e in dt.events:
            m, p = e.get("method"), e.get("params", {})
            if m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                errors.append(f"console.{p['type']}: {p.get('args')}")
            elif m == "Runtime.exceptionThrown":
                errors.append(f"exception: {p.get('exceptionDetails', {}).get('text')}")
            elif m == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
                errors.append(f"log: {p['entry'].get('text')}")
            elif m == "Network.requestWillBeSent":
                requests.append(p.get("request", {}).get("url", ""))
        check["errors"] = errors
        check["requests"] = requests
        return check
    finally:
        dt.close()
        shutil.rmtree(profile, ignore_errors=True)


def _results():
    rng = np.random.default_rng(3)
    uv = rng.uniform(50, 1000, (40, 2))
    cam = {"model": "pinhole", "version": 1, "image_size": [1024, 1024],
           "K": [[4100.0, 0, 512.0], [0, 4100.0, 510.0], [0, 0, 1]],
           "distortion": {"convention": "opencv", "k": [-0.18, 0.04], "t": [0.0, 0.0]},
           "poses": [{"path": "cal_00.png", "R": np.eye(3).tolist(), "C": [0, 0, 14.5]}],
           "repro_error_px": 0.21, "std": {"cx": 0.8},
           "residuals": [{"path": "cal_00.png", "uv": uv.tolist(), "residual_px": rng.normal(0, 0.2, (40, 2)).tolist()}]}
    return {"title": "browser test", "steps": [{"name": "calibrate", "status": "ran", "time_s": 1.5}],
            "perspective": {"preset": "10mm-5.9", "image_size": [1024, 1024],
                            "precorrection": [{"path": "cal_00.png", "angle_error_deg": [4.4, 0.9, 0.2],
                                               "uv": uv.tolist(), "uv_corrected": (uv * 0.99).tolist()}],
                            "methods": [{"method": "mcco", "lens": "k1-k2", "camera": cam,
                                         "errors": {"recon_error_um": {"mean": 2.5, "rms": 3.1, "xy": 1.5, "z": 1.9},
                                                    "repro_error_px": {"mean": 0.3, "rms": 0.4}}}]},
            "telecentric": {"dof": [{"aperture": 1, "position_um": list(range(-500, 501, 100)),
                                     "esw_px": [abs(x) / 40 + 6 for x in range(-500, 501, 100)],
                                     "threshold_px": 11.6, "range_um": [-200, 200], "dof_um": 400}],
                            "measure": {"vectors": [{"true_um": [-387, -1013, -1125], "measured_um": [-386, -1014, -1124],
                                                     "e_l_um": -0.7, "e_psi_deg": None}]}}}


def test_report_loads_in_chromium_with_every_image_and_no_console_error(tmp_path):
    from microcal.report import write_report

    out = write_report(_results(), tmp_path / "report.html")
    check = load_in_chromium(out)
    assert check["title"] == "browser test"
    assert check["n"] >= 6, check  # quiver, distortion, method bars, Fig. 6, Fig. 7, ESW, Table I
    assert check["bad"] == [], f"images not shown: {check['bad']}"
    assert all(w > 100 for w in check["widths"]), check["widths"]
    assert check["errors"] == [], check["errors"]
    # self-contained: the only request is the file itself (data: URIs are not network requests)
    assert all(u.startswith(("file:", "data:")) for u in check["requests"]), check["requests"]
    assert "Telecentric micro-vision system" in check["h2"]


def test_browser_check_sees_a_broken_image(tmp_path):
    """The check can fail: a report with a broken image and a script error is caught."""
    bad = tmp_path / "bad.html"
    bad.write_text('<!DOCTYPE html><html><head><link rel="icon" href="data:,"><title>bad</title></head><body>'
                   '<img alt="broken" src="data:image/png;base64,AAAA"><script>console.error("boom")</script>'
                   "</body></html>")
    check = load_in_chromium(bad)
    assert check["bad"] == ["broken"]
    assert any("boom" in e for e in check["errors"])
