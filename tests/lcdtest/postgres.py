"""A real, throw-away PostgreSQL server for the tests, from the machine's own binaries.

``PostgresServer.start()`` runs ``initdb`` on a temporary folder and ``pg_ctl start`` on a
free loopback port (unix sockets in the same folder, ``fsync`` on: the kill tests need
real durability). PostgreSQL refuses to run as root; as root, both run as the
``postgres`` user (``runuser -u postgres``, or ``LCD_TEST_PG_USER``), which owns the
folder. :func:`find_binaries` looks in ``$LCD_TEST_PG_BIN``, on PATH, then in
``/usr/lib/postgresql/<version>/bin``. :func:`unavailable` says why a server cannot be
started here (the tests skip with that message), or None.
"""

from __future__ import annotations

import glob
import os
import pwd
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

from .servers import free_port


def find_binaries() -> Path | None:
    """The folder holding initdb and pg_ctl, or None."""
    candidates = [os.environ.get("LCD_TEST_PG_BIN", "")]
    initdb = shutil.which("initdb")
    if initdb:
        candidates.append(str(Path(os.path.realpath(initdb)).parent))
    candidates += sorted(glob.glob("/usr/lib/postgresql/*/bin"), reverse=True)
    candidates += sorted(glob.glob("/usr/pgsql-*/bin"), reverse=True)
    for folder in filter(None, candidates):
        if (Path(folder) / "initdb").is_file() and (Path(folder) / "pg_ctl").is_file():
            return Path(folder)
    return None


def run_as() -> str | None:
    """The user to run the server as: None when not root, else ``LCD_TEST_PG_USER`` or ``postgres``."""
    if os.geteuid() != 0:
        return None
    return os.environ.get("LCD_TEST_PG_USER", "postgres")


def unavailable() -> str | None:
    """Why no test server can start here, or None."""
    try:
        import psycopg  # noqa: F401
    except ImportError:
        return "psycopg is not installed (the server extra: pip install -e '.[server]')"
    if find_binaries() is None:
        return "PostgreSQL server binaries (initdb, pg_ctl) not found on PATH, in $LCD_TEST_PG_BIN or /usr/lib/postgresql/*/bin"
    user = run_as()
    if user is not None:
        try:
            pwd.getpwnam(user)
        except KeyError:
            return f"running as root and there is no {user!r} user to run PostgreSQL as (it refuses root); set LCD_TEST_PG_USER"
        if shutil.which("runuser") is None:
            return "running as root without runuser to start PostgreSQL as another user"
    return None


class PostgresServer:
    """One PostgreSQL cluster in a temp folder: ``url(db)``, ``create_database(name)``, ``stop()``."""

    def __init__(self):
        self.bin = find_binaries()
        self.user = run_as()
        self.root = Path(tempfile.mkdtemp(prefix="lcd-pg-"))
        self.data = self.root / "data"
        self.port = free_port()
        self.log_path = self.root / "server.log"
        self.superuser = "lcd_test"

    def _cmd(self, *args: str) -> list[str]:
        cmd = [str(self.bin / args[0]), *args[1:]]
        return ["runuser", "-u", self.user, "--", *cmd] if self.user else cmd

    def _run(self, *args: str, timeout: float = 120.0) -> None:
        result = subprocess.run(self._cmd(*args), capture_output=True, text=True, timeout=timeout, cwd=self.root)
        if result.returncode != 0:
            raise RuntimeError(f"{' '.join(args[:2])} failed ({result.returncode}):\n{result.stdout}\n{result.stderr}\n{self.log()}")

    def start(self) -> "PostgresServer":
        if self.user:
            entry = pwd.getpwnam(self.user)
            os.chown(self.root, entry.pw_uid, entry.pw_gid)
        self._run("initdb", "-D", str(self.data), "-U", self.superuser, "--auth=trust", "--encoding=UTF8", "--no-instructions")
        self.resume()
        return self

    def halt(self) -> None:
        """Stop the server and keep its data (a database outage); ``resume()`` starts it again on the same port."""
        self._run("pg_ctl", "stop", "-D", str(self.data), "-m", "fast", "-w", "-t", "60")

    def resume(self) -> None:
        options = f"-p {self.port} -k {self.root} -c listen_addresses=127.0.0.1 -c max_connections=200 -c shared_buffers=32MB"
        self._run("pg_ctl", "start", "-D", str(self.data), "-w", "-t", "60", "-l", str(self.log_path), "-o", options)

    def url(self, db: str = "postgres") -> str:
        return f"postgresql://{self.superuser}@127.0.0.1:{self.port}/{db}"

    def create_database(self, name: str) -> str:
        """A new empty database; returns its URL."""
        import psycopg

        with psycopg.connect(self.url(), autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def stop(self) -> None:
        if self.data.exists():
            try:
                self._run("pg_ctl", "stop", "-D", str(self.data), "-m", "fast", "-w", "-t", "60")
            except (RuntimeError, subprocess.TimeoutExpired):
                self._run("pg_ctl", "stop", "-D", str(self.data), "-m", "immediate", "-w")
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            try:
                shutil.rmtree(self.root)
                return
            except OSError:
                time.sleep(0.2)


def bench_database(store: str | None, name: str) -> tuple[str, "PostgresServer | None"]:
    """A benchmark's database: ``store`` (a postgresql:// URL) as given, or a new one on a throw-away server started
    here, returned too so the caller stops it. SystemExit when none can start."""
    if store is not None:
        return store, None
    why = unavailable()
    if why:
        raise SystemExit(f"cannot start PostgreSQL: {why}; pass --store")
    server = PostgresServer().start()
    return server.create_database(name), server
