"""The real server for the client's tests, never a mock.

Each server is the ``chaoslab`` binary (``CHAOSLAB_BIN``, else the
workspace's target/debug or target/release build) on a free loopback port
with its own temporary SQLite database, optionally with a bearer token;
:meth:`Server.restart` kills it (SIGKILL, as a crash) and starts another on
the same address and database.
"""

from __future__ import annotations

import os
import signal
import subprocess
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]


def binary() -> str:
    given = os.environ.get("CHAOSLAB_BIN")
    if given:
        return given
    for profile in ("debug", "release"):
        path = ROOT / "target" / profile / "chaoslab"
        if path.exists():
            return str(path)
    pytest.fail("no chaoslab binary: set CHAOSLAB_BIN or build it (cargo build -p chaoslab-server)")


class Server:
    def __init__(self, directory: Path, token: str | None = None, workers: int = 2) -> None:
        self.directory = directory
        self.token = token
        self.workers = workers
        self.port = 0
        self.url = ""
        self.process: subprocess.Popen[bytes] | None = None
        self.starts = 0
        self.start()

    def start(self) -> None:
        """Starts the server: on a free port the first time, then on the
        same port, so that a restart is at the address its clients know."""
        env = {k: v for k, v in os.environ.items() if not k.startswith("CHAOSLAB_")}
        env["CHAOSLAB_LOG"] = "warn"
        if self.token:
            env["CHAOSLAB_TOKEN"] = self.token
        self.starts += 1
        log_path = self.directory / f"server-{self.starts}.log"
        with open(log_path, "wb") as log:
            self.process = subprocess.Popen(
                [binary(), "serve", "--bind", f"127.0.0.1:{self.port}",
                 "--database", str(self.directory / "chaoslab.db"),
                 "--workers", str(self.workers)],
                stdout=subprocess.PIPE, stderr=log, env=env,
            )
        # The first line on stdout is always `listening on http://ADDR`
        # (the pipe stays open: the server writes nothing more there).
        assert self.process.stdout is not None
        first = self.process.stdout.readline().decode().strip()
        if not first.startswith("listening on http://"):
            self.process.wait(timeout=10)
            raise RuntimeError(f"chaoslab serve did not start: {log_path.read_text()}")
        self.url = first.removeprefix("listening on ")
        self.port = int(self.url.rsplit(":", 1)[1])

    def kill(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
            self.process.wait()
        self._close()

    def _close(self) -> None:
        if self.process is not None and self.process.stdout is not None:
            self.process.stdout.close()

    def restart(self) -> None:
        self.kill()
        self.start()

    def stop(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.kill()
        self._close()


def running(token: str | None = None) -> Iterator[Server]:
    with tempfile.TemporaryDirectory() as directory:
        s = Server(Path(directory), token=token)
        try:
            yield s
        finally:
            s.stop()


@pytest.fixture
def server() -> Iterator[Server]:
    yield from running()


@pytest.fixture
def token_server() -> Iterator[Server]:
    yield from running(token="python-secret")


@pytest.fixture(scope="module")
def shared_server() -> Iterator[Server]:
    """One server for the table tests, which only read."""
    yield from running()
