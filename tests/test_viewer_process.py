"""``bslam view --web`` owns its server: stopping it (SIGTERM, as a test harness or a service manager
does) must stop Rerun's viewer binary too, which the ``rerun`` wrapper starts as a child."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest


def _procs_mentioning(needle: str) -> list[int]:
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if needle in cmd and "--serve-web" in cmd:
            out.append(int(d.name))
    return out


@pytest.mark.skipif(not Path("/proc").is_dir(), reason="needs /proc")
def test_sigterm_stops_the_whole_viewer_server(tmp_path):
    import rerun as rr

    rrd = tmp_path / "tiny_view_test.rrd"
    rec = rr.RecordingStream("bslam_test", recording_id="view-process")
    rec.save(str(rrd))
    rec.log("world/p", rr.Points3D([[0.0, 0.0, 0.0]]))
    rec.flush()
    rec.disconnect()
    proc = subprocess.Popen([sys.executable, "-m", "bslam", "view", str(rrd), "--web"], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        url = None
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            if line.startswith("open: "):
                url = line.split(" ", 1)[1].strip()
                break
        assert url and url.startswith("http://127.0.0.1:"), url
        assert _procs_mentioning(rrd.name), "no rerun server process found"
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(30)
    deadline = time.monotonic() + 15
    while _procs_mentioning(rrd.name) and time.monotonic() < deadline:
        time.sleep(0.3)
    left = _procs_mentioning(rrd.name)
    for pid in left:
        os.kill(pid, signal.SIGKILL)
    assert not left, f"rerun server processes survived: {left}"
