"""``python -m host traits``: list, export (CSV, Parquet) and plot the trait catalogue.

python -m host traits --runs RUNS list [--plant P] [--trait T] [--rig R]
python -m host traits --db postgresql://... export traits.parquet
python -m host traits --runs RUNS plot --out plots/ [--plant P] [--trait T ...]
python -m host traits --runs RUNS runs [--state failed]
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

from agent.errors import StorageError
from host.catalogue.rows import COLUMNS
from host.catalogue.store import STATES, Catalogue, default_db_url, open_catalogue


def name_arg(text: str) -> str:
    """A plant id, trait or rig name: printable, one line, at most 200 characters."""
    if not text or len(text) > 200 or not text.isprintable():
        raise argparse.ArgumentTypeError(f"{text[:40]!r}: expected a printable name of 1-200 characters")
    return text


def add_db_arguments(parser: argparse.ArgumentParser) -> None:
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--db", default=None, help="sqlite:///PATH or postgresql://USER@HOST/DB")
    where.add_argument("--runs", type=Path, default=None, help="the runs folder (its catalogue.sqlite)")


def db_url_of(args: argparse.Namespace, create: bool) -> str:
    """The URL the arguments name; reading never creates an SQLite file that is not there."""
    if args.db:
        url = args.db
    else:
        if not args.runs.is_dir():
            raise StorageError(f"{args.runs}: not a folder of recorded runs")
        url = default_db_url(args.runs)
    # an SQLite file, named as sqlite:///PATH or as a plain path (host.catalogue.db takes both)
    sqlite_path = url[len("sqlite:///") :] if url.startswith("sqlite:///") else None if "://" in url else url
    if not create and sqlite_path is not None and not Path(sqlite_path).is_file():
        raise StorageError(f"no catalogue at {sqlite_path} (python -m host serve makes it)")
    return url


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m host traits", description=__doc__.split("\n")[0])
    add_db_arguments(parser)
    sub = parser.add_subparsers(dest="action", required=True)
    filters = argparse.ArgumentParser(add_help=False)
    filters.add_argument("--plant", type=name_arg, default=None, help="one plant id")
    filters.add_argument("--trait", type=name_arg, default=None, help="one trait")
    filters.add_argument("--rig", type=name_arg, default=None, help="one rig")
    sub.add_parser("list", parents=[filters], help="print trait rows (JSON lines)")
    p = sub.add_parser("export", parents=[filters], help="write trait rows to a .csv or .parquet file")
    p.add_argument("out", type=Path)
    p = sub.add_parser("plot", help="one PNG per plant: its traits over time")
    p.add_argument("--out", type=Path, required=True, help="folder for plant_<id>.png")
    p.add_argument("--plant", type=name_arg, default=None)
    p.add_argument("--trait", type=name_arg, action="append", default=None, help="trait to plot (repeatable)")
    p = sub.add_parser("runs", help="the catalogued runs and their processing state")
    p.add_argument("--state", choices=STATES, default=None)
    return parser


def export_rows(rows: list[dict], out: Path) -> Path:
    """CSV or Parquet by the file's suffix, written beside and renamed (never a half file)."""
    suffix = out.suffix.lower()
    if suffix not in (".csv", ".parquet"):
        raise StorageError(f"{out}: export writes .csv or .parquet")
    if not out.parent.is_dir():
        raise StorageError(f"{out}: folder {out.parent} does not exist")
    tmp = out.with_name(out.name + ".tmp")
    if suffix == ".csv":
        with open(tmp, "w", newline="", encoding="utf-8") as fh:
            writer = csv.DictWriter(fh, fieldnames=COLUMNS)
            writer.writeheader()
            writer.writerows(rows)
    else:
        import pyarrow as pa
        import pyarrow.parquet as pq

        types = {"value": pa.float64(), "trustworthy": pa.bool_()}
        schema = pa.schema([(c, types.get(c, pa.string())) for c in COLUMNS])
        pq.write_table(pa.Table.from_pylist(rows, schema=schema), tmp)
    tmp.replace(out)
    return out


def _act(args: argparse.Namespace, cat: Catalogue) -> int:
    if args.action == "runs":
        for run in cat.runs(args.state):
            print(json.dumps(run, default=str))
        print(json.dumps({"facility": cat.counts()}), file=sys.stderr)
        return 0
    if args.action == "plot":
        from host.catalogue.plot import DEFAULT_TRAITS, plot_plants

        traits = tuple(args.trait) if args.trait else DEFAULT_TRAITS
        rows = cat.traits(plant_id=args.plant)
        paths = plot_plants(rows, args.out, traits)
        if not paths:
            raise StorageError(f"no plant with an id and a value of {', '.join(traits)} in the catalogue")
        for path in paths:
            print(json.dumps({"plot": str(path)}))
        return 0
    rows = cat.traits(plant_id=args.plant, trait=args.trait, rig=args.rig)
    if args.action == "export":
        print(json.dumps({"exported": str(export_rows(rows, args.out)), "rows": len(rows)}))
        return 0
    for row in rows:
        print(json.dumps(row))
    return 0


def main_traits(argv: list[str]) -> int:
    args = _parser().parse_args(argv)
    with open_catalogue(db_url_of(args, create=False)) as cat:
        return _act(args, cat)
