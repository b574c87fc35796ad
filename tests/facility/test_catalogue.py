"""The trait catalogue: migrations, idempotent rows, the same content from SQLite and PostgreSQL, the
traits CLI (list, CSV/Parquet export, a growth/CWSI plot per plant) and its refusals."""

from __future__ import annotations

import json
import math

import cv2
import pytest

from agent.errors import StorageError
from host.__main__ import main
from host.catalogue import open_catalogue, rows_from_summary
from host.catalogue.db import connect
from host.catalogue.migrations import LATEST, migrate
from host.catalogue.rows import unit_of

DAY_NS = 86_400 * 10**9
T0 = 1_765_000_000 * 10**9


def _summary(height: float, cwsi: float, trustworthy: bool = True) -> dict:
    return {
        "pipelines": ["turntable", "thermal"],
        "turntable": {
            "traits": {
                "height_above_rim_m": height,
                "convex_hull_volume_m3": height**3,
                "major_axis": [0, 0, 1],
            },
            "trustworthy": trustworthy,
            "quality": [] if trustworthy else ["sfm/mapping: 2 of 24 images registered"],
        },
        "thermal": {
            "mean_canopy_cwsi": cwsi,
            "trustworthy": True,
            "ok": True,
            "captures": [{"step": 0, "canopy_cwsi": cwsi, "trustworthy": True, "flags": "", "reasons": ""}],
        },
    }


def _manifest(rig: str, run: str, day: int, plant: str) -> dict:
    return {
        "rig": rig,
        "run_id": run,
        "plan": {"name": "sweep24"},
        "started_ns": T0 + day * DAY_NS,
        "plant_id": plant,
    }


def _fill(cat) -> None:
    """Plant P-7 seen in 5 runs on two rigs (growing, drying), plant P-8 in 2."""
    for day in range(5):
        rig = f"turntable-{day % 2}"
        rows = rows_from_summary(
            _summary(0.10 + 0.02 * day, 0.2 + 0.1 * day, day != 3), _manifest(rig, f"r{day}", day, "P-7")
        )
        cat.upsert_run(
            {
                "rig": rig,
                "run_id": f"r{day}",
                "path": f"/runs/{rig}/r{day}",
                "fingerprint": "f",
                "time_utc": rows[0].time_utc,
            }
        )
        cat.replace_traits(rig, f"r{day}", rows)
    for day in range(2):
        rows = rows_from_summary(_summary(0.3, 0.5), _manifest("turntable-2", f"s{day}", day, "P-8"))
        cat.upsert_run(
            {
                "rig": "turntable-2",
                "run_id": f"s{day}",
                "path": "/x",
                "fingerprint": "g",
                "time_utc": rows[0].time_utc,
            }
        )
        cat.replace_traits("turntable-2", f"s{day}", rows)


def test_rows_carry_units_plants_and_flag_what_is_not_a_number():
    summary = _summary(0.2, math.nan)
    rows = rows_from_summary(summary, {**_manifest("g", "r", 0, "P1"), "plant_ids": {"0": "P9"}})
    by = {(r.pipeline, r.item, r.trait): r for r in rows}
    assert ("turntable", "", "major_axis") not in by  # vectors are no trait values
    assert by[("turntable", "", "height_above_rim_m")].unit == "m"
    assert by[("turntable", "", "convex_hull_volume_m3")].unit == "m3"
    cwsi = by[("thermal", "step0", "canopy_cwsi")]
    assert cwsi.value is None and not cwsi.trustworthy and "not a finite number" in cwsi.quality
    assert cwsi.plant_id == "P9"  # the position map's plant for that step
    assert by[("thermal", "", "mean_canopy_cwsi")].plant_id == "P1"  # the run's label
    assert unit_of("canopy_mean_temp_c") == "degC" and unit_of("sphericity") == "1"


def test_migrations_step_by_step_and_a_newer_schema_is_refused(tmp_path):
    url = f"sqlite:///{tmp_path / 'c.sqlite'}"
    db = connect(url)
    assert migrate(db, target=1) == 1
    cols = {r["name"] for r in db.query("PRAGMA table_info(runs)")}
    assert "seconds" not in cols
    db.close()
    with open_catalogue(url) as cat:  # opening applies the missing step
        assert cat.version == LATEST
        assert {"seconds", "worker"} <= {r["name"] for r in cat.db.query("PRAGMA table_info(runs)")}
        cat.db.execute("INSERT INTO schema_version VALUES (?, ?, ?)", (LATEST + 1, "future", "now"))
        cat.db.commit()
    with pytest.raises(StorageError, match="newer than this program"):
        open_catalogue(url)


def test_a_run_catalogued_twice_holds_its_rows_once(tmp_path):
    with open_catalogue(f"sqlite:///{tmp_path / 'c.sqlite'}") as cat:
        _fill(cat)
        before = cat.traits()
        rows = rows_from_summary(_summary(0.10, 0.2), _manifest("turntable-0", "r0", 0, "P-7"))
        cat.replace_traits("turntable-0", "r0", rows)
        cat.replace_traits("turntable-0", "r0", rows)
        assert cat.traits() == before
        assert len(cat.traits(plant_id="P-7", trait="height_above_rim_m")) == 5
        assert cat.counts()["done"] == 7


def _content(cat) -> list[dict]:
    return [{**r, "value": round(r["value"], 12) if r["value"] is not None else None} for r in cat.traits()]


def test_sqlite_and_postgresql_hold_the_same_content(tmp_path, postgres_url):
    with open_catalogue(f"sqlite:///{tmp_path / 'c.sqlite'}") as lite, open_catalogue(postgres_url) as pg:
        assert lite.version == pg.version == LATEST
        _fill(lite)
        _fill(pg)
        assert _content(lite) == _content(pg) and len(_content(pg)) > 20
        assert lite.counts() == pg.counts()
        assert [r["run_id"] for r in lite.runs()] == [r["run_id"] for r in pg.runs()]


def test_traits_cli_lists_exports_and_plots_a_plant_seen_in_five_runs(tmp_path, capsys, postgres_url):
    with open_catalogue(postgres_url) as cat:
        _fill(cat)
    capsys.readouterr()
    assert main(["traits", "--db", postgres_url, "list", "--plant", "P-7", "--trait", "canopy_cwsi"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert [round(x["value"], 3) for x in lines] == [0.2, 0.3, 0.4, 0.5, 0.6]
    assert main(["traits", "--db", postgres_url, "export", str(tmp_path / "t.parquet")]) == 0
    assert (
        main(["traits", "--db", postgres_url, "export", str(tmp_path / "t.csv"), "--rig", "turntable-2"]) == 0
    )
    import pyarrow.parquet as pq

    table = pq.read_table(tmp_path / "t.parquet")
    assert table.num_rows == len(cat_rows := table.to_pylist()) and {r["plant_id"] for r in cat_rows} == {
        "P-7",
        "P-8",
    }
    assert str(table.schema.field("trustworthy").type) == "bool"
    csv_lines = (tmp_path / "t.csv").read_text().splitlines()
    assert csv_lines[0].startswith("rig,run_id,pipeline") and all(
        ",turntable-2," in f",{x}" for x in csv_lines[1:]
    )
    capsys.readouterr()
    assert (
        main(["traits", "--db", postgres_url, "plot", "--out", str(tmp_path / "plots"), "--plant", "P-7"])
        == 0
    )
    png = tmp_path / "plots" / "plant_P-7.png"
    image = cv2.imread(str(png))
    assert image is not None and image.shape[0] > 500  # one panel per trait: height, volume, CWSI ...


@pytest.mark.parametrize(
    "argv",
    [
        [],
        ["--runs", "{tmp}", "list"],  # no catalogue there: nothing is created by reading
        ["--db", "mysql://x/y", "list"],
        ["--db", "postgresql://nobody@/nodb?host=/nonexistent", "list"],
        ["--db", "sqlite:///{tmp}/no/such/folder/c.sqlite", "list"],
        ["--db", "{tmp}/nan", "list"],  # a plain path that is no catalogue: not created by reading
        ["--runs", "{tmp}/missing", "list"],
        ["--runs", "{tmp}", "--db", "sqlite:///{tmp}/c.sqlite", "list"],
        ["--db", "sqlite:///{tmp}/c.sqlite", "list", "--plant", ""],
        ["--db", "sqlite:///{tmp}/c.sqlite", "list", "--plant", "a\nb"],
        ["--db", "sqlite:///{tmp}/c.sqlite", "export", "{tmp}/t.xlsx"],
        ["--db", "sqlite:///{tmp}/c.sqlite", "export", "{tmp}/missing/t.csv"],
        ["--db", "sqlite:///{tmp}/c.sqlite", "runs", "--state", "lost"],
        ["--db", "sqlite:///{tmp}/c.sqlite", "plot"],
        ["--db", "sqlite:///{tmp}/c.sqlite", "plot", "--out", "{tmp}/p", "--trait", "no_such_trait"],
    ],
)
def test_traits_cli_refuses_bad_input_with_one_line(tmp_path, capsys, argv):
    with open_catalogue(f"sqlite:///{tmp_path / 'c.sqlite'}") as cat:
        _fill(cat)
    files = sorted(p.name for p in tmp_path.iterdir())
    if argv[:2] == ["--runs", "{tmp}"] and len(argv) == 3:
        (tmp_path / "c.sqlite").rename(tmp_path / "elsewhere.sqlite")
        files = sorted(p.name for p in tmp_path.iterdir())
    argv = [a.replace("{tmp}", str(tmp_path)) for a in argv]
    assert main(["traits", *argv]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "error: " in err.strip().splitlines()[-1]
    assert sorted(p.name for p in tmp_path.iterdir()) == files  # nothing created
