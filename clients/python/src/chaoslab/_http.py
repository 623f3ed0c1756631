"""One server, every request retried the same way, and nothing the server
says trusted further than it must be (standard library only).

Every request the client makes is safe to repeat: reads, a cancel, and a
submission carrying its Idempotency-Key. So :class:`Transport` retries
them all alike, as the ``chaoslab`` command line does: on a connection that
cannot be opened or breaks before the answer, and on 429, 502, 503 and
504, after the Retry-After the server gave or else an exponential backoff
with jitter, for as long as ``retry_seconds`` allows counted from the first
failure in a row; then :class:`~chaoslab.errors.UnreachableError`.

The server is trusted no further than its answers need:

- **No redirect is followed.** ``http.client`` is used directly, not
  ``urllib``, whose redirect handler would resend every header, the token
  included, to whatever host a ``Location`` names, and turn a POST into a
  GET. A 3xx answer is an :class:`~chaoslab.errors.UnexpectedResponse`
  naming where it pointed, as ``chaoslab`` itself refuses one.
- **Every call has a total deadline** (``timeout``, 300 s by default), from
  the first connection to the last byte, retries included: a watchdog
  shuts the socket down when it passes, so a server that sends a byte every
  few seconds cannot hold a call past it. An event stream, which lasts as
  long as its job, has the deadline its caller gives it instead
  (``Job.wait(timeout=...)``) and the idle timeout between lines.
- **Every body is bounded** (``max_body_bytes``, 64 MiB by default, the
  command line's cap): a longer ``Content-Length`` is refused before a byte
  is read, and a body that runs past the cap is cut off there.

Requests carry what the server's browser defences ask of a script
(docs/SECURITY.md: a POST is a script's when it has a JSON Content-Type,
an Authorization or an ``X-Requested-With`` header): a JSON Content-Type
and ``X-Requested-With`` on every POST, the bearer token when there is
one, and the URL's Host, as the server requires.
"""

from __future__ import annotations

import http.client
import json
import random
import socket
import sys
import threading
import time
import urllib.parse
from typing import Any

from .errors import DeadlineExceeded, UnexpectedResponse, UnreachableError, problem_error

#: Longest silence on a connection, an event stream included (the server
#: sends a keep-alive comment every 15 s).
IDLE_TIMEOUT = 60.0
#: Longest a call may take, retries included, unless the client says otherwise.
DEFAULT_TIMEOUT = 300.0
#: Largest answer read into memory, unless the client says otherwise.
MAX_BODY_BYTES = 64 * 1024 * 1024
#: Largest problem document read from a refusal.
MAX_PROBLEM_BYTES = 64 * 1024
CHUNK = 64 * 1024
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


class Watchdog:
    """Shuts a connection's socket down at a deadline (monotonic seconds),
    which ends any read or write blocked on it; :attr:`fired` says whether
    it did."""

    def __init__(self, connection: http.client.HTTPConnection, deadline: float | None) -> None:
        self.connection = connection
        self.fired = False
        self._timer: threading.Timer | None = None
        if deadline is not None:
            self._timer = threading.Timer(max(deadline - time.monotonic(), 0.0), self._fire)
            self._timer.daemon = True
            self._timer.start()

    def _fire(self) -> None:
        self.fired = True
        sock = self.connection.sock
        if sock is not None:
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def cancel(self) -> None:
        if self._timer is not None:
            self._timer.cancel()


class Response:
    """A successful answer: status, headers and the open body."""

    def __init__(
        self,
        raw: http.client.HTTPResponse,
        connection: http.client.HTTPConnection,
        watchdog: Watchdog,
        url: str,
        max_bytes: int,
    ) -> None:
        self.raw = raw
        self.status: int = raw.status
        self.headers = raw.headers
        self.url = url
        self._connection = connection
        self._watchdog = watchdog
        self._max_bytes = max_bytes

    def _deadline_passed(self) -> bool:
        return self._watchdog.fired

    def read(self) -> bytes:
        """The whole body, at most ``max_body_bytes`` of it."""
        try:
            length = self.raw.getheader("Content-Length")
            if length is not None and length.strip().isdigit() and int(length) > self._max_bytes:
                raise UnexpectedResponse(
                    self.url,
                    f"the answer is {int(length)} bytes, more than the {self._max_bytes} "
                    "this client reads (max_body_bytes)",
                )
            body = bytearray()
            while True:
                chunk = self.raw.read1(CHUNK)
                if not chunk:
                    if self._deadline_passed():
                        raise DeadlineExceeded(self.url)
                    return bytes(body)
                body += chunk
                if len(body) > self._max_bytes:
                    raise UnexpectedResponse(
                        self.url,
                        f"the answer runs past the {self._max_bytes} bytes this client "
                        "reads (max_body_bytes)",
                    )
        except (DeadlineExceeded, UnexpectedResponse):
            raise
        except (http.client.HTTPException, OSError) as error:
            if self._deadline_passed():
                raise DeadlineExceeded(self.url) from None
            raise BrokenAnswer(str(error)) from None
        finally:
            self.close()

    def readline(self, limit: int) -> bytes:
        """One line of the body, at most ``limit`` bytes; b"" at its end."""
        try:
            line = self.raw.readline(limit)
        except (http.client.HTTPException, OSError, ValueError) as error:
            if self._deadline_passed():
                raise DeadlineExceeded(self.url) from None
            raise BrokenAnswer(str(error)) from None
        if not line and self._deadline_passed():
            raise DeadlineExceeded(self.url)
        return line

    def json(self) -> Any:
        return parse_json(self.url, self.read())

    def close(self) -> None:
        self._watchdog.cancel()
        self.raw.close()
        self._connection.close()


class BrokenAnswer(Exception):
    """The connection broke while an answer was being read."""


def parse_json(url: str, data: bytes) -> Any:
    try:
        return json.loads(data)
    except ValueError as error:
        raise UnexpectedResponse(url, f"the answer is not JSON: {error}") from None


class Transport:
    def __init__(
        self,
        url: str,
        token: str | None,
        retry_seconds: float,
        verbose: bool = False,
        timeout: float = DEFAULT_TIMEOUT,
        max_body_bytes: int = MAX_BODY_BYTES,
    ) -> None:
        parts = urllib.parse.urlsplit(url)
        if parts.scheme not in ("http", "https") or not parts.netloc or not parts.hostname:
            raise ValueError(f"{url!r} is not a server URL (http:// or https://)")
        if parts.query or parts.fragment:
            raise ValueError(f"{url!r}: a server URL has no query")
        if parts.username or parts.password:
            raise ValueError(f"{url!r}: give the token with token=, not in the URL")
        if not timeout > 0:
            raise ValueError("timeout must be a positive number of seconds")
        if max_body_bytes < 1024:
            raise ValueError("max_body_bytes must be at least 1024")
        self.base = url.rstrip("/")
        self._https = parts.scheme == "https"
        self._host = parts.hostname
        self._port = parts.port
        self._netloc = parts.netloc
        self._prefix = parts.path.rstrip("/")
        self.token = token.strip() if token and token.strip() else None
        self.retry_seconds = retry_seconds
        self.verbose = verbose
        self.timeout = timeout
        self.max_body_bytes = max_body_bytes

    def url(self, path: str) -> str:
        return self.base + path

    def _headers(self, method: str, extra: dict[str, str]) -> dict[str, str]:
        headers = {"Host": self._netloc, "User-Agent": USER_AGENT}
        if self.token:
            headers["Authorization"] = f"Bearer {self.token}"
        if method == "POST":
            headers["Content-Type"] = "application/json"
            headers["X-Requested-With"] = "chaoslab-client"
        headers.update(extra)
        return headers

    def _connection(self, deadline: float | None) -> http.client.HTTPConnection:
        timeout = IDLE_TIMEOUT
        if deadline is not None:
            timeout = max(min(timeout, deadline - time.monotonic()), 0.001)
        # Proxies from the environment are not consulted: a lab's HTTP
        # proxy is rarely the way to a server on the lab's own network.
        if self._https:
            return http.client.HTTPSConnection(self._host, self._port, timeout=timeout)
        return http.client.HTTPConnection(self._host, self._port, timeout=timeout)

    def _exchange(
        self,
        method: str,
        path: str,
        body: bytes | None,
        headers: dict[str, str],
        deadline: float | None,
    ) -> Response:
        """One request; its answer open, whatever its status."""
        connection = self._connection(deadline)
        watchdog = Watchdog(connection, deadline)
        try:
            connection.connect()
            if watchdog.fired:
                raise DeadlineExceeded(self.url(path))
            connection.putrequest(method, self._prefix + path, skip_host=True,
                                  skip_accept_encoding=True)
            for name, value in self._headers(method, headers).items():
                connection.putheader(name, value)
            if body is not None:
                connection.putheader("Content-Length", str(len(body)))
            connection.endheaders(body)
            raw = connection.getresponse()
        except BaseException:
            watchdog.cancel()
            connection.close()
            if watchdog.fired:
                raise DeadlineExceeded(self.url(path)) from None
            raise
        return Response(raw, connection, watchdog, self.url(path), self.max_body_bytes)

    def send(
        self,
        method: str,
        path: str,
        body: bytes | None = None,
        headers: dict[str, str] | None = None,
        *,
        deadline: float | None = None,
        stream: bool = False,
    ) -> Response:
        """Sends until an answer that is not retryable, or the window closes.

        A 2xx answer is returned open; a refusal is raised as its
        :class:`~chaoslab.errors.ProblemError`, anything else as
        :class:`~chaoslab.errors.UnexpectedResponse`. ``deadline`` (monotonic
        seconds) bounds the whole call; without it the client's ``timeout``
        does, unless ``stream`` says the answer is an event stream.
        """
        if method == "POST" and body is None:
            body = b""
        if deadline is None and not stream:
            deadline = time.monotonic() + self.timeout
        url = self.url(path)
        first_failure: float | None = None
        attempt = 0
        while True:
            wait: float | None = None
            try:
                response = self._exchange(method, path, body, headers or {}, deadline)
            except DeadlineExceeded:
                raise
            except (http.client.HTTPException, OSError) as error:
                reason = f"cannot connect: {error}"
            else:
                status = response.status
                if 200 <= status < 300:
                    return response
                if 300 <= status < 400:
                    location = response.headers.get("Location", "nowhere")
                    response.close()
                    raise UnexpectedResponse(
                        url,
                        f"the server redirected ({status}) to {location}; this client "
                        "follows no redirect (give the URL it serves at)",
                    )
                response._max_bytes = MAX_PROBLEM_BYTES
                try:
                    data = response.read()
                except UnexpectedResponse:
                    data = b""
                except BrokenAnswer:
                    data = b""
                problem = read_problem(status, response.raw.reason, data)
                if status not in RETRYABLE:
                    raise problem_error(problem)
                reason = f"{status}: {problem.get('detail', '')}"
                wait = retry_after(response.headers)
            if wait is None:
                wait = backoff(attempt)
            now = time.monotonic()
            if first_failure is None:
                first_failure = now
            if deadline is not None and now + wait > deadline:
                raise DeadlineExceeded(url, reason)
            if now - first_failure + wait > self.retry_seconds:
                raise UnreachableError(url, reason)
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
        return status, response_headers, parse_json(self.url(path), data)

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
        window and the deadline) when the body breaks half way."""
        deadline = time.monotonic() + self.timeout
        first_failure: float | None = None
        attempt = 0
        while True:
            response = self.send(method, path, body, headers, deadline=deadline)
            try:
                return response.status, response.headers, response.read()
            except BrokenAnswer as error:
                now = time.monotonic()
                first_failure = first_failure or now
                wait = backoff(attempt)
                reason = f"the answer broke: {error}"
                if now + wait > deadline:
                    raise DeadlineExceeded(self.url(path), reason) from None
                if now - first_failure + wait > self.retry_seconds:
                    raise UnreachableError(self.url(path), reason) from None
                time.sleep(wait)
                attempt += 1
