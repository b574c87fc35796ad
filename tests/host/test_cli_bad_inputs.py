"""Every ``python -m host`` subcommand fed at least 40 bad inputs: each ends in one clean ``error:`` line
and exit code 2, never a traceback (in-process through ``main(argv)``, a few as real subprocesses)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from host.__main__ import DELEGATED, main

ROOT = Path(__file__).resolve().parents[2]
NUMBERS = ["nan", "inf", "-inf", "1e400", "abc", "", "1,2", "true", "-1", "0x10"]


@pytest.fixture(scope="module")
def bad(tmp_path_factory) -> dict[str, Path]:
    """Bad files of every kind, plus a few good ones to put next to them."""
    d = tmp_path_factory.mktemp("bad")
    rng = np.random.default_rng(0)
    good = rng.integers(0, 255, (48, 64, 3), np.uint8)
    cv2.imwrite(str(d / "good.png"), good)
    cv2.imwrite(str(d / "good2.png"), good)
    cv2.imwrite(str(d / "small.png"), good[:10, :10])
    png = (d / "good.png").read_bytes()
    files = {
        "missing": d / "missing.png",
        "empty": d / "empty.png",
        "truncated": d / "truncated.png",
        "random_png": d / "random.png",
        "random_jpg": d / "random.jpg",
        "random_json": d / "random.json",
        "random_ply": d / "random.ply",
        "random_csv": d / "random.csv",
        "text_as_image": d / "text.png",
        "folder": d / "a_folder",
        "small": d / "small.png",
        "nan_json": d / "nan.json",
        "list_json": d / "list.json",
        "no_fx_json": d / "nofx.json",
        "string_json": d / "strings.json",
        "truncated_json": d / "trunc.json",
        "kelvin_tiff": d / "kelvin.tiff",
        "eight_bit_thermal": d / "eight.png",
        "truncated_ply": d / "trunc.ply",
        "huge_count_ply": d / "huge.ply",
    }
    files["empty"].write_bytes(b"")
    files["truncated"].write_bytes(png[: len(png) // 3])
    for key in ("random_png", "random_jpg", "random_json", "random_ply", "random_csv"):
        files[key].write_bytes(rng.bytes(4096))
    files["text_as_image"].write_text("this is not an image\n")
    files["folder"].mkdir()
    files["nan_json"].write_text('{"fx": NaN, "fy": 1, "cx": 1, "cy": 1}')
    files["list_json"].write_text("[1, 2, 3]")
    files["no_fx_json"].write_text(json.dumps({"fy": 500, "cx": 32, "cy": 24, "image_size": [64, 48]}))
    files["string_json"].write_text(
        json.dumps({"fx": "500", "fy": "500", "cx": "32", "cy": "24", "thermal": 1})
    )
    files["truncated_json"].write_text('{"schema": "phenorig.stereo_calibration/1", "image_size": [64,')
    cv2.imwrite(str(files["kelvin_tiff"]), np.full((48, 64), 300.0, np.float32))
    cv2.imwrite(str(files["eight_bit_thermal"]), good[..., 0])
    files["truncated_ply"].write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\nproperty float y\n"
        b"property float z\nend_header\n" + rng.bytes(100)
    )
    files["huge_count_ply"].write_bytes(
        b"ply\nformat binary_little_endian 1.0\nelement vertex 99999999999\nproperty double x\n"
        b"property double y\nproperty double z\nend_header\n" + rng.bytes(64)
    )
    eye = np.eye(3).tolist()
    thermal = {"K": [[40, 0, 16], [0, 40, 12], [0, 0, 1]], "dist": [0] * 5, "image_size": [32, 24]}
    calibration = {
        "rectified": True,
        "image_size": [64, 48],
        "fx": 50,
        "cx": 32,
        "cy": 24,
        "baseline_m": 0.06,
    }
    calibration["thermal"] = {**thermal, "R": eye, "T": [0.02, 0, 0]}
    (d / "calibration.json").write_text(json.dumps(calibration))
    pose = [[1, 0, 0, 0], [0, -1, 0, 0], [0, 0, -1, 0.5], [0, 0, 0, 1]]
    (d / "pose.json").write_text(json.dumps({"world_to_cam": pose}))
    files["calibration"] = d / "calibration.json"
    files["pose"] = d / "pose.json"
    files["good"] = d / "good.png"
    files["good2"] = d / "good2.png"
    files["dir"] = d
    return {k: Path(v) for k, v in files.items()}


BAD_FILES = [
    "missing",
    "empty",
    "truncated",
    "random_png",
    "random_jpg",
    "random_json",
    "random_ply",
    "random_csv",
    "text_as_image",
    "folder",
    "small",
    "nan_json",
    "list_json",
    "no_fx_json",
    "string_json",
    "truncated_json",
    "kelvin_tiff",
    "eight_bit_thermal",
    "truncated_ply",
    "huge_count_ply",
]


def _files(bad, template):
    """``template`` with ``{}`` replaced by each bad file in turn."""
    return [[str(bad[k]) if part == "{}" else part for part in template] for k in BAD_FILES]


def _numbers(template):
    return [[n if part == "{n}" else part for part in template] for n in NUMBERS]


def cases(command: str, bad: dict[str, Path]) -> list[list[str]]:
    g, g2, out = str(bad["good"]), str(bad["good2"]), str(bad["dir"] / "out")
    folder = str(bad["dir"])
    # (no arguments at all is valid for demo: it runs the demo)
    c: list[list[str]] = [["--no-such-option"], ["--help-me"]] + ([] if command == "demo" else [[]])
    if command == "record":
        c += _files(bad, ["--out", out, "--config", "{}", "--runs", "1", "--timeout", "1"])
        c += _numbers(["--out", out, "--runs", "{n}", "--timeout", "1", "--config", str(bad["missing"])])
        c += _numbers(["--out", out, "--runs", "1", "--timeout", "{n}", "--config", str(bad["missing"])])
    elif command == "process":
        c += _files(bad, ["{}"])
        c += [[folder], [folder, "--pipelines", "nope"], [str(bad["folder"])]]
        c += [
            [folder, "--scale-prior", s] for s in ("pot=nanxnan", "pot=0.1", "marker=inf", "x=1", "pot=-1x2")
        ]
        c += _files(bad, ["{}", "--pipelines", "turntable"])
    elif command == "demo":
        c += _files(bad, ["--config", "{}", "--no-process"])
        c += _numbers(["--timeout", "{n}", "--config", str(bad["missing"])])
        sim = str(ROOT / "config" / "sim.toml")
        c += [
            ["--plan", name, "--config", sim, "--timeout", "5"]
            for name in ("no_such_plan", "", "../x", "sweep24 ")
        ]
        for number, text in enumerate(
            ["[rig]\nid = 5\n", "[nonsense]\nx = 1\n", "not toml [", "[rig\n", "\x00\x01"]
        ):
            config = bad["dir"] / f"bad{number}.toml"
            config.write_text(text)
            c.append(["--config", str(config), "--timeout", "5"])
    elif command == "calibrate":
        c += _files(bad, ["--images", "{}", "--out", out + ".json"])
        c += _files(bad, ["--left", "{}", "--right", g, "--out", out + ".json"])
        c += _numbers(["--images", g, "--square-mm", "{n}", "--out", out + ".json"])
        c += _numbers(["--images", g, "--columns", "{n}", "--out", out + ".json"])
    elif command == "stereo":
        c += _files(
            bad, ["--left", "{}", "--right", g, "--focal-px", "500", "--baseline-m", "0.06", "--out", out]
        )
        c += _files(bad, ["--left", g, "--right", str(bad["small"]), "--calibration", "{}", "--out", out])
        c += _numbers(["--left", g, "--right", g2, "--focal-px", "{n}", "--baseline-m", "0.06", "--out", out])
        c += _numbers(["--left", g, "--right", g2, "--focal-px", "500", "--baseline-m", "{n}", "--out", out])
    elif command == "stems":
        c += _files(bad, ["{}"])
        c += _files(bad, [folder, "--calibration", "{}"])
        c += _numbers([folder, "--band", "{n}", "0.1"])
        c += _numbers([folder, "--match-depth", "0.2", "{n}"])
    elif command == "sfm":
        c += _files(bad, ["{}", "--intrinsics", "50,50,32,24"])
        c += _files(bad, [folder, "--intrinsics", "{}"])
        c += _files(bad, [folder, "--intrinsics", "50,50,32,24", "--angles", "{}"])
        c += _numbers([folder, "--intrinsics", "50,50,32,24", "--angle-start", "0", "--angle-step", "{n}"])
        c += [
            [folder, "--intrinsics", v]
            for v in ("nan,1,1,1", "1,2,3", "-5,-5,1,1", "50,50,999,24", "a,b,c,d")
        ]
    elif command == "thermal":
        c += _files(bad, ["flir", "{}", "--out", out])
        c += _numbers(["flir", str(bad["random_jpg"]), "--emissivity", "{n}"])
        c += [["flir", str(bad["random_jpg"]), "--emissivity", "0"], ["flir", g, "--humidity", "-5"]]
        c += _files(bad, ["regions", g, "--mask", "{}", "--out", out + ".csv"])
        c += _files(bad, ["run", "{}"])
        c += _files(bad, ["run", folder, "--config", "{}"])
        c += _numbers(["calibrate", "--stereo", g, "--left", g, "--thermal", g, "--square-m", "{n}"])
    elif command == "turntable":
        base = ["--intrinsics", "50,50,32,24", "--angle-step", "15", "--scale-prior", "pot=0.12x0.1"]
        c += _files(bad, ["{}", *base])
        c += _files(bad, [folder, "--intrinsics", "{}", "--angle-step", "15", "--scale-prior", "pot=0.1x0.1"])
        pose = str(bad["pose"])
        c += _files(bad, [folder, "--intrinsics", "50,50,32,24", "--angles", "{}", "--camera-pose", pose])
        c += _files(bad, [folder, "--intrinsics", "50,50,32,24", "--angle-step", "15", "--camera-pose", "{}"])
        c += _numbers(
            [folder, "--intrinsics", "50,50,32,24", "--angle-step", "{n}", "--scale-prior", "pot=1x1"]
        )
    elif command == "thermal-fuse":
        th, cal = str(bad["kelvin_tiff"]), str(bad["calibration"])
        c += _files(bad, ["{}", g2, th, "--calibration", cal, "--air-temp", "20"])
        c += _files(bad, [g, g2, "{}", "--calibration", cal, "--air-temp", "20"])
        c += _files(bad, [g, g2, th, "--calibration", "{}", "--air-temp", "20"])
        c += _numbers([g, g2, th, "--calibration", cal, "--air-temp", "{n}"])
    elif command == "cloud-traits":
        c += _files(bad, ["{}"])
        c += _numbers([str(bad["truncated_ply"]), "--base-z", "{n}"])
        c += _numbers([str(bad["truncated_ply"]), "--min-leaf-points", "{n}"])
        c += [[str(bad["truncated_ply"]), "--units", "furlongs"], [str(bad["truncated_ply"]), "--up", "w"]]
    elif command == "import":  # developer 22's (registered on main)
        c += _files(bad, ["{}", "--out", out])
        c += _files(bad, [str(bad["random_json"]), "--out", out, "--mapping", "{}"])
    elif command == "export":  # developer 22's (registered on main)
        c += _files(bad, ["{}", "--files", out])
        c += _files(bad, ["{}", "--mcap", out + ".mcap"])
    elif command == "serve":  # developer 19's: a good folder would serve (forever without --once)
        c += [[str(bad[k]), "--once"] for k in BAD_FILES if k != "folder"]
        c += _numbers([folder, "--once", "--workers", "{n}"])
        c += _numbers([folder, "--once", "--poll", "{n}"])
        c += [[folder, "--once", "--scheduler", s] for s in ("http://x:8786", "localhost:8786", "tcp://")]
        c += [[folder, "--once", "--db", d] for d in ("mysql://x/y", "sqlite:///nonexistent/dir/c.sqlite")]
    else:  # a subcommand registered later: bad files where its first argument goes
        c += _files(bad, ["{}"])
        c += _files(bad, ["{}", "--out", out])
    return [[command, *argv] for argv in c]


COMMANDS = ["record", "process", *DELEGATED]


def _clean(code: int, err: str) -> bool:
    return code == 2 and "Traceback" not in err and ("error:" in err)


@pytest.mark.parametrize("command", COMMANDS)
def test_every_bad_input_gives_one_clean_error(command, bad, capsys):
    argvs = cases(command, bad)
    assert len(argvs) >= 40, f"{command}: only {len(argvs)} bad inputs"
    failures = []
    for argv in argvs:
        code = main(argv)
        captured = capsys.readouterr()
        if not _clean(code, captured.err):
            failures.append((argv, code, captured.err[-400:]))
    assert not failures, "\n".join(f"{a}: exit {c}: {e}" for a, c, e in failures[:5])


def test_error_line_names_the_command_and_the_cause(bad, capsys):
    assert main(["cloud-traits", str(bad["truncated_ply"])]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("error: cloud-traits: ") and "truncated" in err
    good = [str(bad["good"]), str(bad["good2"])]
    assert (
        main(
            [
                "thermal-fuse",
                *good,
                str(bad["kelvin_tiff"]),
                "--calibration",
                str(bad["calibration"]),
                "--air-temp",
                "20",
            ]
        )
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("error: thermal-fuse: ") and "kelvin" in err
    broken = json.loads(bad["calibration"].read_text())
    broken["thermal"]["K"][2] = [0, 0]
    path = bad["dir"] / "broken_calibration.json"
    path.write_text(json.dumps(broken))
    assert (
        main(["thermal-fuse", *good, str(bad["kelvin_tiff"]), "--calibration", str(path), "--air-temp", "20"])
        == 2
    )
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "thermal.K[2]: [0, 0] is too short" in err  # the field is named


@pytest.mark.parametrize(
    "argv",
    [
        ["thermal", "flir", "--emissivity", "nan", "x.jpg"],
        ["cloud-traits", "/nonexistent.ply"],
        ["sfm", "/nonexistent"],
    ],
)
def test_real_subprocess_exits_2_without_traceback(argv):
    done = subprocess.run(
        [sys.executable, "-m", "host", *argv], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    assert done.returncode == 2, done.stderr
    assert "Traceback" not in done.stderr and "error:" in done.stderr
