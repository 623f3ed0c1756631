"""A result's tables, with the columns the server's CSV export has.

Each table is built from the result JSON itself, so a result saved to a
file (or received by ``chaoslab submit --wait``) gives the same tables
without the server. The shapes follow ``render/src/export/mod.rs`` column
for column (names with their units, ``x4_dot (m/s)``; the indicators of a
sweep beside ``L``: ``lambda_1 (1/s)``..., ``K``, ``permutation_entropy``),
and ``clients/python/tests/test_tables.py`` holds every table of every result kind to the
server's CSV of the same job, so the two cannot drift apart. A missing
value (a failed point's L) is ``None`` here, an empty field in the CSV.

:func:`table` returns plain columns and rows and needs nothing installed;
:func:`to_pandas` makes a DataFrame of them.
"""

from __future__ import annotations

from typing import Any, Sequence

Row = list[Any]

TABLES = ("series", "portrait", "grid", "bifurcation", "history", "evaluations", "convergence")


def column(name: str, unit: str) -> str:
    return f"{name} ({unit})"


def tables(result: dict[str, Any]) -> list[str]:
    """The tables a result has, its default first (as the server lists them)."""
    kind = result.get("kind")
    if kind == "simulate":
        names = ["series", "portrait"]
        lyapunov = ((result.get("indicators") or {}).get("lyapunov")) or {}
        if lyapunov.get("convergence") is not None:
            names.append("convergence")
        return names
    if kind == "sweep":
        return ["grid", "bifurcation"] if result.get("bifurcation") is not None else ["grid"]
    if kind == "optimize":
        return ["history", "evaluations", "portrait"]
    if kind == "analyze":
        return ["portrait"] if result.get("portrait") is not None else []
    raise ValueError(f"unknown result kind {kind!r}")


def table(result: dict[str, Any], name: str | None = None) -> tuple[list[str], list[Row]]:
    """One table of a result as (columns, rows); ``None``: its default table."""
    available = tables(result)
    if name is None:
        if not available:
            raise ValueError(f"a {result['kind']} result of bare points has no table")
        name = available[0]
    if name not in TABLES:
        raise ValueError(f"unknown table {name!r}: one of {', '.join(TABLES)}")
    if name not in available:
        raise ValueError(
            f"a {result['kind']} result has no {name} table; it has: {', '.join(available) or 'none'}"
        )
    kind = result["kind"]
    if name == "series":
        series = result["series"]
        columns = [column(s["name"], s["unit"]) for s in series]
        count = len(series[0]["values"]) if series else 0
        return columns, [[s["values"][i] for s in series] for i in range(count)]
    if name == "portrait":
        if kind == "optimize":
            return _portrait(result["best"]["portrait"])
        return _portrait(result["portrait"])
    if name == "convergence":
        return _convergence(result["indicators"]["lyapunov"])
    if name == "grid":
        return _grid(result)
    if name == "bifurcation":
        return _bifurcation(result)
    if name == "history":
        return _history(result)
    return _evaluations(result)


def _portrait(portrait: dict[str, Any]) -> tuple[list[str], list[Row]]:
    columns = [column(a, u) for a, u in zip(portrait["axes"], portrait["units"])]
    return columns, [list(p) for p in portrait["points"]]


def _convergence(lyapunov: dict[str, Any]) -> tuple[list[str], list[Row]]:
    unit = lyapunov["unit"]
    time = {"1/iteration": "n", "1/s": column("t", "s")}.get(unit, column("t", "1"))
    count = len(lyapunov["exponents"])
    columns = [time] + [column(f"lambda_{i}", unit) for i in range(1, count + 1)]
    c = lyapunov["convergence"]
    return columns, [[t, *e] for t, e in zip(c["t"], c["exponents"])]


def _sorted_points(result: dict[str, Any]) -> list[dict[str, Any]]:
    """The points in row-major order of their grid index."""
    shape: Sequence[int] = result["shape"]
    strides = [1] * len(shape)
    for k in range(len(shape) - 2, -1, -1):
        strides[k] = strides[k + 1] * shape[k + 1]
    return sorted(
        result["points"], key=lambda p: sum(i * s for i, s in zip(p["index"], strides))
    )


_MAPS = ("logistic", "henon")
# The flows whose time is in seconds; the others' is dimensionless.
_FLOW_TIME_UNITS = {"five_bar": "s"}


def _dig(value: Any, path: Sequence[str]) -> Any:
    for key in path:
        if not isinstance(value, dict) or key not in value:
            return None
        value = value[key]
    return value


def _grid(result: dict[str, Any]) -> tuple[list[str], list[Row]]:
    points = _sorted_points(result)
    # The maps count iterations, the five-bar seconds, Duffing and Lorenz
    # dimensionless time (unit 1): the server asks the model's clock
    # (chaoslab-worker's ModelType::clock).
    model = result["model"]
    if model in _MAPS:
        simulated = "iterations"
    else:
        simulated = column("simulated", _FLOW_TIME_UNITS.get(model, "1"))
    extra: list[tuple[str, Sequence[str]]] = [
        ("steps", ["steps"]),
        ("rejected_steps", ["rejected_steps"]),
        ("rhs_evaluations", ["rhs_evaluations"]),
        (simulated, ["simulated"]),
    ]
    for name, path in (
        ("relative_energy_residual", ["energy", "relative_residual"]),
        (column("max_position_residual", "m"), ["constraints", "max_position_residual_m"]),
    ):
        if any(_dig(p.get("diagnostics"), path) is not None for p in points):
            extra.append((name, path))
    grids = result.get("indicators") or {}
    lyapunov = grids.get("lyapunov")
    exponents = max((len(e) for e in lyapunov or [] if e is not None), default=0)
    unit = next(
        (
            p["indicators"]["lyapunov"]["unit"]
            for p in points
            if (p.get("indicators") or {}).get("lyapunov") is not None
        ),
        "1",
    )
    zero_one = grids.get("zero_one")
    entropy = grids.get("permutation_entropy")
    indicator_columns = [column(f"lambda_{i}", unit) for i in range(1, exponents + 1)]
    if zero_one is not None:
        indicator_columns.append("K")
    if entropy is not None:
        indicator_columns.append("permutation_entropy")
    columns = (
        [column(a["param"], a["unit"]) for a in result["axes"]]
        + ["L"]
        + indicator_columns
        + ["points", "status", "error"]
        + [name for name, _ in extra]
    )
    rows = []
    for flat, p in enumerate(points):
        lambdas = (lyapunov[flat] if lyapunov is not None else None) or []
        row: Row = list(p["params"]) + [result["L"][flat]]
        row += [lambdas[i] if i < len(lambdas) else None for i in range(exponents)]
        if zero_one is not None:
            row.append(zero_one[flat])
        if entropy is not None:
            row.append(entropy[flat])
        uniformity = p.get("uniformity")
        row += [uniformity["points"] if uniformity else None, p["status"], p.get("error")]
        row += [_dig(p.get("diagnostics"), path) for _, path in extra]
        rows.append(row)
    return columns, rows


def _bifurcation(result: dict[str, Any]) -> tuple[list[str], list[Row]]:
    b = result["bifurcation"]
    columns = [column(a["param"], a["unit"]) for a in result["axes"]]
    columns.append(column(b["observable"], b["unit"]))
    rows = [
        [*p["params"], v] for p in _sorted_points(result) for v in (p.get("bifurcation") or [])
    ]
    return columns, rows


def _history(result: dict[str, Any]) -> tuple[list[str], list[Row]]:
    objective = result.get("objective")
    name = objective["indicator"] if objective else "L"
    columns = ["iteration", f"best_{name}", f"mean_{name}", "failed"]
    rows = [[g["iteration"], g.get("best"), g.get("mean"), g["failed"]] for g in result["history"]]
    return columns, rows


def _evaluations(result: dict[str, Any]) -> tuple[list[str], list[Row]]:
    objective = result.get("objective")
    columns = ["iteration", "particle"]
    columns += [column(b["param"], b["unit"]) for b in result["parameters"]]
    columns.append("L")
    if objective:
        columns.append(column(objective["indicator"], objective["unit"]))
    columns.append("error")
    rows = []
    for e in result["evaluations"]:
        row: Row = [e["iteration"], e["particle"], *e["params"], e.get("L")]
        if objective:
            row.append(e.get("value"))
        row.append(e.get("error"))
        rows.append(row)
    return columns, rows


def to_pandas(result: dict[str, Any], name: str | None = None) -> Any:
    """One table of a result as a pandas DataFrame (``pip install pandas``)."""
    try:
        import pandas  # type: ignore[import-untyped, unused-ignore]
    except ImportError as error:  # pragma: no cover - depends on the install
        raise ImportError(
            "to_pandas needs pandas: pip install 'chaoslab-client[pandas]'"
        ) from error
    columns, rows = table(result, name)
    return pandas.DataFrame(rows, columns=columns)
