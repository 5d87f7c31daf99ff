"""The viewer as a user sees it: ``bslam view RUN --web`` in headless Chromium (software WebGL), screenshot checks.

The screenshot is taken over the Chrome DevTools protocol after the viewer has really loaded (the
web viewer's wasm takes seconds of real time on a loaded machine). Checks: the server listens on
127.0.0.1 only, the page shows the blueprint (3D view on the left with the tracks drawn in their
colours, camera image with the VO's points, time series and the top view on the right), and the printed URL
is the one served.
"""

import base64
import json
import os
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")


# ----------------------------------------------------------------------------- a minimal CDP client

class _WS:
    """Just enough of RFC 6455 (client side, text frames) to talk to Chrome's DevTools."""

    def __init__(self, url: str, timeout: float = 180.0):
        assert url.startswith("ws://")
        hostport, path = url[5:].split("/", 1)
        host, port = hostport.split(":")
        self.sock = socket.create_connection((host, int(port)), timeout=timeout)
        key = base64.b64encode(os.urandom(16)).decode()
        req = (f"GET /{path} HTTP/1.1\r\nHost: {hostport}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
               f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n")
        self.sock.sendall(req.encode())
        resp = b""
        while b"\r\n\r\n" not in resp:
            resp += self.sock.recv(4096)
        assert b" 101 " in resp.split(b"\r\n", 1)[0], resp[:200]
        self.buf = resp.split(b"\r\n\r\n", 1)[1]
        self.next_id = 0

    def _recv_exact(self, n):
        while len(self.buf) < n:
            chunk = self.sock.recv(1 << 20)
            if not chunk:
                raise ConnectionError("websocket closed")
            self.buf += chunk
        out, self.buf = self.buf[:n], self.buf[n:]
        return out

    def send(self, text: str):
        data = text.encode()
        head = bytearray([0x81])
        n = len(data)
        if n < 126:
            head.append(0x80 | n)
        elif n < 65536:
            head += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", n)
        mask = os.urandom(4)
        self.sock.sendall(bytes(head) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(data)))

    def recv(self) -> str:
        parts = []
        while True:
            b0, b1 = self._recv_exact(2)
            n = b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._recv_exact(2))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._recv_exact(8))[0]
            payload = self._recv_exact(n)
            op = b0 & 0x0F
            if op in (0x1, 0x0):
                parts.append(payload)
                if b0 & 0x80:
                    return b"".join(parts).decode()
            elif op == 0x8:
                raise ConnectionError("websocket closed by peer")

    def call(self, method, **params):
        self.next_id += 1
        mid = self.next_id
        self.send(json.dumps({"id": mid, "method": method, "params": params}))
        while True:
            msg = json.loads(self.recv())
            if msg.get("id") == mid:
                if "error" in msg:
                    raise RuntimeError(msg["error"])
                return msg.get("result", {})


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _screenshot_when(url, ok, size=(1600, 1000), timeout_s=300.0):
    """Open ``url`` in headless Chromium; return the first screenshot (RGB array) for which ``ok(img)``."""
    import cv2

    port = _free_port()
    ud = tempfile.mkdtemp(prefix="bslam-chromium-")
    cmd = [CHROMIUM, "--headless", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
           "--disable-background-networking", "--disable-component-update", "--disable-sync", "--disable-quic",
           f"--user-data-dir={ud}", f"--window-size={size[0]},{size[1]}", f"--remote-debugging-port={port}",
           "--remote-allow-origins=*", url]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + timeout_s
        ws_url = None
        while time.monotonic() < deadline and ws_url is None:
            try:
                targets = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=2).read())
                pages = [t for t in targets if t.get("type") == "page"]
                if pages:
                    ws_url = pages[0]["webSocketDebuggerUrl"]
            except OSError:
                time.sleep(0.5)
        assert ws_url, "Chromium's DevTools endpoint did not come up"
        ws = _WS(ws_url)
        img = None
        while time.monotonic() < deadline:
            time.sleep(3.0)
            data = base64.b64decode(ws.call("Page.captureScreenshot", format="png")["data"])
            img = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
            if ok(img):
                return img, True
        return img, False
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        shutil.rmtree(ud, ignore_errors=True)


def _count(img, rgb, tol=30):
    d = np.abs(img.astype(int) - np.array(rgb)[None, None]).max(axis=2)
    return int((d <= tol).sum())


@pytest.fixture(scope="module")
def small_run(tmp_path_factory):
    """A run with a rendered image stream (tiny) so the blueprint has every view."""
    pytest.importorskip("mitsuba")
    from bslam.experiment.demo import demo

    out = tmp_path_factory.mktemp("webview") / "run"
    return demo(out, frames=30, monte_carlo_runs=2, width=160, height=120, spp=4, verbose=False, progress=False)


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium on PATH (Debian package 'chromium')")
def test_bslam_view_web_in_headless_chromium(small_run, tmp_path):
    from bslam.eval.plots import COLORS
    from bslam.viz.recording import CASE_PALETTE

    # the CLI, as a user runs it: prints the URL, serves on 127.0.0.1 only
    proc = subprocess.Popen([sys.executable, "-m", "bslam", "view", str(small_run.run_dir), "--web"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=True)
    try:
        url = None
        deadline = time.monotonic() + 60
        lines = []
        while time.monotonic() < deadline and url is None:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if line.startswith("open: "):
                url = line.split("open: ", 1)[1].strip()
        assert url, "".join(lines)
        assert url.startswith("http://127.0.0.1:") and "rerun%2Bhttp%3A%2F%2F127.0.0.1%3A" in url
        web_port = int(url.split(":")[2].split("/")[0])
        # bound to loopback only: the port is not reachable on another local address of this host
        other = [a for a in {ai[4][0] for ai in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET)}
                 if not a.startswith("127.")]
        for addr in other:
            with socket.socket() as s:
                s.settimeout(1.0)
                assert s.connect_ex((addr, web_port)) != 0, f"web viewer reachable on {addr}"

        # the fifth case, gnss-only, is the first one started from the first fix: it follows the camera (the
        # paper's cases start at x0 = 0, the world origin 68 m away, out of the view framed on the camera path)
        fused_real = CASE_PALETTE[4]
        gnss = COLORS["gnss"]
        w3d = 0.6  # the 3D view takes the left 3/5 of the window (column shares 3:2)

        vo_points = (0, 220, 90)  # the VO's tracked points on the camera image (they come with the images)

        def ready(img):
            left, right = img[:, : int(img.shape[1] * w3d)], img[:, int(img.shape[1] * w3d):]
            return _count(left, fused_real) > 50 and _count(left, gnss) > 20 and _count(right, vo_points, 40) > 10

        img, ok = _screenshot_when(url, ready)
        shot = Path(tmp_path) / "viewer.png"
        import cv2

        cv2.imwrite(str(shot), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        assert ok, f"tracks (3D view) or VO points (camera image) not drawn within the time limit (screenshot: {shot})"
        h, w = img.shape[:2]
        left = img[:, : int(w * w3d)]
        right = img[:, int(w * w3d):]
        # tracks in the 3D view, in their colours: fused (case palette), GNSS fixes, VO
        assert _count(left, fused_real) > 50
        assert _count(left, gnss) > 20
        assert _count(left, COLORS["vo"]) > 20
        # the right column holds the other views: the camera image with the VO's tracked points (green), time
        # series lines (per-axis error colours of the cases) and the top view (GNSS fixes in orange, no map
        # tiles needed)
        assert _count(right, gnss) > 5
        assert _count(right, vo_points, tol=40) > 10
        shades = [[int(round(v * f)) for v in fused_real] for f in (1.0, 0.7, 0.45)]
        assert sum(_count(right, c, tol=25) for c in shades) > 30
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
