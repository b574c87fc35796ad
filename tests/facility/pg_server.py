"""A throwaway PostgreSQL server for tests: initdb + pg_ctl on a temp folder, a unix socket only.

PostgreSQL refuses to run as root, so under root the server runs as the ``postgres`` system user (made
by Debian's package) through ``runuser``. ``find_binaries`` says why when it cannot run one.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import subprocess
from pathlib import Path

TIMEOUT_S = 60


def find_binaries() -> tuple[Path | None, str]:
    """(folder holding initdb and pg_ctl, "") or (None, why not)."""
    found = shutil.which("initdb") and shutil.which("pg_ctl")
    folders = [Path(shutil.which("initdb")).resolve().parent] if found else []
    folders += [Path(p) for p in sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True)]
    for folder in folders:
        if (folder / "initdb").exists() and (folder / "pg_ctl").exists():
            if os.geteuid() == 0 and not _has_user("postgres"):
                return None, "running as root and no 'postgres' user to run the server as"
            return folder, ""
    return None, "PostgreSQL binaries (initdb, pg_ctl) not installed: apt-get install postgresql"


def _has_user(name: str) -> bool:
    try:
        pwd.getpwnam(name)
        return True
    except KeyError:
        return False


class PostgresServer:
    def __init__(self, root: Path, bindir: Path):
        self.root, self.bindir = Path(root), bindir
        self.data, self.socket = self.root / "data", self.root / "sock"
        self.user = "phenorig"

    def _run(self, *args: str) -> None:
        cmd = [str(self.bindir / args[0]), *args[1:]]
        if os.geteuid() == 0:
            cmd = ["runuser", "-u", "postgres", "--", *cmd]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=TIMEOUT_S)
        if out.returncode != 0:
            raise RuntimeError(f"{args[0]} failed: {out.stderr.strip() or out.stdout.strip()}")

    def start(self) -> str:
        self.root.mkdir(parents=True, exist_ok=True)
        self.socket.mkdir(exist_ok=True)
        if os.geteuid() == 0:
            pg = pwd.getpwnam("postgres")
            for p in (self.root, self.socket):
                os.chown(p, pg.pw_uid, pg.pw_gid)
        self._run("initdb", "-D", str(self.data), "-U", self.user, "--auth=trust", "-E", "UTF8", "--no-sync")
        options = f"-k {self.socket} -c listen_addresses='' -c fsync=off -c shared_buffers=16MB"
        log = self.root / "server.log"
        self._run("pg_ctl", "-D", str(self.data), "-l", str(log), "-o", options, "-w", "-t", "30", "start")
        return self.url("postgres")

    def create_database(self, name: str) -> str:
        import psycopg

        with psycopg.connect(self.url("postgres"), autocommit=True, connect_timeout=10) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)

    def url(self, database: str) -> str:
        return f"postgresql://{self.user}@/{database}?host={self.socket}"

    def stop(self) -> None:
        try:
            self._run("pg_ctl", "-D", str(self.data), "-m", "immediate", "-w", "-t", "30", "stop")
        except (RuntimeError, subprocess.TimeoutExpired):
            pass
