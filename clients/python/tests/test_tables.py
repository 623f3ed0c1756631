"""``Result.to_pandas`` for every result kind and every table it has,
against the server's CSV export of the same job, value for value.

The CSV is read with pandas' round-trip float parser, so a number the
server wrote (shortest round-trip text) reads back as the very double the
result JSON holds, and the frames are compared exactly: same columns in
the same order, same values, missing where the CSV has an empty field.
"""

from __future__ import annotations

import io
from typing import Any

import pandas
import pytest

from chaoslab import Client, Result

from conftest import Server

SPECS: dict[str, dict[str, Any]] = {
    # Series, portrait and the running Lyapunov estimates (convergence).
    "simulate": {
        "kind": "simulate",
        "model": {"type": "lorenz"},
        "integrator": {"method": "rk4", "step": 0.01},
        "time": {"transient": 5, "duration": 20},
        "sampling": {"count": 300},
        "observables": ["t", "x", "y", "z"],
        "portrait": {"x": "x", "y": "z"},
        "indicators": {
            "lyapunov": {"exponents": 3},
            "zero_one": {"observable": "x"},
            "permutation_entropy": {"observable": "x", "order": 4},
        },
    },
    # A grid with the indicators as columns beside L, on two axes.
    "sweep": {
        "kind": "sweep",
        "base": {
            "model": {"type": "duffing"},
            "integrator": {"method": "rk4", "step": 0.0628},
            "time": {"transient": 20, "duration": 60},
            "sampling": {"every": 0.0628},
            "portrait": {"x": "x", "y": "y"},
            "indicators": {"lyapunov": {"exponents": 2}, "zero_one": {"observable": "x"},
                           "permutation_entropy": {"observable": "x", "order": 4}},
        },
        "axes": [
            {"param": "F", "from": 0.3, "to": 0.5, "count": 3},
            {"param": "k", "values": [0.2, 0.3]},
        ],
    },
    # The grid and the bifurcation table of the logistic map.
    "sweep_bifurcation": {
        "kind": "sweep",
        "base": {"model": {"type": "logistic"}, "time": {"transient": 100, "duration": 200},
                 "sampling": {"every": 1}, "portrait": {"x": "x"}},
        "axes": [{"param": "r", "from": 3.4, "to": 4.0, "count": 7}],
        "bifurcation": {"observable": "x", "max_points": 20},
    },
    # History, evaluations and the best point's portrait.
    "optimize": {
        "kind": "optimize",
        "base": {"model": {"type": "logistic"}, "time": {"transient": 100, "duration": 300}},
        "parameters": [{"param": "r", "min": 3.5, "max": 4.0}],
        "goal": "maximize",
        "swarm": {"particles": 4, "iterations": 3, "seed": 7},
    },
    # A swarm that optimised an indicator names it in its columns.
    "optimize_indicator": {
        "kind": "optimize",
        "base": {"model": {"type": "logistic"}, "time": {"transient": 100, "duration": 300},
                 "indicators": {"lyapunov": {"exponents": 1}}},
        "parameters": [{"param": "r", "min": 3.5, "max": 4.0}],
        "goal": "minimize",
        "objective": {"indicator": "lyapunov"},
        "swarm": {"particles": 3, "iterations": 2, "seed": 3},
    },
    # The portrait of a measured series.
    "analyze": {
        "kind": "analyze",
        "series": {"t": [0.05 * i for i in range(300)],
                   "x": [__import__("math").sin(1.3 * 0.05 * i) for i in range(300)]},
        "scale": "unit",
    },
}


@pytest.fixture(scope="module")
def results(shared_server: Server) -> dict[str, tuple[Any, Result]]:
    client = Client(shared_server.url)
    jobs = {name: client.submit(spec) for name, spec in SPECS.items()}
    return {name: (job, job.wait(progress=False)) for name, job in jobs.items()}


def csv_frame(text: str) -> pandas.DataFrame:
    # pandas 3 reads floats round-trip by default (and deprecates asking).
    exact = {"float_precision": "round_trip"} if int(pandas.__version__.split(".")[0]) < 3 else {}
    return pandas.read_csv(io.StringIO(text), keep_default_na=False, na_values=[""], **exact)


def same(ours: pandas.DataFrame, theirs: pandas.DataFrame, what: str) -> None:
    assert list(ours.columns) == list(theirs.columns), what
    assert len(ours) == len(theirs), what
    assert len(ours) > 0, f"{what}: an empty table proves nothing"
    for name in ours.columns:
        a = [None if pandas.isna(v) else v for v in ours[name].tolist()]
        b = [None if pandas.isna(v) else v for v in theirs[name].tolist()]
        assert a == b, f"{what}: column {name!r}"


EXPECTED_TABLES = {
    "simulate": ["series", "portrait", "convergence"],
    "sweep": ["grid"],
    "sweep_bifurcation": ["grid", "bifurcation"],
    "optimize": ["history", "evaluations", "portrait"],
    "optimize_indicator": ["history", "evaluations", "portrait"],
    "analyze": ["portrait"],
}


@pytest.mark.parametrize("name", list(SPECS))
def test_every_table_matches_the_servers_csv(results: dict[str, tuple[Any, Result]], name: str) -> None:
    job, result = results[name]
    assert result.tables() == EXPECTED_TABLES[name]
    for table in result.tables():
        same(result.to_pandas(table), csv_frame(job.csv(table)), f"{name} {table}")
    # The default table is the CSV's default too.
    same(result.to_pandas(), csv_frame(job.csv()), f"{name} default")


def test_the_sweep_grid_has_an_axis_column_each_and_the_indicators(results: dict[str, tuple[Any, Result]]) -> None:
    frame = results["sweep"][1].to_pandas("grid")
    assert list(frame.columns[:8]) == [
        "F (1)", "k (1)", "L", "lambda_1 (1/time unit)", "lambda_2 (1/time unit)", "K",
        "permutation_entropy", "points",
    ], list(frame.columns)
    assert len(frame) == 6
    # Row-major, the first axis slowest.
    assert frame.iloc[:, 0].tolist() == [0.3, 0.3, 0.4, 0.4, 0.5, 0.5]


def test_a_table_the_result_does_not_have_is_refused(results: dict[str, tuple[Any, Result]]) -> None:
    with pytest.raises(ValueError, match="has no grid table"):
        results["simulate"][1].to_pandas("grid")
    with pytest.raises(ValueError, match="unknown table"):
        results["simulate"][1].to_pandas("nope")
