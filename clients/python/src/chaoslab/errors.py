"""The client's exceptions.

A server refusal is a :class:`ProblemError` carrying the RFC 9457 problem
document the server sent (``status``, ``title``, ``detail``, ``type``,
``instance`` and the field ``errors`` with their JSON Pointers), so a
script can print or inspect exactly what the server said. A server that
cannot be reached for the whole retry window is :class:`UnreachableError`;
a call that outlived its total deadline is :class:`DeadlineExceeded` (a
:class:`TimeoutError` too); an answer that is not what the API documents (a
redirect, a body that is not JSON or lacks a field, one past the size the
client reads, a broken event stream) is :class:`UnexpectedResponse`; a job
that ended without a result is :class:`JobFailed` or :class:`JobCancelled`.
All of them are :class:`ChaoslabError`: a script that catches that sees
nothing else from the client, whatever the server sends.
"""

from __future__ import annotations

from typing import Any

from .types import FieldError, Problem


class ChaoslabError(Exception):
    """Anything the client reports."""


class ProblemError(ChaoslabError):
    """The server refused a request; ``problem`` is its problem document."""

    def __init__(self, problem: Problem) -> None:
        self.problem: Problem = problem
        self.status: int = int(problem.get("status", 0))
        self.title: str = str(problem.get("title", ""))
        self.detail: str = str(problem.get("detail", ""))
        self.type: str = str(problem.get("type", "about:blank"))
        self.instance: str | None = problem.get("instance")
        self.errors: list[FieldError] = list(problem.get("errors") or [])
        super().__init__(str(self))

    def __str__(self) -> str:
        lines = [f"{self.status} {self.title}: {self.detail}"]
        lines += [f"  {e['pointer'] or '/'}: {e['reason']}" for e in self.errors]
        return "\n".join(lines)


class InvalidSpecError(ProblemError):
    """A job spec the server refused (422), one entry of ``errors`` per field."""


class UnreachableError(ChaoslabError):
    """The server could not be reached, or stayed unavailable, for the whole retry window."""

    def __init__(self, url: str, reason: str) -> None:
        self.url = url
        self.reason = reason
        super().__init__(f"cannot reach {url}: {reason}")


class DeadlineExceeded(ChaoslabError, TimeoutError):
    """A call (or ``Job.wait``) did not finish within its deadline."""

    def __init__(self, url: str, reason: str | None = None) -> None:
        self.url = url
        self.reason = reason
        why = f" (last: {reason})" if reason else ""
        super().__init__(f"{url}: no complete answer within the deadline{why}")


class UnexpectedResponse(ChaoslabError):
    """The server answered with something the API does not document."""

    def __init__(self, url: str, reason: str) -> None:
        self.url = url
        self.reason = reason
        super().__init__(f"{url}: unexpected answer: {reason}")


class JobFailed(ChaoslabError):
    """A job that failed; ``problem`` is the job's stored error, if any."""

    def __init__(self, job_id: str, problem: Problem | None) -> None:
        self.job_id = job_id
        self.problem = problem
        detail = problem.get("detail", "no reason given") if problem else "no reason given"
        super().__init__(f"job {job_id} failed: {detail}")


class JobCancelled(ChaoslabError):
    """A job that was cancelled before it finished."""

    def __init__(self, job_id: str) -> None:
        self.job_id = job_id
        super().__init__(f"job {job_id} was cancelled")


def problem_error(problem: dict[str, Any]) -> ProblemError:
    """The exception for a problem document."""
    typed: Problem = problem  # type: ignore[assignment]
    if (
        typed.get("status") == 422
        and str(typed.get("type", "")).endswith("/invalid-spec")
        and typed.get("errors")
    ):
        return InvalidSpecError(typed)
    return ProblemError(typed)
