"""Repository rules: README set-up commands match .ci/run, and ruff is clean."""

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_readme_has_the_ci_test_command_verbatim():
    ci = (ROOT / ".ci" / "run").read_text()
    m = re.search(r'^TEST_CMD="(.*)"$', ci, re.M)
    assert m, "TEST_CMD not found in .ci/run"
    readme = (ROOT / "README.md").read_text()
    assert m.group(1) in readme
    assert "bslam demo" in readme


def test_ruff_clean():
    ruff = shutil.which("ruff") or str(Path(sys.executable).parent / "ruff")
    if not Path(ruff).exists():
        pytest.skip("ruff not installed (install the test extra)")
    r = subprocess.run([ruff, "check", "bslam", "tests", "benchmarks", "scripts"], cwd=ROOT,
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
