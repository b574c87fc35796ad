"""Broken rig files and bad command lines: every one ends in ``config error: FILE: key: why`` lines
(or argparse's usage line) and exit 2, never a traceback, and never an echo of a huge value.

Most cases run ``agent.__main__.main`` in-process (fast); a few run the real ``python -m agent`` to
prove the process itself exits 2 with no traceback."""

from __future__ import annotations

import re
import subprocess
import sys

import pytest

from agent.__main__ import main
from tests.support import REPO

GOOD = """
[rig]
id = "doors"

[zenoh]
listen = ["tcp/127.0.0.1:7447"]

[storage]
spool_dir = "{tmp}/spool"
journal_dir = "{tmp}/journal"

[devices.tt]
driver = "sim.turntable"

[devices.cam]
driver = "sim.camera"
stage = "tt"
width = 64
height = 48

[devices.gantry]
driver = "sim.gantry"
travel_mm = [500.0, 500.0, 200.0]

[plans.sweep]
kind = "turntable_sweep"
turntable = "tt"
views = 24
cameras = ["cam"]

[plans.raster]
kind = "gantry_raster"
gantry = "gantry"
cameras = ["cam"]
counts = [2, 2]

[plans.nightly]
kind = "schedule"
plan = "sweep"
every_min = 60
"""


def _edit(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new, 1)


# (name, how to break the good file, words the error must contain)
BROKEN: list[tuple[str, object, str]] = [
    ("empty file", lambda t: "", "rig"),
    ("truncated", lambda t: t[: len(t) // 3] + "[plans.x", "not valid TOML"),
    ("not toml", lambda t: "this is = = not toml", "not valid TOML"),
    ("0xff byte", b'[rig]\nid = "a\xff"\n', "not UTF-8"),
    ("random bytes", bytes(range(256)) * 4, "not UTF-8"),
    ("nul bytes", b"\x00\x00\x00", "not valid TOML"),
    ("deep inline arrays", lambda t: t + "x = " + "[" * 5000 + "]" * 5000 + "\n", "TOML"),
    ("no rig", lambda t: _edit(t, '[rig]\nid = "doors"', ""), "rig"),
    ("rig id bad", lambda t: _edit(t, 'id = "doors"', 'id = "Has Spaces"'), "rig.id"),
    ("rig id huge", lambda t: _edit(t, 'id = "doors"', f'id = "{"x" * 2_000_000}"'), "rig.id"),
    ("rig id number", lambda t: _edit(t, 'id = "doors"', "id = 5"), "rig.id"),
    ("unknown section", lambda t: t + "\n[bogus]\nx = 1\n", "bogus"),
    ("no devices", lambda t: t[: t.index("[devices.tt]")], "devices"),
    ("devices not a table", lambda t: _edit(t, "[devices.tt]", "devices = 3\n[other]"), "devices"),
    ("unknown driver", lambda t: _edit(t, 'driver = "sim.turntable"', 'driver = "warp.drive"'), "driver"),
    ("driver not a string", lambda t: _edit(t, 'driver = "sim.turntable"', "driver = 7"), "driver"),
    ("spool_max_mb inf", lambda t: _edit(t, "[storage]", "[storage]\nspool_max_mb = inf"), "spool_max_mb"),
    ("spool_max_mb nan", lambda t: _edit(t, "[storage]", "[storage]\nspool_max_mb = nan"), "spool_max_mb"),
    ("spool_max_mb string", lambda t: _edit(t, "[storage]", '[storage]\nspool_max_mb = "9"'), "spool_max_mb"),
    ("spool_max_mb bool", lambda t: _edit(t, "[storage]", "[storage]\nspool_max_mb = true"), "spool_max_mb"),
    (
        "spool_dir uncreatable",
        lambda t: re.sub(r'spool_dir = ".*"', 'spool_dir = "/proc/1/nope"', t),
        "spool_dir",
    ),
    (
        "journal_dir under a file",
        lambda t: _edit(t, '/journal"', '/afile/journal"'),
        "journal_dir",
    ),
    ("zenoh port 70000", lambda t: _edit(t, "127.0.0.1:7447", "127.0.0.1:70000"), "zenoh.listen[0]"),
    ("zenoh endpoint no proto", lambda t: _edit(t, "tcp/127.0.0.1:7447", "127.0.0.1"), "zenoh.listen[0]"),
    ("web port 70000", lambda t: t + "\n[web]\nport = 70000\n", "web.port"),
    ("web port float", lambda t: t + "\n[web]\nport = 80.5\n", "web.port"),
    ("tls_cert without key", lambda t: t + '\n[web]\ntls_cert = "/tmp/c.pem"\n', "web.tls_key"),
    ("tls_key without cert", lambda t: t + '\n[web]\ntls_key = "/tmp/k.pem"\n', "web.tls_cert"),
    (
        "tls files unreadable",
        lambda t: t + '\n[web]\nenabled = true\ntls_cert = "/nope/c"\ntls_key = "/nope/k"\n',
        "web.tls_cert",
    ),
    (
        "schedule names missing plan",
        lambda t: _edit(t, 'plan = "sweep"', 'plan = "ghost"'),
        "plans.nightly.plan",
    ),
    (
        "schedule params bad",
        lambda t: _edit(t, "every_min = 60", "every_min = 60\nparams = {views = -3}"),
        "plans.nightly.params",
    ),
    (
        "unknown sim scene",
        lambda t: _edit(t, 'stage = "tt"', 'stage = "tt"\nscene = "moonbase"'),
        "devices.cam.scene",
    ),
    (
        "sim scene not a string",
        lambda t: _edit(t, 'stage = "tt"', 'stage = "tt"\nscene = 4'),
        "devices.cam.scene",
    ),
    (
        "exposure bool",
        lambda t: _edit(t, 'stage = "tt"', 'stage = "tt"\nexposure_us = true'),
        "devices.cam.exposure_us",
    ),
    (
        "white balance string",
        lambda t: _edit(t, 'stage = "tt"', 'stage = "tt"\nwhite_balance_k = "1e3"'),
        "white_balance_k",
    ),
    (
        "white balance out of camera range",
        lambda t: _edit(t, 'stage = "tt"', 'stage = "tt"\nwhite_balance_k = 1500'),
        "white_balance_k",
    ),
    ("width float", lambda t: _edit(t, "width = 64", "width = 64.5"), "devices.cam.width"),
    (
        "speed subnormal",
        lambda t: _edit(t, 'driver = "sim.turntable"', 'driver = "sim.turntable"\nspeed_dps = 1e-320'),
        "speed_dps",
    ),
    ("gantry travel nan", lambda t: _edit(t, "[500.0, 500.0, 200.0]", "[500.0, nan, 200.0]"), "travel_mm[1]"),
    (
        "gantry travel negative",
        lambda t: _edit(t, "[500.0, 500.0, 200.0]", "[500.0, -1.0, 200.0]"),
        "travel_mm",
    ),
    ("gantry travel short", lambda t: _edit(t, "[500.0, 500.0, 200.0]", "[500.0]"), "travel_mm"),
    (
        "raster origin negative",
        lambda t: _edit(t, "counts = [2, 2]", "counts = [2, 2]\norigin = [-5.0, 0, 0]"),
        "origin[0]",
    ),
    (
        "raster origin nan",
        lambda t: _edit(t, "counts = [2, 2]", "counts = [2, 2]\norigin = [nan, 0, 0]"),
        "origin[0]",
    ),
    ("raster beyond travel", lambda t: _edit(t, "counts = [2, 2]", "counts = [9, 2]"), "travel"),
    ("raster counts bool", lambda t: _edit(t, "counts = [2, 2]", "counts = [true, 2]"), "counts[0]"),
    ("start_deg nan", lambda t: _edit(t, "views = 24", "views = 24\nstart_deg = nan"), "start_deg"),
    ("start_deg inf", lambda t: _edit(t, "views = 24", "views = 24\nstart_deg = inf"), "start_deg"),
    ("step_deg subnormal", lambda t: _edit(t, "views = 24", "step_deg = 1e-320"), "step_deg"),
    ("step_deg 1e309", lambda t: _edit(t, "views = 24", "step_deg = 1e309"), "step_deg"),
    ("views string", lambda t: _edit(t, "views = 24", 'views = "24"'), "views"),
    (
        "views and step beyond a turn",
        lambda t: _edit(t, "views = 24", "views = 24\nstep_deg = 30.0"),
        "full turn",
    ),
    (
        "plan name odd",
        lambda t: t + '\n[plans."bad name!"]\nkind = "stream"\ncameras = ["cam"]\nframes = 1\n',
        "plan names",
    ),
    (
        "plan camera missing",
        lambda t: _edit(t, 'cameras = ["cam"]', 'cameras = ["ghost"]'),
        "no device named",
    ),
    ("plan kind unknown", lambda t: _edit(t, 'kind = "turntable_sweep"', 'kind = "teleport"'), "plans.sweep"),
    ("log level", lambda t: t + '\n[logging]\nlevel = "loud"\n', "logging.level"),
    ("status period nan", lambda t: t + "\n[publish]\nstatus_period_s = nan\n", "status_period_s"),
    (
        "huge preset description",
        lambda t: _edit(t, "views = 24", f'views = 24\ndescription = "{"d" * 60_000}"'),
        "description",
    ),
]


@pytest.fixture()
def good_text(tmp_path):
    (tmp_path / "afile").write_text("")
    return GOOD.replace("{tmp}", str(tmp_path))


def _write(tmp_path, good_text, breaker) -> str:
    path = tmp_path / "rig.toml"
    if isinstance(breaker, bytes):
        path.write_bytes(breaker)
    else:
        path.write_text(breaker(good_text), encoding="utf-8")
    return str(path)


def _run(argv: list[str], capsys) -> tuple[int, list[str]]:
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse usage errors
        rc = exc.code
    err = capsys.readouterr().err
    return rc, [line for line in err.splitlines() if line.strip()]


def test_the_good_file_is_valid(tmp_path, good_text, capsys):
    path = _write(tmp_path, good_text, lambda t: t)
    assert _run(["check", "--no-probe", "--config", path], capsys) == (0, [])


@pytest.mark.parametrize("name, breaker, words", BROKEN, ids=[b[0] for b in BROKEN])
@pytest.mark.parametrize("command", ["check", "run"])
def test_a_broken_config_is_one_clear_line_and_exit_2(
    tmp_path, good_text, capsys, name, breaker, words, command
):
    path = _write(tmp_path, good_text, breaker)
    argv = (
        ["check", "--no-probe", "--config", path]
        if command == "check"
        else ["run", "--config", path, "sweep"]
    )
    rc, lines = _run(argv, capsys)
    assert rc == 2, (name, lines)
    assert lines and all(line.startswith(f"config error: {path}: ") for line in lines), lines
    assert any(words in line for line in lines), (words, lines)
    assert all(len(line) < 600 for line in lines), [len(line) for line in lines]  # values quoted short


def test_at_least_forty_broken_configs():
    assert len(BROKEN) >= 40


BAD_ARGS: list[tuple[list[str], str]] = [
    (["check", "--config", "/nonexistent/rig.toml"], "file not found"),
    (["run", "--config", "/nonexistent/rig.toml"], "file not found"),
    (["check", "--config", "/"], "cannot read"),
    (["run", "--config", "{good}", "ghost"], "no such plan"),
    (["run", "--config", "{good}", "sweep", "--param", "views"], "KEY=VALUE"),
    (["run", "--config", "{good}", "sweep", "--param", "=3"], "KEY=VALUE"),
    (["run", "--config", "{good}", "sweep", "--param", "views=NaN"], "views"),
    (["run", "--config", "{good}", "sweep", "--param", "views=Infinity"], "views"),
    (["run", "--config", "{good}", "sweep", "--param", "start_deg=NaN"], "start_deg"),
    (["run", "--config", "{good}", "sweep", "--param", "start_deg=1e309"], "start_deg"),
    (["run", "--config", "{good}", "sweep", "--param", "start_deg=-Infinity"], "start_deg"),
    (["run", "--config", "{good}", "sweep", "--param", "step_deg=1e-320"], "step_deg"),
    (["run", "--config", "{good}", "sweep", "--param", "views=true"], "views"),
    (["run", "--config", "{good}", "sweep", "--param", 'views="12"'], "views"),
    (["run", "--config", "{good}", "sweep", "--param", "views=twelve"], "views"),
    (["run", "--config", "{good}", "sweep", "--param", "views=12.5"], "views"),
    (["run", "--config", "{good}", "sweep", "--param", "views=-1"], "views"),
    (["run", "--config", "{good}", "sweep", "--param", "views=[1]"], "views"),
    (["run", "--config", "{good}", "sweep", "--param", "views={{}}"], "views"),
    (["run", "--config", "{good}", "sweep", "--param", "colour=red"], "unknown parameter"),
    (["run", "--config", "{good}", "sweep", "--param", "cameras=[]"], "cameras"),
    (["run", "--config", "{good}", "sweep", "--param", "cameras=[1]"], "cameras"),
    (["run", "--config", "{good}", "sweep", "--param", "settle_s=-1"], "settle_s"),
    (["run", "--config", "{good}", "sweep", "--param", "x=" + "[" * 3000], "unknown parameter"),
    (["run", "--config", "{good}", "sweep", "--param", "views=12", "--param", "step_deg=60"], "full turn"),
    (["run", "--config", "{good}", "raster", "--param", "origin=[NaN,0,0]"], "origin"),
    (["run", "--config", "{good}", "raster", "--param", "counts=[0,1]"], "counts"),
    (["run", "--config", "{good}", "raster", "--param", "feed_mm_min=0"], "feed_mm_min"),
    (["run", "--config", "{good}", "--param", "views=3"], "need a PLAN"),
    (["run", "--config", "{good}", "sweep", "--wait-for-host", "soon"], "not a number of seconds"),
    (["run", "--config", "{good}", "sweep", "--wait-for-host", "inf"], "0..86400"),
    (["run", "--config", "{good}", "sweep", "--wait-for-host", "nan"], "0..86400"),
    (["run", "--config", "{good}", "sweep", "--wait-for-host", "-1"], "0..86400"),
    (["run", "--config", "{good}", "sweep", "--bogus"], "unrecognized arguments"),
    (["check", "--config"], "expected one argument"),
    (["frobnicate"], "invalid choice"),
    ([], "required"),
    (["run", "--config", "{empty}"], "rig"),
    (["check", "--config", "{empty}"], "rig"),
    (["check", "--config", "{binary}"], "not UTF-8"),
    (["run", "--config", "{binary}"], "not UTF-8"),
    (["check", "--config", "{truncated}"], "not valid TOML"),
    (["run", "--config", "{truncated}"], "not valid TOML"),
    (["check", "--config", "{wrongtypes}"], "rig.id"),
    (["run", "--config", "{wrongtypes}"], "rig.id"),
    (["commands", "--config", "/nonexistent/rig.toml"], "file not found"),
    (["commands", "--config", "{binary}"], "not UTF-8"),
    (["health", "--config", "/nonexistent/rig.toml"], "file not found"),
    (["health", "--config", "{good}", "--timeout", "nan"], "0.1 to 60"),
    (["health", "--config", "{good}", "--timeout", "inf"], "0.1 to 60"),
    (["health", "--config", "{good}", "--timeout", "0"], "0.1 to 60"),
    (["health", "--config", "{good}", "--timeout", "soon"], "invalid float value"),
    (["init", "no_such_rig"], "no example rig of that name"),
    (["init", "sim", "--out", "{good}"], "exists already"),
    (["init", "sim", "--out", "/proc/phenorig.toml"], "cannot write"),
]


@pytest.mark.parametrize("argv, words", BAD_ARGS, ids=[" ".join(a)[:60] for a, _ in BAD_ARGS])
def test_every_subcommand_refuses_bad_input_with_one_line(tmp_path, good_text, capsys, argv, words):
    files = {
        "good": good_text,
        "empty": "",
        "truncated": good_text[: len(good_text) // 2] + '"',
        "wrongtypes": good_text.replace('id = "doors"', "id = [1, 2]"),
    }
    for key, text in files.items():
        (tmp_path / f"{key}.toml").write_text(text, encoding="utf-8")
    (tmp_path / "binary.toml").write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe" * 20)
    argv = [a.format(**{k: tmp_path / f"{k}.toml" for k in [*files, "binary"]}) for a in argv]
    rc, lines = _run(argv, capsys)
    assert rc == 2, (argv, lines)
    assert not any("Traceback" in line for line in lines), lines
    assert any(words in line for line in lines), (words, lines)
    if not any(line.startswith("usage:") for line in lines):  # argparse prints usage + one error line
        assert all(line.startswith("config error: ") for line in lines), lines
    assert sum(len(line) for line in lines) < 2000


def test_at_least_forty_bad_command_lines():
    assert len(BAD_ARGS) >= 40


@pytest.mark.parametrize(
    "content",
    [b"\xff\xfe\x00garbage", b"[rig]\nid = 1\n", b'[rig]\nid = "' + b"x" * 5_000_000 + b'"\n'],
    ids=["bytes", "wrong type", "5 MB rig id"],
)
def test_the_real_process_exits_2_without_a_traceback(tmp_path, content):
    path = tmp_path / "rig.toml"
    path.write_bytes(content)
    proc = subprocess.run(
        [sys.executable, "-m", "agent", "check", "--config", str(path)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr
    assert proc.stderr.startswith("config error: ") and len(proc.stderr) < 1000, proc.stderr[:1000]
