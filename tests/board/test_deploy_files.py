"""The service unit and udev rules that deploy/install.sh installs on a board."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys

import pytest

from tests.support import REPO

DEPLOY = REPO / "deploy"


def _unit(tmp_path, **subst):
    text = (DEPLOY / "phenorig-agent.service").read_text()
    values = {"@PYTHON@": sys.executable, "@CONFIG@": str(REPO / "config/sim.toml"), "@PREFIX@": str(REPO)}
    values.update(subst)
    for key, value in values.items():
        text = text.replace(key, value)
    path = tmp_path / "phenorig-agent.service"
    path.write_text(text)
    return path, text


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_unit_passes_systemd_analyze_verify(tmp_path):
    path, text = _unit(tmp_path)
    res = subprocess.run(["systemd-analyze", "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0 and not res.stderr.strip(), res.stderr
    for needed in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "StateDirectory=phenorig"):
        assert needed in text
    assert "@" not in re.sub(r"^#.*$", "", text, flags=re.M), "a placeholder was left unsubstituted"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_verify_catches_a_broken_unit(tmp_path):
    """The check above can fail: a wrong key or a missing interpreter is reported."""
    path, text = _unit(tmp_path, **{"@PYTHON@": "/nonexistent/python"})
    path.write_text(text.replace("WatchdogSec=", "WatchdogSecs="))
    res = subprocess.run(["systemd-analyze", "verify", str(path)], capture_output=True, text=True, timeout=60)
    assert "WatchdogSecs" in res.stderr and "not executable" in res.stderr


def test_udev_rules_are_well_formed():
    """Each rule: comma-separated KEY op "value" pairs, match keys before assignments; the names the
    README documents are the ones the rules create."""
    pair = re.compile(r'^\s*([A-Z_]+(?:\{[^}]+\})?)\s*(==|!=|\+=|:=|=)\s*"([^"]*)"\s*$')
    rules = [
        ln for ln in (DEPLOY / "70-phenorig.rules").read_text().splitlines() if ln.strip() and ln[0] != "#"
    ]
    assert len(rules) >= 5
    for rule in rules:
        parts = [pair.match(p) for p in rule.split(",")]
        assert all(parts), f"malformed rule: {rule}"
        ops = [m.group(2) for m in parts]
        assert ops[0] in ("==", "!="), f"a rule must start with a match: {rule}"
    text = " ".join(rules)
    assert "phenorig/tty-$env{ID_VENDOR_ID}-$env{ID_SERIAL_SHORT}" in text
    assert "phenorig/video-$env{ID_VENDOR_ID}-$env{ID_SERIAL_SHORT}" in text


def test_install_script_is_valid_bash():
    assert subprocess.run(["bash", "-n", str(DEPLOY / "install.sh")], timeout=30).returncode == 0
