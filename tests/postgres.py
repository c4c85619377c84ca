"""A throwaway PostgreSQL server for the tests and benchmarks: its own cluster in a fresh temporary folder,
listening on 127.0.0.1 on a free port (and a unix socket in that folder), stopped and removed by `stop()`.

    server = PostgresServer.start()        # PostgresUnavailable (one line) when it cannot start
    url = server.create_database()         # a fresh, empty database: postgresql+psycopg://mvboot@127.0.0.1:P/t_1
    server.stop()

PostgreSQL refuses to run as root: as root, initdb and the server run as the `postgres` user (Debian's package
creates it) and the folder belongs to that user. The role `mvboot` (the cluster's superuser) connects without a
password from 127.0.0.1 and the socket; every other role must give a password (scram-sha-256), so a test can meet
a refused login: `PASSWORD_ROLE` with `PASSWORD`.
"""

from __future__ import annotations

import atexit
import glob
import itertools
import os
import pwd
import re
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path

ROLE = "mvboot"
PASSWORD_ROLE = "mvboot_pw"
PASSWORD = "not-the-password-of-anything"  # a throwaway role on a throwaway server
BINDIR_ENV = "MVBOOT_TEST_PG_BINDIR"
_TOOLS = ("initdb", "pg_ctl", "postgres")


class PostgresUnavailable(RuntimeError):
    """The test server could not be found or started; the message says why in one line."""


def _version(bindir: str) -> tuple[int, ...]:
    return tuple(int(x) for x in re.findall(r"\d+", Path(bindir).parent.name)) or (0,)


def find_bindir() -> Path:
    """The folder with initdb, pg_ctl and postgres: $MVBOOT_TEST_PG_BINDIR, else the PATH's, else the newest
    /usr/lib/postgresql/*/bin (Debian puts them there, off the PATH)."""
    env = os.environ.get(BINDIR_ENV)
    if env:
        candidates = [env]
    else:
        on_path = shutil.which("initdb")
        candidates = ([str(Path(on_path).parent)] if on_path else []) + sorted(
            glob.glob("/usr/lib/postgresql/*/bin"), key=_version, reverse=True)
    for d in candidates:
        if all(os.access(Path(d) / t, os.X_OK) for t in _TOOLS):
            return Path(d)
    where = f"${BINDIR_ENV}={env}" if env else "the PATH or /usr/lib/postgresql/*/bin"
    raise PostgresUnavailable(f"no PostgreSQL server programs (initdb, pg_ctl, postgres) in {where}; "
                              "install Debian's postgresql package (./run.sh test does)")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _last_line(text: str) -> str:
    lines = [x.strip() for x in text.splitlines() if x.strip()]
    return lines[-1] if lines else "no output"


class PostgresServer:
    """One running test cluster. Use `start()`; `stop()` ends it and removes its folder."""

    def __init__(self, bindir: Path, root: Path, port: int, as_user: list[str]):
        self.bindir, self.root, self.port, self._as_user = bindir, root, port, as_user
        self.data, self.sockets, self.log = root / "data", root / "sockets", root / "server.log"
        self._names = itertools.count(1)
        self._admin = None  # an autocommit connection to the `postgres` database (CREATE DATABASE)

    # -- lifecycle --------------------------------------------------------------------------------------------
    @classmethod
    def start(cls, durable: bool = False, max_connections: int = 300, timeout_s: float = 60.0) -> PostgresServer:
        """A new cluster, started and ready. `durable=False` turns fsync off (a throwaway server: faster tests);
        benchmarks that compare with SQLite's synchronous=FULL pass durable=True."""
        bindir = find_bindir()
        as_user = cls._run_as()
        root = Path(tempfile.mkdtemp(prefix="mvboot-pg-", dir=cls._temp_parent(as_user)))
        try:
            if as_user:
                pw = pwd.getpwnam("postgres")
                os.chown(root, pw.pw_uid, pw.pw_gid)
            server = cls(bindir, root, _free_port(), as_user)
            server._initdb()
            server._launch(durable, max_connections, timeout_s)
            server._add_password_role()
            atexit.register(server.stop)  # also when the session ends without its teardown
            return server
        except BaseException:
            cls._kill_leftover(root, bindir, as_user)
            shutil.rmtree(root, ignore_errors=True)
            raise

    @staticmethod
    def _temp_parent(as_user: list[str]) -> str:
        """The temporary folder, unless the `postgres` user cannot reach into it (a root-only $TMPDIR): /tmp."""
        base = Path(tempfile.gettempdir()).resolve()
        if as_user and not all(os.stat(p).st_mode & 0o001 for p in (base, *base.parents)):
            return "/tmp"
        return str(base)

    @staticmethod
    def _run_as() -> list[str]:
        """The prefix that runs a program as `postgres` when we are root (PostgreSQL refuses root)."""
        if os.geteuid() != 0:
            return []
        try:
            pwd.getpwnam("postgres")
        except KeyError:
            raise PostgresUnavailable("running as root, and there is no 'postgres' user to run the test server "
                                      "as (Debian's postgresql package creates it)") from None
        runuser = shutil.which("runuser")
        if runuser is None:
            raise PostgresUnavailable("running as root, and runuser (util-linux) is missing: cannot start the "
                                      "test server as the 'postgres' user")
        return [runuser, "-u", "postgres", "--"]

    def _run(self, tool: str, *args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
        cmd = [*self._as_user, str(self.bindir / tool), *args]
        try:
            proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s, cwd=self.root)
        except subprocess.TimeoutExpired:
            raise PostgresUnavailable(f"{tool} did not finish within {timeout_s:g} s") from None
        if proc.returncode != 0:
            raise PostgresUnavailable(f"{tool} failed (exit {proc.returncode}): "
                                      f"{_last_line(proc.stderr or proc.stdout)}")
        return proc

    def _initdb(self) -> None:
        self._run("initdb", "-D", str(self.data), "-U", ROLE, "--auth=trust", "--encoding=UTF8", "--locale=C",
                  "--no-sync", "--no-instructions")
        # only `mvboot` is trusted; any other role needs its password (a refused login is testable)
        (self.data / "pg_hba.conf").write_text(
            f"local all {ROLE} trust\nhost all {ROLE} 127.0.0.1/32 trust\n"
            "local all all scram-sha-256\nhost all all 127.0.0.1/32 scram-sha-256\n")
        if self._as_user:
            shutil.chown(self.data / "pg_hba.conf", "postgres", "postgres")
        self.sockets.mkdir()
        if self._as_user:
            shutil.chown(self.sockets, "postgres", "postgres")

    def _launch(self, durable: bool, max_connections: int, timeout_s: float) -> None:
        opts = [f"-p {self.port}", "-c listen_addresses=127.0.0.1", f"-c unix_socket_directories={self.sockets}",
                f"-c max_connections={max_connections}", "-c shared_buffers=64MB"]
        if not durable:
            opts += ["-c fsync=off", "-c synchronous_commit=off", "-c full_page_writes=off"]
        try:
            self._run("pg_ctl", "start", "-D", str(self.data), "-l", str(self.log), "-w", "-t", str(int(timeout_s)),
                      "-o", " ".join(opts), timeout_s=timeout_s + 10)
        except PostgresUnavailable as exc:
            log = self.log.read_text(errors="replace") if self.log.exists() else ""
            raise PostgresUnavailable(f"{exc}; server log: {_last_line(log)}") from None

    def _add_password_role(self) -> None:
        with self._connect("postgres") as conn:
            conn.execute(f"CREATE ROLE {PASSWORD_ROLE} LOGIN PASSWORD '{PASSWORD}'")

    @staticmethod
    def _kill_leftover(root: Path, bindir: Path, as_user: list[str]) -> None:
        if (root / "data" / "postmaster.pid").exists():
            subprocess.run([*as_user, str(bindir / "pg_ctl"), "stop", "-D", str(root / "data"), "-m", "immediate"],
                           capture_output=True, timeout=60)

    def stop(self) -> None:
        """Stop the server (immediately: nothing in it is kept) and remove its folder."""
        if self._admin is not None:
            self._admin.close()
            self._admin = None
        self._kill_leftover(self.root, self.bindir, self._as_user)
        shutil.rmtree(self.root, ignore_errors=True)

    # -- databases ---------------------------------------------------------------------------------------------
    def url(self, database: str, role: str = ROLE, password: str | None = None, port: int | None = None) -> str:
        """The SQLAlchemy URL of `database` on this server (psycopg 3), over TCP on 127.0.0.1."""
        auth = role if password is None else f"{role}:{password}"
        return f"postgresql+psycopg://{auth}@127.0.0.1:{port or self.port}/{database}"

    def _connect(self, database: str):
        import psycopg

        return psycopg.connect(host="127.0.0.1", port=self.port, user=ROLE, dbname=database, autocommit=True)

    def create_database(self, prefix: str = "t") -> str:
        """A new, empty database (a copy of template1: a few ms); its URL."""
        if self._admin is None:
            self._admin = self._connect("postgres")
        name = f"{prefix}_{next(self._names)}"
        self._admin.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)


def table_rows(url: str) -> dict[str, int]:
    """{table: row count} of every table in the database at `url`, on either backend (a second connection,
    not the store's)."""
    from sqlalchemy import create_engine, func, inspect, select, table

    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            names = inspect(conn).get_table_names()
            return {n: int(conn.scalar(select(func.count()).select_from(table(n)))) for n in names}
    finally:
        engine.dispose()
