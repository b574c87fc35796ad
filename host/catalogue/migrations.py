"""The catalogue's schema as numbered migration steps, applied in order inside one transaction each.

``schema_version`` holds one row per applied step. Opening a catalogue applies the missing steps; a
database newer than this code (a step number we do not know) is refused rather than written to. Column
types ``{float}``, ``{bool}`` and ``{bigint}`` are filled in per dialect (host.catalogue.db). Times are
ISO-8601 UTC text (``2026-12-17T09:00:00.000000Z``): one representation in both databases that sorts
as it reads.
"""

from __future__ import annotations

import datetime as dt
from dataclasses import dataclass

import structlog

from agent.errors import StorageError
from host.catalogue.db import Database, database_errors, describe

log = structlog.get_logger("phenorig.catalogue")


@dataclass(frozen=True)
class Migration:
    version: int
    description: str
    statements: tuple[str, ...]


MIGRATIONS: tuple[Migration, ...] = (
    Migration(
        1,
        "runs and their traits",
        (
            """CREATE TABLE runs (
                rig TEXT NOT NULL,
                run_id TEXT NOT NULL,
                plant_id TEXT,
                time_utc TEXT NOT NULL,
                plan TEXT,
                path TEXT NOT NULL,
                fingerprint TEXT NOT NULL,
                state TEXT NOT NULL,
                error TEXT,
                attempts INTEGER NOT NULL DEFAULT 0,
                updated_utc TEXT NOT NULL,
                PRIMARY KEY (rig, run_id)
            )""",
            """CREATE TABLE traits (
                rig TEXT NOT NULL,
                run_id TEXT NOT NULL,
                pipeline TEXT NOT NULL,
                item TEXT NOT NULL,
                trait TEXT NOT NULL,
                plant_id TEXT,
                time_utc TEXT NOT NULL,
                plan TEXT,
                value {float},
                unit TEXT NOT NULL,
                trustworthy {bool} NOT NULL,
                quality TEXT NOT NULL,
                PRIMARY KEY (rig, run_id, pipeline, item, trait),
                FOREIGN KEY (rig, run_id) REFERENCES runs (rig, run_id) ON DELETE CASCADE
            )""",
            "CREATE INDEX traits_by_plant ON traits (plant_id, trait, time_utc)",
            "CREATE INDEX runs_by_state ON runs (state)",
        ),
    ),
    Migration(
        2,
        "processing time and worker of each run",
        (
            "ALTER TABLE runs ADD COLUMN seconds {float}",
            "ALTER TABLE runs ADD COLUMN worker TEXT",
        ),
    ),
)

LATEST = MIGRATIONS[-1].version


def now_utc() -> str:
    return dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def current_version(db: Database) -> int:
    db.execute(
        "CREATE TABLE IF NOT EXISTS schema_version "
        "(version INTEGER PRIMARY KEY, description TEXT NOT NULL, applied_utc TEXT NOT NULL)"
    )
    db.commit()
    rows = db.query("SELECT MAX(version) AS v FROM schema_version")
    return int(rows[0]["v"] or 0)


def migrate(db: Database, target: int = LATEST) -> int:
    """Apply the steps after the database's version up to ``target``; returns the version reached."""
    errors = database_errors()
    try:
        version = current_version(db)
    except errors as exc:
        raise StorageError(f"catalogue {describe(db.url)}: cannot read its schema version ({exc})") from None
    if version > LATEST:
        raise StorageError(
            f"catalogue {describe(db.url)}: schema version {version} is newer than this program's "
            f"({LATEST}); upgrade phenorig before writing to it"
        )
    for step in MIGRATIONS:
        if version < step.version <= target:
            try:
                for statement in step.statements:
                    db.execute(db.ddl(statement))
                db.execute(
                    "INSERT INTO schema_version (version, description, applied_utc) VALUES (?, ?, ?)",
                    (step.version, step.description, now_utc()),
                )
                db.commit()
            except errors as exc:
                db.rollback()
                raise StorageError(
                    f"catalogue {describe(db.url)}: migration {step.version} ({step.description}) failed: {exc}"
                ) from None
            log.info("catalogue migrated", db=describe(db.url), version=step.version, step=step.description)
            version = step.version
    return version
