"""A throwaway PostgreSQL server for the tests marked `postgres`.

`PostgresServer.start()` finds Debian's server binaries (/usr/lib/postgresql/<version>/bin; as
root it installs Debian's `postgresql` package with apt-get when they are missing), makes a
cluster in a new temporary directory and starts it on 127.0.0.1 with a free port. PostgreSQL
refuses to run as root, so as root the cluster belongs to, and runs as, the unprivileged
`postgres` system user (the package creates it; created here if absent). Authentication is
`trust` on loopback only; durability is off (fsync), since the cluster lives for one session.
Anything that stops the server from being had raises Unavailable with one line saying why.
"""
from __future__ import annotations

import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import time
from pathlib import Path

BIN_GLOB = "/usr/lib/postgresql/*/bin"
RUN_AS = "postgres"
SUPERUSER = "postgres"
APT_TIMEOUT_S = 600
START_TIMEOUT_S = 60
START_ATTEMPTS = 3          # a free port can be taken by another process before the server binds it


class Unavailable(RuntimeError):
    """No PostgreSQL server can be had on this machine (the message says why, in one line)."""


def find_bin_dir() -> Path | None:
    """The bin directory of the newest Debian PostgreSQL with initdb and pg_ctl, else None."""
    dirs = [Path(d) for d in glob.glob(BIN_GLOB) if (Path(d) / "initdb").is_file() and (Path(d) / "pg_ctl").is_file()]
    # the version is the directory name: 15 sorts below 16, and 9.6 below 10
    return max(dirs, key=lambda d: [int(part) for part in d.parent.name.split(".") if part.isdigit()], default=None)


def install_with_apt() -> None:
    if os.geteuid() != 0 or shutil.which("apt-get") is None:
        raise Unavailable(f"no PostgreSQL server binaries under {BIN_GLOB} and no way to install Debian's "
                          "`postgresql` package (needs root and apt-get)")
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    install = ["apt-get", "install", "-y", "-q", "--no-install-recommends", "postgresql"]
    try:
        if subprocess.run(install, env=env, capture_output=True, timeout=APT_TIMEOUT_S).returncode != 0:
            # a fresh container has no package lists yet
            subprocess.run(["apt-get", "update", "-q"], env=env, capture_output=True, timeout=APT_TIMEOUT_S)
            result = subprocess.run(install, env=env, capture_output=True, text=True, timeout=APT_TIMEOUT_S)
            if result.returncode != 0:
                last = (result.stderr.strip().splitlines() or ["no output"])[-1]
                raise Unavailable(f"apt-get install postgresql failed: {last}")
    except subprocess.TimeoutExpired:
        raise Unavailable(f"apt-get install postgresql took longer than {APT_TIMEOUT_S} s") from None


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


class PostgresServer:
    def __init__(self, bin_dir: Path, root: Path, run_as: str | None) -> None:
        self.bin_dir, self.root, self.run_as = bin_dir, root, run_as
        self.data = root / "data"
        self.port: int | None = None

    @classmethod
    def start(cls) -> PostgresServer:
        bin_dir = find_bin_dir()
        if bin_dir is None:
            install_with_apt()
            bin_dir = find_bin_dir()
            if bin_dir is None:
                raise Unavailable(f"Debian's `postgresql` package is installed but {BIN_GLOB} has no initdb/pg_ctl")
        run_as = _unprivileged_user() if os.geteuid() == 0 else None
        root = Path(tempfile.mkdtemp(prefix="sec-hpo-pg-"))
        if run_as is not None:
            shutil.chown(root, user=run_as)
        server = cls(bin_dir, root, run_as)
        try:
            server._init()
            server._serve()
        except BaseException:
            server.remove()
            raise
        return server

    def url(self, database: str) -> str:
        return f"postgresql://{SUPERUSER}@127.0.0.1:{self.port}/{database}"

    def create_database(self, name: str) -> str:
        """A new empty database; returns its SQLAlchemy URL."""
        self._run("createdb", "-h", "127.0.0.1", "-p", str(self.port), "-U", SUPERUSER, name)
        return self.url(name)

    def stop(self) -> None:
        # immediate: nothing in a throwaway cluster needs a clean shutdown
        self._run("pg_ctl", "-D", str(self.data), "-m", "immediate", "-w", "stop", check=False)

    def remove(self) -> None:
        shutil.rmtree(self.root, ignore_errors=True)

    def _init(self) -> None:
        self._run("initdb", "-D", str(self.data), "-U", SUPERUSER, "--auth=trust", "-E", "UTF8", "--no-sync",
                  "--no-instructions")

    def _serve(self) -> None:
        for attempt in range(START_ATTEMPTS):
            self.port = free_port()
            # the server's Unix socket goes into its own directory, not the system's /var/run/postgresql
            options = f"-h 127.0.0.1 -p {self.port} -k {self.root} -c fsync=off -c full_page_writes=off"
            result = self._run("pg_ctl", "-D", str(self.data), "-l", str(self.root / "server.log"), "-w",
                               "-t", str(START_TIMEOUT_S), "-o", options, "start", check=False)
            if result.returncode == 0:
                return
            time.sleep(0.2 * (attempt + 1))
        log = (self.root / "server.log").read_text(errors="replace").strip().splitlines()
        raise Unavailable(f"pg_ctl start failed: {log[-1] if log else result.stdout.strip()}")

    def _run(self, program: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        command = [str(self.bin_dir / program), *args]
        if self.run_as is not None:
            command = ["runuser", "-u", self.run_as, "--", *command]
        result = subprocess.run(command, capture_output=True, text=True, cwd=self.root, timeout=START_TIMEOUT_S * 2)
        if check and result.returncode != 0:
            last = (result.stderr.strip().splitlines() or [result.stdout.strip()])[-1]
            raise Unavailable(f"{program} failed: {last}")
        return result


def _unprivileged_user() -> str:
    """The user the server runs as when the tests run as root."""
    if shutil.which("runuser") is None:
        raise Unavailable("running as root and runuser (util-linux) is missing, so the server cannot drop root")
    try:
        pwd.getpwnam(RUN_AS)
    except KeyError:
        result = subprocess.run(["useradd", "--system", "--no-create-home", "--shell", "/usr/sbin/nologin", RUN_AS],
                                capture_output=True, text=True)
        if result.returncode != 0:
            raise Unavailable(f"running as root and no user {RUN_AS!r} to run the server as "
                              f"(useradd: {result.stderr.strip()})") from None
    return RUN_AS
