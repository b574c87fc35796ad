"""The README's main job, end to end as a user runs it: `python -m host demo` must finish with exit 0.

A short form (the stems plan and the belt, not the 24-view sweep) keeps it to about half a minute; the
sweep's pipeline has its own tests (tests/host/test_turntable.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.slow
def test_demo_records_processes_and_exits_zero(tmp_path):
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, "-m", "host", "demo", "--out", str(tmp_path), "--plan", "stems", "--timeout", "240"],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert "demo finished" in done.stdout
    summaries = json.loads((tmp_path / "demo_summary.json").read_text())
    stems = [s for s in summaries if "belt" not in s]
    belt = [s for s in summaries if "belt" in s]
    assert [s["status"] for s in stems] == ["complete"]
    assert len(belt) == 1 and belt[0]["tubers"], belt
    assert belt[0]["belt"]["tuber_count"] == belt[0]["belt"]["true_count"]
