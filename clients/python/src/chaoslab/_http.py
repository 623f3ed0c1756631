"""One server, every request retried the same way (standard library only).

Every request the client makes is safe to repeat: reads, a cancel, and a
submission carrying its Idempotency-Key. So :class:`Transport` retries
them all alike, as the ``chaoslab`` command line does: on a connection that
cannot be opened or breaks before the answer, and on 429, 502, 503 and
504, after the Retry-After the server gave or else an exponential backoff
with jitter, for as long as ``retry_seconds`` allows counted from the first
failure in a row; then :class:`~chaoslab.errors.UnreachableError`.
Anything else the server answers is handed back as it is.

Requests carry what the server's browser defences ask of a script
(docs/SECURITY.md: a POST is a script's when it has a JSON Content-Type,
an Authorization or an ``X-Requested-With`` header): a JSON Content-Type
and ``X-Requested-With`` on every POST, the bearer token when there is
one. ``urllib`` speaks HTTP/1.1 and sends the URL's Host, as the server
requires.
"""

from __future__ import annotations

import http.client
import json
import random
import sys
import time
import urllib.error
import urllib.parse
import urllib.request
from typing import Any

from .errors import UnreachableError, problem_error

#: Longest silence on a connection, an event stream included (the server
#: sends a keep-alive comment every 15 s).
IDLE_TIMEOUT = 60.0
FIRST_BACKOFF = 0.2
LAST_BACKOFF = 5.0
#: Longest Retry-After honoured as given.
MAX_RETRY_AFTER = 30.0
RETRYABLE = frozenset({429, 502, 503, 504})
USER_AGENT = "chaoslab-client/0.1.0 (python)"


def backoff(attempt: int) -> float:
    """Doubling from FIRST_BACKOFF to LAST_BACKOFF, each between half and all of it."""
    full = min(FIRST_BACKOFF * (2 ** min(attempt, 16)), LAST_BACKOFF)
    return float(full / 2 + random.random() * full / 2)


def retry_after(headers: Any) -> float | None:
    """``Retry-After`` in seconds (the only form the server sends), capped."""
    value = headers.get("Retry-After") if headers is not None else None
    if value is None:
        return None
    try:
        seconds = float(value.strip())
    except ValueError:
        return None
    if seconds != seconds or seconds < 0:
        return None
    return min(seconds, MAX_RETRY_AFTER)


def read_problem(status: int, reason: str, body: bytes) -> dict[str, Any]:
    """The problem document of a refusal; anything else becomes one."""
    try:
        problem = json.loads(body)
        if isinstance(problem, dict) and "status" in problem:
            return problem
    except ValueError:
        pass
    text = body.decode("utf-8", "replace").strip()[:200]
    return {
        "type": "about:blank",
        "title": reason or "HTTP error",
        "status": status,
        "detail": text or f"{status} {reason}".strip(),
    }


class Response:
    """A successful answer: status, headers and the open body."""

    def __init__(self, raw: http.client.HTTPResponse) -> None:
        self.raw = raw
        self.status: int = raw.status
        self.headers = raw.headers

    def read(self) -> bytes:
        try:
            return self.raw.read()
        finally:
            self.raw.close()

    def json(self) -> Any:
        return json.loads(self.read())

    def close(self) -> None:
        self.raw.close()


class Transport:
    def __init__(
        self,
        url: str,
        token: str | None,
        retry_seconds: float,
        verbose: bool = False,
    ) -> None:
        parts = urllib.parse.urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.netloc:
            raise ValueError(f"{url!r} is not a server URL (http:// or https://)")
        if parts.query or parts.fragment:
            raise ValueError(f"{url!r}: a server URL has no query")
        self.base = url.rstrip("/")
        self.token = token.strip() if token and token.strip() else None
        self.retry_seconds = retry_seconds
        self.verbose = verbose
        # Proxies from the environment are ignored: a lab's HTTP proxy is
        # rarely the way to a server on the lab's own network.
        self._opener = urllib.request.build_opener(urllib.request.ProxyHandler({}))

    def url(self, path: str) -> str:
        return self.base + path

    def _request(
        self, method: str, path: str, body: bytes | None, headers: dict[str, str]
    ) -> urllib.request.Request:
        request = urllib.request.Request(self.url(path), data=body, method=method)
        request.add_header("User-Agent", USER_AGENT)
        if self.token:
            request.add_header("Authorization", f"Bearer {self.token}")
        if method == "POST":
            request.add_header("Content-Type", "application/json")
            request.add_header("X-Requested-With", "chaoslab-client")
        for name, value in headers.items():
            request.add_header(name, value)
        return request

    def send(
        self,
        method: str,
        path: str,
        body: bytes | None = None,
        headers: dict[str, str] | None = None,
    ) -> Response:
        """Sends until an answer that is not retryable, or the window closes.

        A 2xx answer is returned open; any other is raised as its
        :class:`~chaoslab.errors.ProblemError`.
        """
        if method == "POST" and body is None:
            body = b""
        first_failure: float | None = None
        attempt = 0
        while True:
            request = self._request(method, path, body, headers or {})
            wait: float | None
            try:
                raw = self._opener.open(request, timeout=IDLE_TIMEOUT)
                return Response(raw)
            except urllib.error.HTTPError as error:
                data = error.read()
                error.close()
                if error.code not in RETRYABLE:
                    raise problem_error(
                        read_problem(error.code, str(error.reason), data)
                    ) from None
                problem = read_problem(error.code, str(error.reason), data)
                reason = f"{error.code}: {problem.get('detail', '')}"
                wait = retry_after(error.headers)
            except (urllib.error.URLError, http.client.HTTPException, OSError) as error:
                cause = getattr(error, "reason", error)
                reason = f"cannot connect: {cause}"
                wait = None
            if wait is None:
                wait = backoff(attempt)
            now = time.monotonic()
            if first_failure is None:
                first_failure = now
            if now - first_failure + wait > self.retry_seconds:
                raise UnreachableError(self.url(path), reason)
            if self.verbose:
                print(
                    f"chaoslab: {method} {path}: {reason}; again in {wait:.1f} s",
                    file=sys.stderr,
                )
            time.sleep(wait)
            attempt += 1

    def json(
        self,
        method: str,
        path: str,
        body: bytes | None = None,
        headers: dict[str, str] | None = None,
    ) -> tuple[int, Any, Any]:
        """Status, headers and JSON body; a body cut off is fetched again."""
        status, response_headers, data = self._whole(method, path, body, headers)
        return status, response_headers, json.loads(data)

    def content(self, path: str, headers: dict[str, str] | None = None) -> tuple[Any, bytes]:
        """Headers and the whole body of a GET; a body cut off is fetched again."""
        _, response_headers, data = self._whole("GET", path, None, headers)
        return response_headers, data

    def _whole(
        self,
        method: str,
        path: str,
        body: bytes | None,
        headers: dict[str, str] | None,
    ) -> tuple[int, Any, bytes]:
        """Sends and reads the whole body, asking again (within the retry
        window) when the body breaks half way."""
        first_failure: float | None = None
        attempt = 0
        while True:
            response = self.send(method, path, body, headers)
            try:
                return response.status, response.headers, response.read()
            except (http.client.HTTPException, OSError) as error:
                now = time.monotonic()
                first_failure = first_failure or now
                wait = backoff(attempt)
                if now - first_failure + wait > self.retry_seconds:
                    raise UnreachableError(self.url(path), f"the answer broke: {error}") from None
                time.sleep(wait)
                attempt += 1
