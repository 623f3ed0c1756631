"""Typed views of what the server sends and takes.

The HTTP shapes (a job, a page of jobs, a problem, a portrait, the model
list, the four job specs) follow ``openapi/openapi.json``:
``clients/python/tests/test_types.py`` holds every class in :data:`OPENAPI_SCHEMAS` to the
schema of the same name there, key for key and required for required, so
the client cannot drift from the server. The result shapes, which the
OpenAPI document leaves open (``Result`` is an object with a ``kind``), are
those the server's CSV export reads (``render/src/plot/view.rs``), and are
checked in the tests against real results.

Optional keys are declared through a ``total=False`` subclass of the
required part, which type checkers and ``__required_keys__`` both
understand on Python 3.10.
"""

from __future__ import annotations

from typing import Any, Literal, TypedDict

JobKind = Literal["simulate", "sweep", "optimize", "analyze"]
JobStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]


class FieldError(TypedDict):
    pointer: str
    reason: str


class _ProblemRequired(TypedDict):
    type: str
    title: str
    status: int
    detail: str


class Problem(_ProblemRequired, total=False):
    instance: str
    errors: list[FieldError]


class Progress(TypedDict):
    done: int
    total: int


class Shards(TypedDict):
    """The shards a job was cut into so far, how many are done, and how
    many each worker ran (``GET /v1/workers`` lists the workers)."""

    total: int
    done: int
    workers: dict[str, int]


class Job(TypedDict):
    id: str
    kind: JobKind
    status: JobStatus
    progress: Progress
    created_at: str
    started_at: str | None
    finished_at: str | None
    attempts: int
    spec_hash: str
    submitted_by: str | None
    error: Problem | None
    timing: dict[str, Any] | None
    checkpoint: dict[str, Any] | None
    shards: Shards | None
    links: dict[str, str]


class Whoami(TypedDict):
    name: str | None
    scope: Literal["read", "submit", "admin"]


class JobList(TypedDict):
    jobs: list[Job]
    next_page_token: str | None


class _PortraitRequired(TypedDict):
    job_id: str
    axes: list[str]
    units: list[str]
    total_points: int
    stride: int
    points: list[list[float]]


class Portrait(_PortraitRequired, total=False):
    point: int


class Models(TypedDict):
    models: list[dict[str, Any]]


class Health(TypedDict):
    status: str
    workers: int
    running: int


class _SimulateSpecRequired(TypedDict):
    kind: Literal["simulate"]
    model: dict[str, Any]


class SimulateSpec(_SimulateSpecRequired, total=False):
    integrator: dict[str, Any]
    time: dict[str, Any]
    sampling: dict[str, Any]
    observables: list[str]
    portrait: dict[str, Any]
    indicators: dict[str, Any]


class _SweepSpecRequired(TypedDict):
    kind: Literal["sweep"]
    base: dict[str, Any]
    axes: list[dict[str, Any]]


class SweepSpec(_SweepSpecRequired, total=False):
    bifurcation: dict[str, Any]
    shard_points: int


class _OptimizeSpecRequired(TypedDict):
    kind: Literal["optimize"]
    base: dict[str, Any]
    parameters: list[dict[str, Any]]
    goal: Literal["minimize", "maximize"]


class OptimizeSpec(_OptimizeSpecRequired, total=False):
    swarm: dict[str, Any]
    objective: dict[str, Any]
    shard_points: int


class _AnalyzeSpecRequired(TypedDict):
    kind: Literal["analyze"]


class AnalyzeSpec(_AnalyzeSpecRequired, total=False):
    points: list[list[float]]
    series: dict[str, Any]
    velocity: dict[str, Any]
    scale: Any
    resolution: Any
    indicators: dict[str, Any]


JobSpec = SimulateSpec | SweepSpec | OptimizeSpec | AnalyzeSpec

#: The classes above by the name of their schema in openapi/openapi.json.
OPENAPI_SCHEMAS: dict[str, type] = {
    "FieldError": FieldError,
    "Problem": Problem,
    "Job": Job,
    "JobList": JobList,
    "Portrait": Portrait,
    "Models": Models,
    "Health": Health,
    "Whoami": Whoami,
    "SimulateSpec": SimulateSpec,
    "SweepSpec": SweepSpec,
    "OptimizeSpec": OptimizeSpec,
    "AnalyzeSpec": AnalyzeSpec,
}


# Result shapes (render/src/plot/view.rs): the keys the tables read.


class Uniformity(TypedDict):
    L: float | None
    points: int
    dimension: int
    degenerate: bool


class Series(TypedDict):
    name: str
    unit: str
    values: list[float]


class PortraitPoints(TypedDict):
    axes: list[str]
    units: list[str]
    points: list[list[float]]


class SweepAxis(TypedDict):
    param: str
    unit: str
    values: list[float]


class _SweepPointRequired(TypedDict):
    index: list[int]
    params: list[float]
    status: str


class SweepPoint(_SweepPointRequired, total=False):
    uniformity: Uniformity | None
    diagnostics: dict[str, Any] | None
    error: str | None
    bifurcation: list[float] | None
    indicators: dict[str, Any] | None


class _SimulateResultRequired(TypedDict):
    kind: Literal["simulate"]
    model: str
    uniformity: Uniformity
    series: list[Series]
    portrait: PortraitPoints


class SimulateResult(_SimulateResultRequired, total=False):
    indicators: dict[str, Any] | None


class _SweepResultRequired(TypedDict):
    kind: Literal["sweep"]
    model: str
    axes: list[SweepAxis]
    shape: list[int]
    L: list[float | None]
    failed: int
    points: list[SweepPoint]


class SweepResult(_SweepResultRequired, total=False):
    bifurcation: dict[str, str] | None
    indicators: dict[str, Any] | None


class _OptimizeResultRequired(TypedDict):
    kind: Literal["optimize"]
    model: str
    goal: str
    parameters: list[dict[str, str]]
    best: dict[str, Any]
    history: list[dict[str, Any]]
    evaluations: list[dict[str, Any]]


class OptimizeResult(_OptimizeResultRequired, total=False):
    objective: dict[str, str] | None


class _AnalyzeResultRequired(TypedDict):
    kind: Literal["analyze"]
    uniformity: Uniformity


class AnalyzeResult(_AnalyzeResultRequired, total=False):
    portrait: PortraitPoints | None
    indicators: dict[str, Any] | None


ResultShape = SimulateResult | SweepResult | OptimizeResult | AnalyzeResult
