"""Serve an .rrd with Rerun's web viewer on 127.0.0.1 and screenshot it in headless Chromium, driven over
the DevTools protocol.  The viewer renders in software: it shows the data after about 10 s on an idle
machine, 30 s or more under load, so the page is captured every 2 s until two captures in a row show what the
caller needs (``ready``: both vehicles' colours unless said), within ``settle_s``.  Under load the software
renderer rarely gives two identical captures: waiting for that ran the scene's check into its 90 s cap."""
from __future__ import annotations

import base64
import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.parse
import urllib.request
from pathlib import Path
from typing import Callable

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic",
                  "--window-size=1000,700", "--enable-unsafe-swiftshader"]  # software rendering: a smaller page draws faster


def _wait_http(url: str, timeout: float) -> bytes:
    end = time.monotonic() + timeout
    while True:
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                return r.read()
        except OSError:
            if time.monotonic() > end:
                raise
            time.sleep(0.3)


def colour_pixels(png: bytes, rgb: tuple[int, int, int], tol: int = 40) -> int:
    """How many pixels of a PNG are within ``tol`` of a colour in each channel."""
    import io

    import numpy as np
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), int)
    return int((np.abs(img - np.asarray(rgb)).max(axis=-1) <= tol).sum())


def shows_both_vehicles(png: bytes, min_pixels: int = 500) -> bool:
    """The viewer has drawn the data: the LKV's and the LCV's colours (sim_bridge.recording.rerun_view) show."""
    from sim_bridge.recording.rerun_view import COLORS

    return all(colour_pixels(png, COLORS[role]) >= min_pixels for role in ("lkv", "lcv"))


def screenshot(rrd: Path, chromium: str, web_port: int, grpc_port: int, devtools_port: int, work: Path,
               settle_s: float = 90.0, ready: Callable[[bytes], bool] | None = None) -> Path:
    import websocket  # websocket-client

    rerun = shutil.which("rerun") or str(Path(sys.executable).parent / "rerun")
    env = dict(os.environ, RERUN_ANALYTICS="0")
    viewer = subprocess.Popen([rerun, "--serve-web", "--bind", "127.0.0.1", "--web-viewer-port", str(web_port),
                               "--port", str(grpc_port), str(rrd)], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
    browser = None
    try:
        _wait_http(f"http://127.0.0.1:{web_port}/", 60)
        browser = subprocess.Popen([chromium, *CHROMIUM_FLAGS, f"--remote-debugging-port={devtools_port}",
                                    f"--remote-allow-origins=http://127.0.0.1:{devtools_port}",  # refused without it
                                    f"--user-data-dir={work / 'chromium-profile'}", "about:blank"],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        pages = json.loads(_wait_http(f"http://127.0.0.1:{devtools_port}/json/list", 60))
        page = next(p for p in pages if p.get("type") == "page")
        ws = websocket.create_connection(page["webSocketDebuggerUrl"], timeout=60)
        ids = iter(range(1, 1000))

        def call(method: str, **params):
            i = next(ids)
            ws.send(json.dumps({"id": i, "method": method, "params": params}))
            while True:
                reply = json.loads(ws.recv())
                if reply.get("id") == i:
                    return reply.get("result", {})

        source = urllib.parse.quote(f"rerun+http://127.0.0.1:{grpc_port}/proxy", safe="")
        call("Page.enable")
        call("Page.navigate", url=f"http://127.0.0.1:{web_port}/?url={source}")
        ready = ready or shows_both_vehicles
        end, was_ready, png = time.monotonic() + settle_s, False, b""
        while time.monotonic() < end:
            time.sleep(2.0)
            png = base64.b64decode(call("Page.captureScreenshot", format="png")["data"])
            now_ready = ready(png)
            if now_ready and was_ready:
                break
            was_ready = now_ready
        ws.close()
        out = work / "rerun_web_viewer.png"
        out.write_bytes(png)
        return out
    finally:
        for p in (browser, viewer):  # each in its own session: stop the whole group (the rerun wrapper's child too)
            if p is not None:
                for sig in (signal.SIGTERM, signal.SIGKILL):
                    try:
                        os.killpg(p.pid, sig)
                        p.wait(timeout=10)
                        break
                    except (ProcessLookupError, subprocess.TimeoutExpired):
                        pass
