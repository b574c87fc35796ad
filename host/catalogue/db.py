"""Connections to the catalogue's two databases through plain DB-API (sqlite3, psycopg 3).

Why not SQLAlchemy: the catalogue is three tables and a dozen statements that both databases accept as
written; the only differences are the parameter style (``?`` vs ``%s``) and two column types, which this
module translates. One dependency (psycopg, only for PostgreSQL) instead of an ORM stack, and the SQL a
database administrator reads in the migrations is the SQL that runs.
"""

from __future__ import annotations

import re
import sqlite3
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import urlparse

from agent.errors import StorageError

CONNECT_TIMEOUT_S = 10.0
# column types written in the migrations as {float}/{bool}/{bigint}: each dialect's own name
_TYPES = {
    "sqlite": {"float": "REAL", "bool": "INTEGER", "bigint": "INTEGER"},
    "postgresql": {"float": "DOUBLE PRECISION", "bool": "BOOLEAN", "bigint": "BIGINT"},
}


@dataclass
class Database:
    """One open connection and its dialect; statements use ``?`` placeholders in both dialects."""

    url: str
    dialect: str  # "sqlite" or "postgresql"
    conn: Any

    def ddl(self, statement: str) -> str:
        return statement.format(**_TYPES[self.dialect])

    def _sql(self, statement: str) -> str:
        return statement.replace("?", "%s") if self.dialect == "postgresql" else statement

    def execute(self, statement: str, params: Sequence[Any] = ()) -> Any:
        cur = self.conn.cursor()
        cur.execute(self._sql(statement), tuple(params))
        return cur

    def executemany(self, statement: str, rows: Iterable[Sequence[Any]]) -> None:
        cur = self.conn.cursor()
        cur.executemany(self._sql(statement), [tuple(r) for r in rows])

    def query(self, statement: str, params: Sequence[Any] = ()) -> list[dict[str, Any]]:
        cur = self.execute(statement, params)
        names = [d[0] for d in cur.description]
        return [dict(zip(names, row, strict=True)) for row in cur.fetchall()]

    def commit(self) -> None:
        self.conn.commit()

    def rollback(self) -> None:
        self.conn.rollback()

    def close(self) -> None:
        self.conn.close()


def describe(url: str) -> str:
    """The URL without its password, for logs and errors."""
    return re.sub(r"//([^:/@]+):[^@]*@", r"//\1:***@", url)


def connect(url: str) -> Database:
    """``sqlite:///path`` (or a plain path) or ``postgresql://user@host/db`` (also ``?host=/socket/dir``)."""
    if url.startswith(("postgresql://", "postgres://")):
        return _connect_postgresql(url)
    path = Path(url[len("sqlite:///") :] if url.startswith("sqlite:///") else url)
    if "://" in url and not url.startswith("sqlite:///"):
        raise StorageError(
            f"catalogue {describe(url)}: unknown database (sqlite:///PATH or postgresql://...)"
        )
    if not path.parent.is_dir():
        raise StorageError(f"catalogue {path}: folder {path.parent} does not exist")
    try:
        # autocommit off (isolation_level=None would commit per statement): one transaction per run
        conn = sqlite3.connect(str(path), timeout=CONNECT_TIMEOUT_S)
        conn.execute("PRAGMA foreign_keys = ON")
        conn.execute("PRAGMA journal_mode = WAL")  # readers (traits CLI) do not block the serving writer
    except sqlite3.Error as exc:
        raise StorageError(f"catalogue {path}: cannot open ({exc})") from None
    return Database(url=f"sqlite:///{path}", dialect="sqlite", conn=conn)


def _connect_postgresql(url: str) -> Database:
    try:
        import psycopg
    except ImportError:
        raise StorageError("catalogue: PostgreSQL needs psycopg (pip install 'psycopg[binary]')") from None
    if not urlparse(url).path.strip("/"):
        raise StorageError(f"catalogue {describe(url)}: the URL names no database")
    try:
        conn = psycopg.connect(url, connect_timeout=int(CONNECT_TIMEOUT_S))
    except psycopg.Error as exc:
        raise StorageError(
            f"catalogue {describe(url)}: cannot connect ({' '.join(str(exc).split())})"
        ) from None
    return Database(url=url, dialect="postgresql", conn=conn)


def database_errors() -> tuple[type[BaseException], ...]:
    """The driver exceptions a catalogue operation can raise (turned into StorageError by callers)."""
    errors: list[type[BaseException]] = [sqlite3.Error]
    try:
        import psycopg

        errors.append(psycopg.Error)
    except ImportError:
        pass
    return tuple(errors)
