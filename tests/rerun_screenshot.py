"""Serve an .rrd with Rerun's web viewer on 127.0.0.1 and screenshot it in headless Chromium, driven over
the DevTools protocol (the viewer renders in software and needs about 30 s before it shows the data)."""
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

CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                  "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic",
                  "--window-size=1400,900", "--enable-unsafe-swiftshader"]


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


def screenshot(rrd: Path, chromium: str, web_port: int, grpc_port: int, devtools_port: int, work: Path,
               settle_s: float = 35.0) -> Path:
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
        time.sleep(settle_s)
        data = call("Page.captureScreenshot", format="png")["data"]
        ws.close()
        out = work / "rerun_web_viewer.png"
        out.write_bytes(base64.b64decode(data))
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
