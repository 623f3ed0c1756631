"""A client for a chaoslab server: submit studies, follow them, read their
results as DataFrames.

    from chaoslab import Client
    job = Client("http://127.0.0.1:8080").submit(spec)
    frame = job.wait().to_pandas()
"""

from .client import Client, Job, Plot, Result
from .errors import (
    ChaoslabError,
    DeadlineExceeded,
    InvalidSpecError,
    JobCancelled,
    JobFailed,
    ProblemError,
    UnexpectedResponse,
    UnreachableError,
)

__all__ = [
    "ChaoslabError",
    "Client",
    "DeadlineExceeded",
    "InvalidSpecError",
    "Job",
    "JobCancelled",
    "JobFailed",
    "Plot",
    "ProblemError",
    "Result",
    "UnexpectedResponse",
    "UnreachableError",
]
__version__ = "0.1.0"
