"""``python -m host thermal``: flir, regions, run, timeline, calibrate."""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import cv2
import numpy as np

from agent.errors import ReconstructionError
from host.thermal.calibration import calibrate_thermal
from host.thermal.products import plot_cwsi_timeline
from host.thermal.regions import flir_region_table, read_irimage_parameters
from host.thermal.run import process_thermal_run


def _cmd_regions(args: argparse.Namespace) -> int:
    from host.pictures import _pyplot

    mask = cv2.imread(str(args.mask), cv2.IMREAD_COLOR)
    if mask is None:
        raise ReconstructionError(f"cannot read mask {args.mask}")
    colours = dict(args.object or [object_spec("1:255,0,0")])
    absent = [n for n, bgr in colours.items() if not np.all(mask == bgr, axis=2).any()]
    if absent:  # a statistics row of nothing (area 0, NaN) would pass for a measurement
        raise ReconstructionError(
            f"mask {args.mask}: no pixel has the colour of object {absent[0]} {colours[absent[0]]}"
        )
    params = read_irimage_parameters(Path(args.params)) if args.params else None
    overrides = _flir_overrides(args)
    rows = flir_region_table([Path(p) for p in args.jpegs], mask, colours, params, overrides)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4))
    for number in colours:
        mine = [r for r in rows if r["Object"] == number]
        ax.errorbar(
            range(len(mine)),
            [r["Obj_mean_temp"] for r in mine],
            yerr=[r["Obj_st_dev_temp"] for r in mine],
            marker="o",
            capsize=3,
            label=f"object {number}",
        )
    images = [r["Image"] for r in rows if r["Object"] == next(iter(colours))]
    ax.set_xticks(range(len(images)), images, rotation=45, ha="right")
    ax.set_ylabel("mean temperature (degC)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out.with_suffix(".png"), dpi=90)
    plt.close(fig)
    print(json.dumps({"rows": len(rows), "csv": str(out), "picture": str(out.with_suffix(".png"))}))
    return 0


def object_spec(text: str) -> tuple[int, tuple[int, int, int]]:
    """``NUMBER:B,G,R`` of ``--object``: a whole object number >= 1 and three whole 0-255 channels."""
    number, colon, bgr = text.partition(":")
    channels = bgr.split(",")
    whole = [number, *channels]
    if (
        not colon
        or len(channels) != 3
        or not all(part.strip().isascii() and part.strip().isdigit() for part in whole)
    ):
        raise argparse.ArgumentTypeError(f"{text!r}: want NUMBER:B,G,R, e.g. 1:255,0,0 (whole numbers)")
    values = [int(part) for part in whole]
    if not 1 <= values[0] <= 65535 or any(v > 255 for v in values[1:]):
        raise argparse.ArgumentTypeError(f"{text!r}: the object number must be 1-65535 and B,G,R 0-255")
    return values[0], (values[1], values[2], values[3])


def _cmd_flir(args: argparse.Namespace) -> int:
    from agent.drivers.flir import read_flir_jpeg
    from agent.drivers.thermal import false_colour

    overrides = _flir_overrides(args)
    image = read_flir_jpeg(args.jpeg)
    temperature = image.temperature(**overrides)
    out = Path(args.out) if args.out else Path(args.jpeg).with_suffix("")
    out.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(f"{out}_degC.txt", temperature, fmt="%.3f", delimiter="\t")
    cv2.imwrite(f"{out}_degC.png", cv2.cvtColor(false_colour(temperature), cv2.COLOR_RGB2BGR))
    print(
        json.dumps(
            {
                "file": str(args.jpeg),
                "camera": image.info.get("camera_model"),
                "size": [int(temperature.shape[1]), int(temperature.shape[0])],
                "params": image.params.overridden(**overrides).to_dict(),
                "min_c": float(np.nanmin(temperature)),
                "max_c": float(np.nanmax(temperature)),
                "mean_c": float(np.nanmean(temperature)),
                "matrix": f"{out}_degC.txt",
                "picture": f"{out}_degC.png",
            },
            indent=2,
        )
    )
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from host.files.schemas import load_json

    # strict (no NaN/Infinity, no duplicate keys) and bounded in size; ThermalConfig checks the options
    config = load_json(Path(args.config)) if args.config else None
    summary = process_thermal_run(
        Path(args.run_dir),
        calibration=Path(args.calibration) if args.calibration else None,
        air_temp_c=args.air_temp,
        config=config,
    )
    brief = {k: v for k, v in summary.items() if k != "captures"}
    brief["captures"] = [
        {k: r.get(k) for k in ("step", "canopy_cwsi", "t_wet_c", "flags", "error")}
        for r in summary["captures"]
    ]
    print(json.dumps(brief, indent=2, default=str))
    return 0 if summary["ok"] else 1


def _cmd_timeline(args: argparse.Namespace) -> int:
    path = plot_cwsi_timeline([Path(p) for p in args.run_dirs], Path(args.out))
    print(json.dumps({"picture": str(path)}))
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from host.calibration import BoardSpec, load_calibration, save_calibration
    from host.runs import read_frame_file

    stereo = load_calibration(args.stereo)
    import glob

    lefts = sorted(Path(p) for p in glob.glob(args.left))
    thermals = sorted(Path(p) for p in glob.glob(args.thermal))
    if len(lefts) != len(thermals) or not lefts:
        raise ReconstructionError(
            f"thermal calibration: {len(lefts)} left and {len(thermals)} thermal images; "
            "they must pair up one to one"
        )
    views = [
        (p.stem, read_frame_file(p), read_frame_file(q).astype(np.float32))
        for p, q in zip(lefts, thermals, strict=True)
    ]
    spec = BoardSpec(kind=args.board, columns=args.columns, rows=args.rows, square_m=args.square_m)
    record = calibrate_thermal(
        views,
        spec,
        np.array(stereo["left"]["K"]),
        np.array(stereo["left"]["dist"]),
        invert_thermal=args.invert,
    )
    stereo["thermal"] = record
    save_calibration(stereo, args.out or args.stereo)
    print(
        json.dumps(
            {
                "stereo_rms_px": record["stereo_rms_px"],
                "views_used": record["views_used"],
                "saved": str(args.out or args.stereo),
            },
            indent=2,
        )
    )
    return 0


FLIR_OVERRIDES = (
    "emissivity",
    "object_distance_m",
    "reflected_temp_c",
    "atmospheric_temp_c",
    "relative_humidity",
)


def _flir_overrides(args: argparse.Namespace) -> dict[str, float | None]:
    """The FLIR parameters given on the command line (None: the file's own)."""
    return {k: getattr(args, k) for k in FLIR_OVERRIDES}


def _add_flir_overrides(p: argparse.ArgumentParser) -> None:
    """The FLIR parameters a user may override, each refused at the door when not physical."""
    from host.cli_types import finite_float

    p.add_argument("--emissivity", type=finite_float(0.0, 1.0, low_open=True))
    p.add_argument("--distance", dest="object_distance_m", type=finite_float(0.0, 10000.0, unit="m"))
    p.add_argument("--reflected", dest="reflected_temp_c", type=finite_float(-273.15, 3000.0, low_open=True))
    p.add_argument("--air-temp", dest="atmospheric_temp_c", type=finite_float(-100.0, 200.0))
    p.add_argument(
        "--humidity", dest="relative_humidity", type=finite_float(0.0, 100.0), help="0-1 or percent"
    )


def main_thermal(argv: list[str]) -> int:
    from host.cli_types import bounded_int, finite_float

    parser = argparse.ArgumentParser(
        prog="python -m host thermal", description="FLIR decoding, thermal-colour fusion and CWSI"
    )
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("flir", help="decode a FLIR radiometric JPEG to a degC matrix and picture")
    p.add_argument("jpeg")
    p.add_argument("--out", default=None, help="output stem (default: beside the JPEG)")
    _add_flir_overrides(p)
    p.set_defaults(func=_cmd_flir)
    p = sub.add_parser("regions", help="per-object temperatures of FLIR JPEGs over a colour-coded mask")
    p.add_argument("jpegs", nargs="+")
    p.add_argument("--mask", required=True, help="colour-coded mask image (e.g. IRimage's leaves.tif)")
    p.add_argument(
        "--object",
        action="append",
        type=object_spec,
        help="NUMBER:B,G,R of an object's mask colour (repeatable)",
    )
    p.add_argument("--params", default=None, help="IRimage parameters.csv with per-image object parameters")
    p.add_argument("--out", required=True, help="CSV to write (a PNG is written beside it)")
    _add_flir_overrides(p)
    p.set_defaults(func=_cmd_regions)
    p = sub.add_parser("run", help="fuse every capture of a recorded gantry run (CWSI cloud, CSV, PNG)")
    p.add_argument("run_dir")
    p.add_argument("--calibration", default=None, help="stereo calibration JSON with a 'thermal' section")
    p.add_argument(
        "--air-temp",
        type=finite_float(-40.0, 60.0),
        default=None,
        help="air temperature if no sensor is recorded",
    )
    p.add_argument("--config", default=None, help="JSON of ThermalConfig options")
    p.set_defaults(func=_cmd_run)
    p = sub.add_parser("timeline", help="CWSI versus time across processed runs")
    p.add_argument("run_dirs", nargs="+")
    p.add_argument("--out", required=True)
    p.set_defaults(func=_cmd_timeline)
    p = sub.add_parser("calibrate", help="thermal intrinsics and thermal-to-left extrinsics from a target")
    p.add_argument("--stereo", required=True, help="stereo calibration JSON (host.calibration)")
    p.add_argument("--left", required=True, help="glob of left images")
    p.add_argument("--thermal", required=True, help="glob of thermal images (float32 degC TIFF/.npy)")
    p.add_argument("--board", default="chessboard", choices=("chessboard", "charuco"))
    p.add_argument("--columns", type=bounded_int(2, 100), default=9)
    p.add_argument("--rows", type=bounded_int(2, 100), default=6)
    p.add_argument("--square-m", type=finite_float(0.0, 1.0, low_open=True), default=0.025)
    p.add_argument("--invert", action="store_true", help="the target's warm squares are the dark ones")
    p.add_argument("--out", default=None, help="where to save (default: update the stereo JSON)")
    p.set_defaults(func=_cmd_calibrate)
    args = parser.parse_args(argv)
    return args.func(args)
