"""The doors of the conveyor's plain-file entry point and of the registration CLI: bad input ends in one
``error:`` line and exit 2 (intrinsics with NaN/inf/strings/booleans, an empty folder, colour and depth of
different sizes, a twin file that is not a mesh), and a good twin mesh registers."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from host.__main__ import main
from host.cloud import read_ply

GOOD_K = {"width": 64, "height": 48, "fx": 50.0, "fy": 50.0, "cx": 32.0, "cy": 24.0}


def _folder(tmp_path, intrinsics=GOOD_K, colour_size=(48, 64), depth_size=(48, 64), frames=3, raw=None):
    root = tmp_path / "belt"
    (root / "color").mkdir(parents=True)
    (root / "depth").mkdir()
    for i in range(frames):
        cv2.imwrite(str(root / "color" / f"{i:04d}.png"), np.full((*colour_size, 3), 90, np.uint8))
        cv2.imwrite(str(root / "depth" / f"{i:04d}.png"), np.full(depth_size, 330, np.uint16))
    text = raw if raw is not None else json.dumps(intrinsics)
    (root / "intrinsic.json").write_text(text)
    return root


def _refused(argv, capsys, words: str) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.count("error:") == 1, err
    assert words in err, err


@pytest.mark.parametrize(
    "raw, words",
    [
        ('{"width": 64, "height": 48, "fx": NaN, "fy": 50, "cx": 32, "cy": 24}', "fx must be a finite"),
        ('{"width": 64, "height": 48, "fx": 50, "fy": Infinity, "cx": 32, "cy": 24}', "fy must be a finite"),
        ('{"width": 64, "height": 48, "fx": "50", "fy": 50, "cx": 32, "cy": 24}', "fx must be a finite"),
        ('{"width": true, "height": 48, "fx": 50, "fy": 50, "cx": 32, "cy": 24}', "width must be a whole"),
        ('{"width": 64.5, "height": 48, "fx": 50, "fy": 50, "cx": 32, "cy": 24}', "width must be a whole"),
        ('{"width": "64", "height": 48, "fx": 50, "fy": 50, "cx": 32, "cy": 24}', "width must be a whole"),
        ('{"width": 64, "height": 48, "fx": 50, "fy": 50, "cx": 999, "cy": 24}', "principal point"),
        ('{"width": 64, "height": 48, "fx": 50, "fy": 50, "cx": 32}', "missing ['cy']"),
        ("[1, 2, 3]", "want a JSON object"),
        ('{"width": 64, "height": 48, "intrinsic_matrix": [50, 0, 0, 0, NaN, 0, 32, 24, 1]}', "fy must be"),
        (json.dumps({**GOOD_K, "depth_scale": "1000"}), "depth_scale must be a finite"),
        (
            '{"width": 64, "height": 48, "fx": 50, "fy": 50, "cx": 32, "cy": 24, "depth_scale": NaN}',
            "depth_scale",
        ),
        (json.dumps({**GOOD_K, "depth_scale": 0.0}), "outside 1..1e6"),
        ('{"width": 64, "height": 48, "fx": ', "cannot read intrinsics"),
    ],
)
def test_conveyor_folder_refuses_bad_intrinsics(tmp_path, capsys, raw, words):
    folder = _folder(tmp_path, raw=raw)
    _refused(["conveyor", str(folder)], capsys, words)


def test_conveyor_folder_refuses_empty_and_mismatched_folders(tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    _refused(["conveyor", str(empty)], capsys, "no color/ or rgb/ or colour/ folder")
    (empty / "color").mkdir()
    (empty / "depth").mkdir()
    _refused(["conveyor", str(empty)], capsys, "0 colour and 0 depth PNGs")
    folder = _folder(tmp_path / "a", depth_size=(36, 64))
    _refused(["conveyor", str(folder)], capsys, "does not match depth")
    folder = _folder(tmp_path / "b", colour_size=(36, 48), depth_size=(36, 48))
    _refused(["conveyor", str(folder)], capsys, "intrinsics are for 64x48, the images are 48x36")
    folder = _folder(tmp_path / "c")
    (folder / "depth" / "0001.png").write_bytes(b"not a png")
    _refused(["conveyor", str(folder)], capsys, "cannot read frame file")


def _tuber_files(tmp_path):
    """A coloured twin mesh of a simulated tuber's body (PLY with faces, no pin head) and a partial view
    of its top (PLY cloud in the belt frame), both from the simulator's exact shape."""
    import open3d as o3d

    from agent.drivers.sim.conveyor import ConveyorScene, _albedo_at, tuber_mesh, twin_cloud

    tuber = ConveyorScene(73, n_tubers=1, pin_fraction=1.0).tubers[0]
    shape = {
        "semi_axes_m": tuber.body.axes,
        "bump_amplitudes": tuber.body.bump_amplitudes,
        "bump_kappas": tuber.body.bump_kappas,
        "bump_centres": tuber.body.bump_centres,
    }
    verts, faces = tuber_mesh(shape, 64, 128)
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(verts), o3d.utility.Vector3iVector(faces))
    mesh.vertex_colors = o3d.utility.Vector3dVector(_albedo_at(tuber.body, verts) / 255.0)
    twin = tmp_path / "twin.ply"
    o3d.io.write_triangle_mesh(str(twin), mesh)
    rng = np.random.default_rng(73)
    local, colours = twin_cloud(tuber, 60000, rng)
    world = local @ tuber.rest[:3, :3].T + tuber.rest[:3, 3]
    up = world[:, 2] > np.percentile(world[:, 2], 45)
    partial = world[up][::3] + rng.normal(0, 0.0003, (int(up.sum() + 2) // 3, 3))[: len(world[up][::3])]
    from host.cloud import write_ply

    path = write_ply(tmp_path / "tuber_001.ply", partial, colours[up][::3])
    return path, twin, tuber


def test_register_twin_cli_refuses_what_is_no_twin(tmp_path, capsys):
    partial = tmp_path / "partial.ply"
    from host.cloud import write_ply

    rng = np.random.default_rng(0)
    write_ply(partial, rng.uniform(0, 0.05, (500, 3)), rng.integers(0, 255, (500, 3), np.uint8))
    junk = tmp_path / "twin.ply"
    junk.write_bytes(rng.bytes(2048))
    _refused(["register-twin", str(partial), str(junk)], capsys, "not a PLY file")
    text = tmp_path / "twin.obj"
    text.write_text("this is not a mesh\n")
    _refused(["register-twin", str(partial), str(text)], capsys, "not a mesh")
    grey = tmp_path / "grey.ply"
    write_ply(grey, rng.uniform(0, 0.05, (500, 3)))
    _refused(["register-twin", str(partial), str(grey)], capsys, "has no colours")
    _refused(["register-twin", str(partial), str(partial), "--twin-units", "mm"], capsys, "not a tuber")
    _refused(["register-twin", str(partial), str(tmp_path / "none.ply")], capsys, "no such file")
    _refused(["register-twin", str(partial), str(partial), "--step-deg", "nan"], capsys, "not a finite")
    bad = tmp_path / "bad.xyz"
    bad.write_text("1 2 nan 4 5 6\n" * 200)
    _refused(["register-twin", str(bad), str(partial)], capsys, "bad.xyz")


def test_register_twin_cli_registers_a_mesh_twin(tmp_path, capsys):
    partial, twin, tuber = _tuber_files(tmp_path)
    out = tmp_path / "reg.json"
    assert main(["register-twin", str(partial), str(twin), "--out", str(out)]) == 0
    assert "trustworthy" in capsys.readouterr().out
    data = json.loads(out.read_text())
    t = np.asarray(data["transform"])
    truth = np.linalg.inv(tuber.rest)  # belt (world) frame -> the twin's own frame
    from host.registration import rotation_error_deg

    # the belt frame's origin lies ~0.4 m from the tuber: compare where each transform puts the tuber,
    # not the origin (0.8 deg of rotation moves the origin 5 mm and the tuber 0.2 mm)
    centre = np.append(read_ply(partial).points.mean(axis=0), 1.0)
    assert rotation_error_deg(t, truth) < 3.0 and np.linalg.norm((t @ centre - truth @ centre)[:3]) < 0.0015
    # the mesh is the body alone (no pin head): geometry-only, right but flagged as less certain
    assert not data["pin_used"] and data["certainty"] == "low" and not data["trustworthy"]
    assert data["quality"]["belt_contact"]["ok"] and data["inputs"]["partial_frame"] == "belt"
