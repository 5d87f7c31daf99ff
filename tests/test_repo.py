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


def _ci_var(name: str) -> str:
    ci = (ROOT / ".ci" / "run").read_text()
    m = re.search(rf"^{name}=([\"'])(.*)\1$", ci, re.M)
    assert m, f"{name} not found in .ci/run"
    return m.group(2)


def test_readme_set_up_commands_are_the_ci_ones_and_start_the_same_way():
    readme = (ROOT / "README.md").read_text()
    apt, test = _ci_var("APT_CMD"), _ci_var("TEST_CMD")
    assert f"{apt} && {test}" in readme  # the test command, exactly as CI runs it
    demo = [ln for ln in readme.splitlines() if ln.endswith(".venv/bin/bslam demo")]
    assert len(demo) == 1
    prefix = "$(command -v sudo) apt-get update && $(command -v sudo) apt-get install -y "
    assert apt.startswith(prefix) and demo[0].startswith(prefix), demo
    assert not re.search(r"(^|&& )sudo ", readme), "a bare sudo fails in a root shell without sudo"


@pytest.mark.parametrize("with_sudo", [False, True])
def test_readme_apt_command_runs_as_root_without_sudo_and_as_a_user_with_it(tmp_path, with_sudo):
    """The README's apt part with stand-ins for apt-get and sudo on a PATH holding nothing else: root in a
    container has no sudo; a user has one."""
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    log = tmp_path / "log"
    (bin_ / "apt-get").write_text(f"#!/bin/bash\necho \"apt-get $*\" >> {log}\n")
    if with_sudo:
        (bin_ / "sudo").write_text(f"#!/bin/bash\necho \"sudo\" >> {log}\nexec \"$@\"\n")
    for f in bin_.iterdir():
        f.chmod(0o755)
    readme = (ROOT / "README.md").read_text().splitlines()
    commands = [ln for ln in readme if "apt-get install" in ln and " && python3 -m venv .venv" in ln]
    assert len(commands) == 2, commands  # the demo's and the tests'
    bash = shutil.which("bash")
    for cmd in commands:
        log.write_text("")
        apt = cmd.split(" && python3 -m venv")[0]
        r = subprocess.run([bash, "-c", apt], env={"PATH": str(bin_)}, capture_output=True, text=True)
        assert r.returncode == 0, (apt, r.stderr)
        lines = log.read_text().splitlines()
        calls = [ln for ln in lines if ln.startswith("apt-get")]
        assert calls[0] == "apt-get update" and calls[1].startswith("apt-get install -y libllvm19"), lines
        assert lines.count("sudo") == (2 if with_sudo else 0)


def test_no_tracked_symlink_and_a_venv_link_is_ignored():
    """A virtual environment or a link to one never enters the repository: no tracked path is a symbolic link
    (git mode 120000; a worktree's ``.venv -> ../main/.venv`` was once committed, and checking it out replaced
    the main checkout's environment with a link to itself), and ``.venv`` is ignored as a file too, not only as a
    folder."""
    if not (ROOT / ".git").exists() or shutil.which("git") is None:
        pytest.skip("not a git checkout")
    staged = subprocess.run(["git", "ls-files", "-s"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    links = [line.split("\t", 1)[1] for line in staged.splitlines() if line.startswith("120000 ")]
    assert links == [], f"tracked symbolic links: {links}"
    r = subprocess.run(["git", "check-ignore", "-q", "--no-index", ".venv"], cwd=ROOT)
    assert r.returncode == 0, ".gitignore must ignore a file or link named .venv (pattern '.venv', not '.venv/')"
