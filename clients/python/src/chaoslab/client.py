"""The client: :class:`Client` for the server, :class:`Job` for one job,
:class:`Result` for what a job computed.

It is shaped like ``chaoslab submit``/``watch``/``result`` and keeps their
promises. A submission is idempotent by default (a generated
Idempotency-Key, or the ``key`` given), so a retried POST whose answer was
lost gives back the job the first one made. ``Job.wait`` follows the job's
event stream (with a progress bar in a terminal or in Jupyter); when the
stream breaks (a restart, a proxy, a minute of silence) it reads the job
once with a plain GET, retried like every request until the server is back,
and after that answer's Retry-After opens the stream again with
``Last-Event-ID``, or keeps polling at the Retry-After while no stream can
be had. So a server restarted under ``wait()`` costs a reconnection, not
the result.

Every answer is checked for the shape the API documents before it is used
(:func:`_object`): a server that sends something else gets an
:class:`~chaoslab.errors.UnexpectedResponse`, never a ``KeyError`` from deep
inside the client, and a listing whose page token comes round again ends
with one instead of looping.
"""

from __future__ import annotations

import json
import os
import time
import urllib.parse
import uuid
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, Callable

from . import tables
from ._http import (
    DEFAULT_TIMEOUT,
    IDLE_TIMEOUT,
    MAX_BODY_BYTES,
    BrokenAnswer,
    Transport,
    retry_after,
)
from .errors import (
    DeadlineExceeded,
    JobCancelled,
    JobFailed,
    UnexpectedResponse,
    UnreachableError,
)
from .progress import bar_for
from .sse import MAX_LINE_BYTES, Parser, StreamError
from .types import Job as JobResource
from .types import Portrait, Problem

FINISHED = frozenset({"succeeded", "failed", "cancelled"})


def _query(**pairs: Any) -> str:
    present = {k: str(v) for k, v in pairs.items() if v is not None}
    return "?" + urllib.parse.urlencode(present) if present else ""


def _object(url: str, value: Any, **fields: type | tuple[type, ...]) -> dict[str, Any]:
    """``value`` if it is a JSON object whose ``fields`` have those types."""
    if not isinstance(value, dict):
        raise UnexpectedResponse(url, f"expected a JSON object, got {type(value).__name__}")
    for name, kind in fields.items():
        if not isinstance(value.get(name), kind):
            raise UnexpectedResponse(url, f"the answer has no valid {name!r}")
    return value


def _resource(url: str, value: Any) -> JobResource:
    """A job resource, checked for what :class:`Job` reads."""
    resource = _object(url, value, id=str, kind=str, status=str, progress=dict)
    return resource  # type: ignore[return-value]


def _spec_bytes(spec: Mapping[str, Any] | str | bytes | os.PathLike[str]) -> bytes:
    if isinstance(spec, Mapping):
        return json.dumps(spec).encode()
    if isinstance(spec, bytes):
        data = spec
    elif isinstance(spec, os.PathLike):
        data = Path(spec).read_bytes()
    else:
        data = spec.encode()
    json.loads(data)  # not JSON: a ValueError here, before anything is sent
    return data


class Client:
    """A chaoslab server at ``url`` (default ``CHAOSLAB_URL``, else
    ``http://127.0.0.1:8080``), with a bearer ``token`` when it wants one
    (default ``CHAOSLAB_TOKEN``). Requests are retried on connection errors,
    429 and 503 for ``retry_seconds`` from the first failure in a row; no
    call takes longer than ``timeout`` seconds, retries included (an event
    stream followed by ``Job.wait`` has that call's own ``timeout``), and no
    answer longer than ``max_body_bytes`` is read into memory."""

    def __init__(
        self,
        url: str | None = None,
        token: str | None = None,
        *,
        retry_seconds: float = 60.0,
        verbose: bool = False,
        timeout: float = DEFAULT_TIMEOUT,
        max_body_bytes: int = MAX_BODY_BYTES,
    ) -> None:
        url = url or os.environ.get("CHAOSLAB_URL") or "http://127.0.0.1:8080"
        if token is None:
            token = os.environ.get("CHAOSLAB_TOKEN")
        if token:
            token = token.split(",")[0]
        self._http = Transport(url, token, retry_seconds, verbose, timeout, max_body_bytes)

    @property
    def url(self) -> str:
        return self._http.base

    def submit(
        self,
        spec: Mapping[str, Any] | str | bytes | os.PathLike[str],
        *,
        key: str | None = None,
        reuse: bool = False,
    ) -> Job:
        """Submits a job spec (a dict, JSON text or a JSON file's path).

        The same ``key`` and spec give back the same job however often they
        are sent; without ``key`` one is generated for this call's retries.
        With ``reuse`` an earlier succeeded job of the identical spec is
        returned instead of a new one.
        """
        body = _spec_bytes(spec)
        key = key or str(uuid.uuid4())
        path = "/v1/jobs" + ("?reuse=true" if reuse else "")
        status, _, resource = self._http.json("POST", path, body, {"Idempotency-Key": key})
        job = Job(self, _resource(self._http.url(path), resource))
        job.created = status == 202
        job.idempotency_key = key
        return job

    def job(self, job_id: str) -> Job:
        """The job ``job_id``, as the server has it now."""
        return Job(self, self._get_job(job_id)[1])

    def jobs(
        self,
        *,
        status: str | None = None,
        kind: str | None = None,
        spec_hash: str | None = None,
        page_size: int = 100,
    ) -> Iterator[Job]:
        """Every job (newest first) that matches, fetched a page at a time."""
        token: str | None = None
        seen: set[str] = set()
        while True:
            query = _query(
                status=status,
                kind=kind,
                spec_hash=spec_hash,
                page_size=page_size,
                page_token=token,
            )
            url = self._http.url("/v1/jobs" + query)
            page = _object(url, self._http.json("GET", "/v1/jobs" + query)[2], jobs=list)
            for resource in page["jobs"]:
                yield Job(self, _resource(url, resource))
            token = page.get("next_page_token")
            if not token:
                return
            if not isinstance(token, str):
                raise UnexpectedResponse(url, "next_page_token is not a string")
            if token in seen:
                raise UnexpectedResponse(
                    url, f"the server gave the page token {token!r} a second time"
                )
            seen.add(token)

    def whoami(self) -> dict[str, Any]:
        """The token's name and scope (``read``, ``submit`` or ``admin``)."""
        url = self._http.url("/v1/whoami")
        return _object(url, self._http.json("GET", "/v1/whoami")[2], scope=str)

    def models(self) -> list[dict[str, Any]]:
        """The models the server knows, their parameters, units and defaults."""
        url = self._http.url("/v1/models")
        return list(_object(url, self._http.json("GET", "/v1/models")[2], models=list)["models"])

    def _get_job(self, job_id: str) -> tuple[Any, JobResource]:
        path = f"/v1/jobs/{_id(job_id)}"
        _, headers, resource = self._http.json("GET", path)
        return headers, _resource(self._http.url(path), resource)


def _id(job_id: str) -> str:
    """A job id as a path segment, which it cannot leave."""
    return urllib.parse.quote(job_id, safe="")


class Job:
    """One job on the server. ``resource`` is the job as last read."""

    def __init__(self, client: Client, resource: JobResource) -> None:
        self.client = client
        self.resource: JobResource = resource
        self.id: str = resource["id"]
        #: Whether the submission made this job (False: the key or --reuse found it).
        self.created: bool | None = None
        self.idempotency_key: str | None = None

    def __repr__(self) -> str:
        return f"<Job {self.id} {self.resource['kind']} {self.status}>"

    @property
    def status(self) -> str:
        return self.resource["status"]

    @property
    def kind(self) -> str:
        return self.resource["kind"]

    @property
    def error(self) -> Problem | None:
        return self.resource.get("error")

    def refresh(self) -> JobResource:
        """Reads the job again."""
        self.resource = self.client._get_job(self.id)[1]
        return self.resource

    def wait(
        self,
        progress: bool | Callable[[int, int], Any] = True,
        timeout: float | None = None,
    ) -> Result:
        """Follows the job to its end and returns its result.

        ``progress``: a bar when the output can show one (True), none
        (False), or a function called with (done, total).

        Raises :class:`JobFailed` or :class:`JobCancelled` when the job ended
        without a result, :class:`~chaoslab.errors.DeadlineExceeded` (a
        :class:`TimeoutError`) after ``timeout`` seconds.
        """
        bar = bar_for(progress)
        deadline = None if timeout is None else time.monotonic() + timeout
        try:
            self._follow(bar, deadline)
        finally:
            if bar is not None:
                bar.finish()
        if self.status == "cancelled":
            raise JobCancelled(self.id)
        if self.status == "failed":
            raise JobFailed(self.id, self.error)
        return self.result()

    def _follow(self, bar: Any, deadline: float | None) -> None:
        last_event_id: str | None = None
        while True:
            ended, last_event_id = self._stream(bar, last_event_id, deadline)
            if ended:
                return
            headers, self.resource = self.client._get_job(self.id)
            progress = self.resource["progress"]
            if bar is not None and isinstance(progress.get("done"), int):
                bar.draw(progress["done"], int(progress.get("total") or 0))
            if self.status in FINISHED:
                return
            wait = retry_after(headers)
            wait = 1.0 if wait is None else wait
            if deadline is not None and time.monotonic() + wait > deadline:
                raise DeadlineExceeded(self._url(), f"job {self.id} is still {self.status}")
            time.sleep(wait)

    def _stream(
        self, bar: Any, last_event_id: str | None, deadline: float | None
    ) -> tuple[bool, str | None]:
        """Reads the event stream to its final event (True) or until it breaks."""
        headers = {"Accept": "text/event-stream"}
        if last_event_id is not None:
            headers["Last-Event-ID"] = last_event_id
        path = f"/v1/jobs/{_id(self.id)}/events"
        response = self.client._http.send(
            "GET", path, None, headers, deadline=deadline, stream=True
        )
        parser = Parser(last_event_id)
        try:
            content_type = response.headers.get("Content-Type", "")
            if response.status == 204 or not content_type.startswith("text/event-stream"):
                return False, parser.last_id
            while True:
                if deadline is not None and time.monotonic() > deadline:
                    raise DeadlineExceeded(self._url(), f"job {self.id} is still {self.status}")
                try:
                    line = response.readline(MAX_LINE_BYTES)
                except BrokenAnswer:
                    return False, parser.last_id
                if not line:
                    return False, parser.last_id
                try:
                    event = parser.line(line)
                except StreamError as error:
                    raise UnexpectedResponse(response.url, str(error)) from None
                if event is None:
                    continue
                try:
                    data = json.loads(event.data)
                except ValueError:
                    continue
                if not isinstance(data, dict):
                    continue
                done, total = data.get("done"), data.get("total")
                if bar is not None and isinstance(done, int) and isinstance(total, int):
                    bar.draw(done, total)
                if event.kind == "final" and data.get("status") in FINISHED:
                    # The stream's word is final; the resource says the rest.
                    self.resource = self.client._get_job(self.id)[1]
                    return True, parser.last_id
        finally:
            response.close()

    def _url(self) -> str:
        return self.client._http.url(f"/v1/jobs/{_id(self.id)}")

    def result(self) -> Result:
        """The result of a succeeded job (a 409 problem while it runs)."""
        path = f"/v1/jobs/{_id(self.id)}/result"
        _, _, value = self.client._http.json("GET", path)
        return Result(_object(self.client._http.url(path), value, kind=str), job_id=self.id)

    def csv(self, table: str | None = None) -> str:
        """One table of the result as the server's CSV."""
        query = _query(format="csv", table=table)
        _, body = self.client._http.content(f"/v1/jobs/{_id(self.id)}/result{query}")
        return body.decode("utf-8")

    def portrait(self, point: int | None = None, max_points: int | None = None) -> Portrait:
        """The phase portrait (at most ``max_points``; a sweep's ``point``)."""
        query = _query(point=point, max_points=max_points)
        path = f"/v1/jobs/{_id(self.id)}/portrait{query}"
        value = self.client._http.json("GET", path)[2]
        portrait: Portrait = _object(self.client._http.url(path), value, points=list)  # type: ignore[assignment]
        return portrait

    def plot(self, kind: str | None = None, format: str = "svg", **params: Any) -> Plot:
        """A figure as bytes (SVG or PNG), shown inline when it ends a Jupyter cell.

        ``params`` are the server's other plot parameters: width, height,
        point, x_axis, y_axis, series.
        """
        if format not in ("svg", "png"):
            raise ValueError("format must be 'svg' or 'png'")
        query = _query(kind=kind, format=format, **params)
        _, body = self.client._http.content(f"/v1/jobs/{_id(self.id)}/plot{query}")
        return Plot(body, format)

    def cancel(self) -> Job:
        """Cancels a queued or running job (a 409 problem once it has finished)."""
        path = f"/v1/jobs/{_id(self.id)}/cancel"
        _, _, resource = self.client._http.json("POST", path)
        self.resource = _resource(self.client._http.url(path), resource)
        return self


class Plot(bytes):
    """A figure's bytes that Jupyter shows inline."""

    format: str

    def __new__(cls, data: bytes, format: str) -> Plot:
        plot = super().__new__(cls, data)
        plot.format = format
        return plot

    def _repr_svg_(self) -> str | None:
        return self.decode("utf-8") if self.format == "svg" else None

    def _repr_png_(self) -> bytes | None:
        return bytes(self) if self.format == "png" else None

    def save(self, path: str | os.PathLike[str]) -> None:
        Path(path).write_bytes(self)


class Result(dict[str, Any]):
    """A job's result: the JSON object the server stores, and its tables."""

    def __init__(self, value: Mapping[str, Any], job_id: str | None = None) -> None:
        super().__init__(value)
        self.job_id = job_id

    @property
    def kind(self) -> str:
        return str(self["kind"])

    def tables(self) -> list[str]:
        """The tables this result has, the default first."""
        return tables.tables(self)

    def table(self, name: str | None = None) -> tuple[list[str], list[list[Any]]]:
        """One table as (columns, rows), without pandas."""
        return tables.table(self, name)

    def to_pandas(self, table: str | None = None) -> Any:
        """One table as a DataFrame, columns named with units as in the CSV:
        series, portrait, convergence (simulate), grid, bifurcation (sweep),
        history, evaluations, portrait (optimize), portrait (analyze)."""
        return tables.to_pandas(self, table)


__all__ = ["Client", "Job", "Result", "Plot", "UnreachableError", "IDLE_TIMEOUT"]
