"""What can be checked of the agent image without a Docker engine."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib

from tests.skeleton.helpers import REPO

DOCKERFILE = (REPO / "Dockerfile").read_text().replace("\\\n", " ")  # continuation lines joined


def instructions(name: str) -> list[str]:
    return [m.group(1).strip() for m in re.finditer(rf"^{name}\s+(.+)$", DOCKERFILE, re.M)]


def test_base_image_is_python_311_slim_debian():
    (base,) = instructions("FROM")
    assert re.fullmatch(r"python:3\.11-slim-(bookworm|trixie)", base)


def test_runs_as_a_non_root_user():
    users = instructions("USER")
    assert users and users[-1] not in ("root", "0")


def test_entry_point_is_the_real_agent_cli():
    entry = json.loads(instructions("ENTRYPOINT")[0])
    cmd = json.loads(instructions("CMD")[0])
    assert entry == ["python", "-m", "agent"]
    # the same arguments must parse with the real CLI
    proc = subprocess.run(
        [sys.executable, "-m", "agent", *cmd, "--help"], capture_output=True, text=True, cwd=REPO, timeout=60
    )
    assert proc.returncode == 0 and "--config" in proc.stdout


def test_copied_files_exist():
    for line in instructions("COPY"):
        *sources, _dest = line.split()
        for src in sources:
            assert (REPO / src).exists(), f"Dockerfile copies {src}, which is not in the repo"


def test_installs_only_agent_extras():
    (install,) = [r for r in instructions("RUN") if "pip install" in r]
    assert '".[${EXTRAS}]"' in install
    (arg,) = [a for a in instructions("ARG") if a.startswith("EXTRAS=")]
    extras = arg.split("=", 1)[1].split(",")
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert "host" not in extras and "dev" not in extras
    assert set(extras) <= set(project["optional-dependencies"])


def test_config_comes_from_a_volume():
    assert "/config" in instructions("VOLUME")[0]
    assert "/config/" in instructions("CMD")[0]


def test_health_check_is_the_real_agent_cli():
    (check,) = instructions("HEALTHCHECK")
    cmd = json.loads(check.split("CMD", 1)[1])
    assert cmd[:3] == ["python", "-m", "agent"]
    proc = subprocess.run(
        [sys.executable, "-m", "agent", *cmd[3:], "--help"],
        capture_output=True,
        text=True,
        cwd=REPO,
        timeout=60,
    )
    assert proc.returncode == 0 and "--config" in proc.stdout
