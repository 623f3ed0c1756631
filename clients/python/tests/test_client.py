"""The client against the real server: every call with and without a
token, the problem documents as exceptions, a submission whose answer is
lost and retried (one job), and a server killed and restarted under
``job.wait()`` (the result still comes back)."""

from __future__ import annotations

import socket
import threading
import time
from typing import Any

import pytest

from chaoslab import (
    Client,
    InvalidSpecError,
    JobCancelled,
    JobFailed,
    ProblemError,
    UnreachableError,
)

from conftest import Server


def simulate(forcing: float = 0.5) -> dict[str, Any]:
    return {"kind": "simulate", "model": {"type": "duffing", "F": forcing},
            "time": {"transient": 20.0, "duration": 40.0}, "sampling": {"every": 0.05},
            "observables": ["t", "x", "y"], "portrait": {"x": "x", "y": "y"}}


def tiny(r: float) -> dict[str, Any]:
    return {"kind": "simulate", "model": {"type": "logistic", "r": r},
            "time": {"transient": 10, "duration": 50}}


def long_sweep(count: int = 30, duration: float = 2.4e6) -> dict[str, Any]:
    return {"kind": "sweep",
            "base": {"model": {"type": "duffing"}, "integrator": {"method": "rk4", "step": 0.0628},
                     "time": {"transient": 0, "duration": duration}, "sampling": {"count": 2000}},
            "axes": [{"param": "F", "from": 0.3, "to": 0.6, "count": count}]}


def every_call(client: Client) -> None:
    job = client.submit(simulate())
    assert job.created is True
    seen: list[tuple[int, int]] = []
    result = job.wait(progress=lambda done, total: seen.append((done, total)))
    assert job.status == "succeeded"
    assert seen and seen[-1][0] == seen[-1][1], seen
    assert result.kind == "simulate" and result["uniformity"]["L"] > 0
    assert result == job.result()
    assert client.job(job.id).status == "succeeded"
    portrait = job.portrait(max_points=100)
    assert portrait["job_id"] == job.id and len(portrait["points"]) <= 100
    svg = job.plot("portrait", "svg")
    assert svg.startswith(b"<?xml") or svg.startswith(b"<svg")
    assert svg._repr_svg_() is not None and svg._repr_png_() is None
    png = job.plot("series", "png", width=400, height=300)
    assert png.startswith(b"\x89PNG") and png._repr_png_() == bytes(png)
    assert {m["type"] for m in client.models()} >= {"duffing", "logistic", "five_bar"}
    # jobs() walks every page.
    for r in (3.6, 3.7, 3.8):
        client.submit(tiny(r))
    ids = [j.id for j in client.jobs(page_size=1)]
    assert len(ids) == 4 and len(set(ids)) == 4 and job.id in ids
    assert [j.id for j in client.jobs(kind="simulate", status="succeeded")].count(job.id) == 1
    # cancel: a running job is, a finished one cannot be (409).
    sweep = client.submit(long_sweep())
    deadline = time.monotonic() + 60
    while sweep.refresh()["status"] != "running" and time.monotonic() < deadline:
        time.sleep(0.05)
    assert sweep.cancel().status == "cancelled"
    with pytest.raises(JobCancelled):
        sweep.wait(progress=False)
    with pytest.raises(ProblemError) as refused:
        job.cancel()
    assert refused.value.status == 409


def test_every_call_without_a_token(server: Server) -> None:
    every_call(Client(server.url))


def test_every_call_with_a_token_and_none_without(token_server: Server) -> None:
    every_call(Client(token_server.url, token="python-secret"))
    for token in (None, "wrong"):
        client = Client(token_server.url, token=token or "")
        for call in (lambda: list(client.jobs()), client.models,
                     lambda: client.submit(tiny(3.9))):
            with pytest.raises(ProblemError) as refused:
                call()
            assert refused.value.status == 401
            assert refused.value.problem["status"] == 401 and refused.value.title
    # Nothing was submitted without the token.
    assert len(list(Client(token_server.url, token="python-secret").jobs())) == 5


def test_problems_and_failures_are_exceptions(server: Server, capsys: pytest.CaptureFixture[str]) -> None:
    client = Client(server.url)
    with pytest.raises(InvalidSpecError) as invalid:
        client.submit({"kind": "simulate", "model": {"type": "duffing", "F": "strong"}})
    assert invalid.value.status == 422
    assert [e["pointer"] for e in invalid.value.errors] == ["/model/F"]
    assert "/model/F" in str(invalid.value)
    with pytest.raises(ValueError):
        client.submit("{ not json")
    failing = {"kind": "simulate", "model": {"type": "duffing"},
               "integrator": {"method": "dopri5", "rtol": 1e-10, "atol": 1e-10, "max_steps": 10},
               "time": {"transient": 0, "duration": 100}, "sampling": {"count": 100}}
    job = client.submit(failing)
    with pytest.raises(JobFailed) as failed:
        job.wait(progress=False)
    assert failed.value.problem is not None and "step" in failed.value.problem["detail"]
    with pytest.raises(ProblemError) as missing:
        client.job("0190c0c0-0000-7000-8000-000000000000")
    assert missing.value.status == 404
    # Nobody listening: retried for the window, then UnreachableError.
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        closed = s.getsockname()[1]
    with pytest.raises(UnreachableError) as unreachable:
        Client(f"http://127.0.0.1:{closed}", retry_seconds=1, verbose=True).submit(tiny(3.9))
    assert "cannot connect" in unreachable.value.reason
    # It retried before giving up (the window, not a count, ends it).
    assert "again in" in capsys.readouterr().err


class LossyProxy:
    """Forwards to the server, but for the first ``swallow`` submissions lets
    the request through, waits for the answer's first byte and closes the
    connection: the server made the job, the client never hears of it."""

    def __init__(self, port: int, swallow: int) -> None:
        self.upstream = port
        self.swallow = swallow
        self.submissions = 0
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.url = f"http://127.0.0.1:{self.listener.getsockname()[1]}"
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                client, _ = self.listener.accept()
            except OSError:
                return
            threading.Thread(target=self._serve, args=(client,), daemon=True).start()

    def _serve(self, client: socket.socket) -> None:
        with client, socket.create_connection(("127.0.0.1", self.upstream)) as server:
            first = client.recv(65536)
            server.sendall(first)
            if first.startswith(b"POST /v1/jobs "):
                self.submissions += 1
                if self.submissions <= self.swallow:
                    # The body may follow the head in another segment.
                    client.settimeout(0.2)
                    try:
                        while True:
                            more = client.recv(65536)
                            if not more:
                                break
                            server.sendall(more)
                    except OSError:
                        pass
                    server.recv(1)
                    return
            pump = threading.Thread(target=self._pump, args=(server, client), daemon=True)
            pump.start()
            self._pump(client, server)
            pump.join()

    @staticmethod
    def _pump(source: socket.socket, sink: socket.socket) -> None:
        try:
            while data := source.recv(65536):
                sink.sendall(data)
        except OSError:
            pass
        finally:
            try:
                sink.shutdown(socket.SHUT_WR)
            except OSError:
                pass


def test_a_submission_whose_answer_is_lost_makes_one_job(server: Server) -> None:
    proxy = LossyProxy(server.port, swallow=2)
    job = Client(proxy.url, retry_seconds=30).submit(tiny(3.8))
    assert proxy.submissions == 3, "two answers lost, the third heard"
    assert job.created is False, "the third answer is the job the first made"
    jobs = list(Client(server.url).jobs())
    assert [j.id for j in jobs] == [job.id]
    # The same key from another process: the same job; another spec: 422.
    direct = Client(server.url)
    first = direct.submit(tiny(3.7), key="batch-7")
    again = direct.submit(tiny(3.7), key="batch-7")
    assert (first.id, first.created, again.created) == (again.id, True, False)
    with pytest.raises(ProblemError) as reused:
        direct.submit(tiny(3.75), key="batch-7")
    assert reused.value.status == 422
    assert len(list(direct.jobs())) == 2


def test_wait_follows_the_job_across_a_server_restart(server: Server) -> None:
    client = Client(server.url, retry_seconds=60)
    job = client.submit(long_sweep(count=12, duration=6.0e5))
    outcome: dict[str, Any] = {}

    def wait() -> None:
        try:
            outcome["result"] = job.wait(progress=lambda d, t: outcome.setdefault("seen", []).append(d))
        except Exception as error:  # reported below
            outcome["error"] = error

    waiter = threading.Thread(target=wait)
    waiter.start()
    deadline = time.monotonic() + 60
    while client.job(job.id).resource["progress"]["done"] < 2:
        assert time.monotonic() < deadline, "the sweep never progressed"
        time.sleep(0.02)
    assert client.job(job.id).resource["progress"]["done"] < 12, "too quick to restart under"
    server.kill()
    time.sleep(0.5)
    server.start()
    waiter.join(timeout=180)
    assert not waiter.is_alive(), "wait() never returned"
    assert "error" not in outcome, outcome.get("error")
    resource = client.job(job.id).resource
    assert resource["status"] == "succeeded" and resource["attempts"] >= 2, resource
    assert outcome["result"] == client.job(job.id).result()
    assert len(list(client.jobs())) == 1
