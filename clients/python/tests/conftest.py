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
import socket
import subprocess
import tempfile
import time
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


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Server:
    def __init__(self, directory: Path, token: str | None = None, workers: int = 2) -> None:
        self.directory = directory
        self.token = token
        self.workers = workers
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.process: subprocess.Popen[bytes] | None = None
        self.starts = 0
        self.start()

    def start(self) -> None:
        env = {k: v for k, v in os.environ.items() if not k.startswith("CHAOSLAB_")}
        env["CHAOSLAB_LOG"] = "warn"
        if self.token:
            env["CHAOSLAB_TOKEN"] = self.token
        self.starts += 1
        log = open(self.directory / f"server-{self.starts}.log", "wb")
        self.process = subprocess.Popen(
            [binary(), "serve", "--bind", f"127.0.0.1:{self.port}",
             "--database", str(self.directory / "chaoslab.db"),
             "--workers", str(self.workers)],
            stdout=subprocess.DEVNULL, stderr=log, env=env,
        )
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(
                    "chaoslab serve exited: "
                    + (self.directory / f"server-{self.starts}.log").read_text()
                )
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.5):
                    return
            except OSError:
                time.sleep(0.05)
        raise RuntimeError("chaoslab serve did not listen within 30 s")

    def kill(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.send_signal(signal.SIGKILL)
            self.process.wait()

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
