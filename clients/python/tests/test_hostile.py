"""The client against servers that misbehave: each a few lines of socket
code on a free loopback port, saying exactly the wrong thing.

A redirect to another host never carries the token there; an endless
body, a huge one and an endless event stream each end in the documented
exception with the client's memory bounded (read from /proc in a child
process, so that nothing else of pytest's counts); a server that sends a
byte every 5 s is given up at the client's total deadline; a page token
that comes round again ends the listing; answers of the wrong shape are
:class:`UnexpectedResponse`, never a ``KeyError``.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from chaoslab import ChaoslabError, Client, DeadlineExceeded, UnexpectedResponse

SRC = Path(__file__).resolve().parents[1] / "src"

Handler = Callable[[socket.socket, bytes], None]


class Hostile:
    """A server on a free loopback port that reads each request head and
    hands the socket to ``handler``; it keeps every head it read."""

    def __init__(self, handler: Handler) -> None:
        self.handler = handler
        self.heads: list[bytes] = []
        self.listener = socket.socket()
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen(16)
        self.url = f"http://127.0.0.1:{self.listener.getsockname()[1]}"
        self._stop = False
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while not self._stop:
            try:
                conn, _ = self.listener.accept()
            except OSError:
                return
            threading.Thread(target=self._one, args=(conn,), daemon=True).start()

    def _one(self, conn: socket.socket) -> None:
        with conn:
            head = b""
            while b"\r\n\r\n" not in head:
                chunk = conn.recv(65536)
                if not chunk:
                    return
                head += chunk
            self.heads.append(head)
            try:
                self.handler(conn, head)
            except OSError:
                pass

    def close(self) -> None:
        self._stop = True
        self.listener.close()


@pytest.fixture
def hostile() -> Iterator[Callable[[Handler], Hostile]]:
    made: list[Hostile] = []

    def make(handler: Handler) -> Hostile:
        server = Hostile(handler)
        made.append(server)
        return server

    yield make
    for server in made:
        server.close()


def answer(status: str, body: bytes, headers: str = "") -> Handler:
    def handler(conn: socket.socket, _: bytes) -> None:
        conn.sendall(
            f"HTTP/1.1 {status}\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(body)}\r\n{headers}Connection: close\r\n\r\n".encode() + body
        )

    return handler


def endless(head: str, piece: bytes) -> Handler:
    def handler(conn: socket.socket, _: bytes) -> None:
        conn.sendall(head.encode())
        while True:
            conn.sendall(piece)

    return handler


def in_child(code: str) -> tuple[str, int]:
    """Runs ``code`` in a fresh interpreter with the client importable; its
    last line of output, and its peak resident memory in MiB."""
    script = code + (
        "\nimport sys\n"
        "peak = [l for l in open('/proc/self/status') if l.startswith('VmHWM')][0]\n"
        "print('PEAK', int(peak.split()[1]) // 1024)\n"
    )
    env = dict(os.environ, PYTHONPATH=str(SRC))
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120
    )
    assert done.returncode == 0, done.stderr
    lines = done.stdout.strip().splitlines()
    return lines[-2], int(lines[-1].split()[1])


def test_a_redirect_to_another_host_never_carries_the_token(hostile) -> None:
    other = hostile(answer("200 OK", json.dumps({"id": "x", "kind": "simulate",
                                                  "status": "succeeded", "progress": {}}).encode()))
    first = hostile(answer("302 Found", b"", f"Location: {other.url}/v1/jobs/x\r\n"))
    client = Client(first.url, token="lab-secret", retry_seconds=1)
    with pytest.raises(UnexpectedResponse) as refused:
        client.job("x")
    assert "redirect" in str(refused.value) and other.url in str(refused.value)
    with pytest.raises(UnexpectedResponse):
        client.submit({"kind": "simulate"})
    # The first server was asked (with the token, it is the one given)...
    assert len(first.heads) == 2 and b"lab-secret" in first.heads[0]
    # ...the other never was.
    assert other.heads == []


def test_an_endless_body_is_cut_off_with_memory_bounded(hostile) -> None:
    server = hostile(endless("HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n\r\n",
                             b"[" * 65536))
    line, peak = in_child(
        "from chaoslab import Client, UnexpectedResponse\n"
        f"client = Client({server.url!r}, retry_seconds=1)\n"
        "try:\n"
        "    client.job('x')\n"
        "except UnexpectedResponse as e:\n"
        "    print('refused', e)\n"
    )
    assert line.startswith("refused") and "max_body_bytes" in line, line
    assert peak < 100, f"{peak} MiB"


def test_a_huge_declared_body_is_refused_before_it_is_read(hostile) -> None:
    def handler(conn: socket.socket, _: bytes) -> None:
        conn.sendall(b"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n"
                     b"Content-Length: 2000000000\r\n\r\n[")
        time.sleep(2)

    server = hostile(handler)
    started = time.monotonic()
    with pytest.raises(UnexpectedResponse) as refused:
        Client(server.url, retry_seconds=1).job("x")
    assert "2000000000 bytes" in str(refused.value)
    assert time.monotonic() - started < 1.5


def test_an_endless_event_stream_ends_the_wait_with_memory_bounded(hostile) -> None:
    resource = json.dumps({"id": "x", "kind": "simulate", "status": "running",
                           "progress": {"done": 0, "total": 1}}).encode()

    def handler(conn: socket.socket, head: bytes) -> None:
        if b"/events" in head.split(b"\r\n")[0]:
            endless("HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\n\r\n",
                    b"x" * 65536)(conn, head)
        else:
            answer("200 OK", resource)(conn, head)

    server = hostile(handler)
    line, peak = in_child(
        "from chaoslab import Client, UnexpectedResponse\n"
        f"job = Client({server.url!r}, retry_seconds=1).job('x')\n"
        "try:\n"
        "    job.wait(progress=False)\n"
        "except UnexpectedResponse as e:\n"
        "    print('refused', e)\n"
    )
    assert line.startswith("refused") and "line is longer" in line, line
    assert peak < 100, f"{peak} MiB"
    # Data lines without the blank line that ends an event: bounded too.
    def data_lines(conn: socket.socket, head: bytes) -> None:
        if b"/events" in head.split(b"\r\n")[0]:
            endless("HTTP/1.1 200 OK\r\nContent-Type: text/event-stream\r\n\r\n",
                    b"data: 0123456789abcdef\n" * 2048)(conn, head)
        else:
            answer("200 OK", resource)(conn, head)

    server = hostile(data_lines)
    with pytest.raises(UnexpectedResponse) as refused:
        Client(server.url, retry_seconds=1).job("x").wait(progress=False)
    assert "more than" in str(refused.value)


def test_a_byte_every_five_seconds_is_given_up_at_the_deadline(hostile) -> None:
    body = json.dumps({"id": "x", "kind": "simulate", "status": "queued",
                       "progress": {"done": 0, "total": 1}}).encode()

    def drip(conn: socket.socket, _: bytes) -> None:
        whole = (f"HTTP/1.1 200 OK\r\nContent-Type: application/json\r\n"
                 f"Content-Length: {len(body)}\r\n\r\n").encode() + body
        for i in range(len(whole)):
            conn.sendall(whole[i:i + 1])
            time.sleep(5)

    server = hostile(drip)
    started = time.monotonic()
    with pytest.raises(DeadlineExceeded) as late:
        Client(server.url, retry_seconds=1, timeout=6).job("x")
    took = time.monotonic() - started
    assert 5.5 < took < 8, took
    assert isinstance(late.value, TimeoutError) and isinstance(late.value, ChaoslabError)


def test_a_page_token_that_comes_round_again_ends_the_listing(hostile) -> None:
    job = {"id": "x", "kind": "simulate", "status": "queued", "progress": {"done": 0, "total": 1}}
    page = json.dumps({"jobs": [job], "next_page_token": "same"}).encode()
    server = hostile(answer("200 OK", page))
    listed: list[str] = []
    with pytest.raises(UnexpectedResponse) as looped:
        for found in Client(server.url, retry_seconds=1).jobs():
            listed.append(found.id)
    assert "a second time" in str(looped.value)
    assert listed == ["x", "x"]


@pytest.mark.parametrize("body", [b"[]", b"{}", b'{"id": 3}', b"not json", b'{"jobs": 1}'])
def test_answers_of_the_wrong_shape_are_unexpected_responses(hostile, body: bytes) -> None:
    server = hostile(answer("200 OK", body))
    client = Client(server.url, retry_seconds=1)
    for call in (lambda: client.job("x"), lambda: list(client.jobs()), client.models,
                 lambda: client.submit({"kind": "simulate"})):
        with pytest.raises(UnexpectedResponse):
            call()
