"""The Catalogue: runs (with their processing state) and trait rows, written idempotently.

A run's traits are replaced in one transaction (delete the run's rows, insert the new ones, update its
state): a run processed twice, or retried after a worker was killed, holds its rows once.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import structlog

from agent.errors import StorageError
from host.catalogue.db import Database, connect, database_errors, describe
from host.catalogue.migrations import migrate, now_utc
from host.catalogue.rows import COLUMNS, TraitRow

log = structlog.get_logger("phenorig.catalogue")

DEFAULT_FILE = "catalogue.sqlite"
STATES = ("queued", "running", "done", "failed")


def default_db_url(runs_root: str | Path) -> str:
    """SQLite in a file beside the runs: the catalogue travels with the data it describes."""
    return f"sqlite:///{Path(runs_root) / DEFAULT_FILE}"


class Catalogue:
    """One connection; not shared between threads (the facility's one writer is the serve loop)."""

    def __init__(self, db: Database):
        self.db = db
        self.url = describe(db.url)
        self.version = migrate(db)

    def close(self) -> None:
        self.db.close()

    def __enter__(self) -> Catalogue:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _write(self, what: str, fn) -> Any:
        try:
            out = fn()
            self.db.commit()
            return out
        except database_errors() as exc:
            self.db.rollback()
            raise StorageError(
                f"catalogue {self.url}: {what} failed ({' '.join(str(exc).split())})"
            ) from None

    # -- runs ----------------------------------------------------------------------------------
    def upsert_run(self, run: dict[str, Any]) -> None:
        """Add or refresh a run (rig, run_id, path, fingerprint, time_utc, plan, plant_id) as queued when
        it is new or its content changed; a known, unchanged run keeps its state."""

        def go() -> None:
            old = self.db.query(
                "SELECT fingerprint FROM runs WHERE rig = ? AND run_id = ?", (run["rig"], run["run_id"])
            )
            if old and old[0]["fingerprint"] == run["fingerprint"]:
                self.db.execute(
                    "UPDATE runs SET path = ? WHERE rig = ? AND run_id = ?",
                    (run["path"], run["rig"], run["run_id"]),
                )
                return
            self.db.execute("DELETE FROM runs WHERE rig = ? AND run_id = ?", (run["rig"], run["run_id"]))
            self.db.execute(
                "INSERT INTO runs (rig, run_id, plant_id, time_utc, plan, path, fingerprint, state, attempts,"
                " updated_utc) VALUES (?, ?, ?, ?, ?, ?, ?, 'queued', 0, ?)",
                (
                    run["rig"],
                    run["run_id"],
                    run.get("plant_id"),
                    run["time_utc"],
                    run.get("plan"),
                    run["path"],
                    run["fingerprint"],
                    now_utc(),
                ),
            )

        self._write(f"recording run {run['rig']}/{run['run_id']}", go)

    def set_state(self, rig: str, run_id: str, state: str, error: str | None = None, **extra: Any) -> None:
        if state not in STATES:
            raise ValueError(f"run state {state!r}: expected one of {', '.join(STATES)}")
        sets, params = ["state = ?", "error = ?", "updated_utc = ?"], [state, error, now_utc()]
        if state == "running":
            sets.append("attempts = attempts + 1")
        for column in ("seconds", "worker"):
            if column in extra:
                sets.append(f"{column} = ?")
                params.append(extra[column])
        self._write(
            f"setting {rig}/{run_id} {state}",
            lambda: self.db.execute(
                f"UPDATE runs SET {', '.join(sets)} WHERE rig = ? AND run_id = ?", (*params, rig, run_id)
            ),
        )

    def runs(self, state: str | None = None) -> list[dict[str, Any]]:
        where, params = ("WHERE state = ?", (state,)) if state else ("", ())
        return self.db.query(f"SELECT * FROM runs {where} ORDER BY time_utc, rig, run_id", params)

    def counts(self) -> dict[str, int]:
        got = {
            r["state"]: int(r["n"])
            for r in self.db.query("SELECT state, COUNT(*) AS n FROM runs GROUP BY state")
        }
        return {s: got.get(s, 0) for s in STATES}

    def requeue(self, state: str = "failed", runs: Iterable[tuple[str, str]] | None = None) -> int:
        """Queue failed runs again (all, or the (rig, run_id) given); returns how many."""
        keys = list(runs) if runs is not None else [(r["rig"], r["run_id"]) for r in self.runs(state)]

        def go() -> int:
            for rig, run_id in keys:
                self.db.execute(
                    "UPDATE runs SET state = 'queued', updated_utc = ? WHERE rig = ? AND run_id = ?",
                    (now_utc(), rig, run_id),
                )
            return len(keys)

        return self._write("re-queueing runs", go)

    # -- traits --------------------------------------------------------------------------------
    def replace_traits(self, rig: str, run_id: str, rows: list[TraitRow], **done: Any) -> int:
        """The run's rows become exactly ``rows`` and the run is marked done, in one transaction."""
        if any((r.rig, r.run_id) != (rig, run_id) for r in rows):
            raise ValueError(f"trait rows of another run given for {rig}/{run_id}")

        def go() -> int:
            self.db.execute("DELETE FROM traits WHERE rig = ? AND run_id = ?", (rig, run_id))
            placeholders = ", ".join("?" for _ in COLUMNS)
            self.db.executemany(
                f"INSERT INTO traits ({', '.join(COLUMNS)}) VALUES ({placeholders})",
                [self._row_params(r) for r in rows],
            )
            self.db.execute(
                "UPDATE runs SET state = 'done', error = NULL, updated_utc = ?, seconds = ?, worker = ?"
                " WHERE rig = ? AND run_id = ?",
                (now_utc(), done.get("seconds"), done.get("worker"), rig, run_id),
            )
            return len(rows)

        n = self._write(f"storing the traits of {rig}/{run_id}", go)
        log.info("traits catalogued", db=self.url, rig=rig, run=run_id, rows=n)
        return n

    def _row_params(self, row: TraitRow) -> tuple[Any, ...]:
        values = list(row.as_tuple())
        if self.db.dialect == "sqlite":
            values[COLUMNS.index("trustworthy")] = int(row.trustworthy)
        return tuple(values)

    def traits(
        self, plant_id: str | None = None, trait: str | None = None, rig: str | None = None
    ) -> list[dict[str, Any]]:
        """Trait rows (optionally of one plant / trait / rig) in capture-time order."""
        where, params = [], []
        for column, value in (("plant_id", plant_id), ("trait", trait), ("rig", rig)):
            if value is not None:
                where.append(f"{column} = ?")
                params.append(value)
        clause = f"WHERE {' AND '.join(where)}" if where else ""
        rows = self.db.query(
            f"SELECT {', '.join(COLUMNS)} FROM traits {clause} "
            "ORDER BY time_utc, rig, run_id, pipeline, item, trait",
            params,
        )
        for r in rows:
            r["trustworthy"] = bool(r["trustworthy"])
        return rows


def open_catalogue(url: str) -> Catalogue:
    """Open (creating and migrating) the catalogue at ``url``."""
    db = connect(url)
    try:
        return Catalogue(db)
    except BaseException:
        db.close()
        raise
