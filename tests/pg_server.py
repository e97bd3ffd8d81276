"""A throwaway PostgreSQL server for the tests: ``initdb`` into a temporary folder, ``pg_ctl`` on a
free loopback port (127.0.0.1 only), stopped afterwards, also when a test fails.

``initdb`` refuses to run as root: the tests then run the server as the unprivileged ``postgres``
user (``runuser -u postgres --``), who owns the temporary folder. Where no server binaries exist the
tests that need one skip, saying what to install.
"""

from __future__ import annotations

import glob
import os
import pwd
import secrets
import shutil
import socket
import subprocess
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

INSTALL = (
    "PostgreSQL server binaries (initdb, pg_ctl) not found: install PostgreSQL 15 "
    "(Debian/Ubuntu: apt-get install postgresql) or set PG_BINDIR to the folder that holds them"
)


def bindir() -> Path | None:
    """The folder of ``initdb`` and ``pg_ctl``: ``$PG_BINDIR``, ``pg_config --bindir``, PATH, or
    ``/usr/lib/postgresql/*/bin`` (newest first)."""
    candidates = [os.environ.get("PG_BINDIR", "")]
    if shutil.which("pg_config"):
        out = subprocess.run(["pg_config", "--bindir"], capture_output=True, text=True, check=False)
        candidates.append(out.stdout.strip())
    if shutil.which("initdb"):
        candidates.append(str(Path(shutil.which("initdb")).parent))
    candidates += sorted(
        glob.glob("/usr/lib/postgresql/*/bin"), key=lambda p: int(Path(p).parent.name), reverse=True
    )
    for c in candidates:
        if c and (Path(c) / "initdb").is_file() and (Path(c) / "pg_ctl").is_file():
            return Path(c)
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    """A running server; :meth:`database` makes a fresh database and gives its URL."""

    def __init__(self, port: int, user: str, password: str):
        self.port, self.user, self.password = port, user, password

    def url(self, name: str = "postgres") -> str:
        return f"postgresql://{self.user}:{self.password}@127.0.0.1:{self.port}/{name}"

    def database(self) -> str:
        import psycopg

        name = "t_" + secrets.token_hex(6)
        with psycopg.connect(self.url(), autocommit=True) as conn:
            conn.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)


@contextmanager
def running_server() -> Iterator[Server]:
    """Start a server (raises ``LookupError`` with :data:`INSTALL` if there are no binaries)."""
    found = bindir()
    if found is None:
        raise LookupError(INSTALL)
    as_user: list[str] = []
    root = Path(tempfile.mkdtemp(prefix="ballbeam-pg-"))
    if os.geteuid() == 0:  # initdb refuses root: the image's unprivileged postgres user runs it
        try:
            pw = pwd.getpwnam("postgres")
        except KeyError:
            shutil.rmtree(root)
            raise LookupError(
                "running as root and there is no 'postgres' user to run the server as"
            ) from None
        os.chown(root, pw.pw_uid, pw.pw_gid)
        as_user = ["runuser", "-u", "postgres", "--"]
    data, log = root / "data", root / "server.log"
    password = secrets.token_hex(8)
    pwfile = root / "pw"
    pwfile.write_text(password + "\n")
    if as_user:
        os.chown(pwfile, pw.pw_uid, pw.pw_gid)
    port = _free_port()
    started = False
    try:
        subprocess.run(
            [*as_user, str(found / "initdb"), "-D", str(data), "-U", "ballbeam", f"--pwfile={pwfile}",
             "--auth=scram-sha-256", "-E", "UTF8", "--no-sync"],
            check=True, capture_output=True, text=True,
        )  # fmt: skip
        options = (
            f"-p {port} -h 127.0.0.1 -k {root} -c fsync=off -c full_page_writes=off -c synchronous_commit=off"
        )
        started = True
        subprocess.run(
            [*as_user, str(found / "pg_ctl"), "-D", str(data), "-l", str(log), "-w", "-t", "60", "-o", options, "start"],
            check=True, capture_output=True, text=True,
        )  # fmt: skip
        yield Server(port, "ballbeam", password)
    except subprocess.CalledProcessError as exc:
        tail = log.read_text()[-2000:] if log.exists() else ""
        raise RuntimeError(f"{exc.cmd[len(as_user)]} failed: {exc.stderr}{tail}") from None
    finally:
        if started:
            subprocess.run(
                [*as_user, str(found / "pg_ctl"), "-D", str(data), "-m", "immediate", "-w", "stop"],
                capture_output=True, check=False,
            )  # fmt: skip
        shutil.rmtree(root, ignore_errors=True)
