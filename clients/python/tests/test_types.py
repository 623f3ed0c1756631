"""The typed views against openapi/openapi.json: the client cannot drift."""

from __future__ import annotations

import json

from chaoslab.types import OPENAPI_SCHEMAS

from conftest import ROOT

SCHEMAS = json.loads((ROOT / "openapi" / "openapi.json").read_text())["components"]["schemas"]


def test_every_typed_view_has_the_schemas_keys_and_required_keys() -> None:
    for name, typed in OPENAPI_SCHEMAS.items():
        schema = SCHEMAS[name]
        properties = set(schema.get("properties", {}))
        assert set(typed.__annotations__) | _inherited(typed) == properties, name
        assert set(typed.__required_keys__) == set(schema.get("required", [])), name


def test_every_spec_kind_has_a_view() -> None:
    kinds = {
        ref["$ref"].rsplit("/", 1)[1]
        for ref in SCHEMAS["JobSpec"].get("oneOf", SCHEMAS["JobSpec"].get("anyOf", []))
    }
    assert kinds <= set(OPENAPI_SCHEMAS), kinds - set(OPENAPI_SCHEMAS)
    assert {"SimulateSpec", "SweepSpec", "OptimizeSpec", "AnalyzeSpec"} <= kinds


def _inherited(typed: type) -> set[str]:
    keys: set[str] = set()
    for base in typed.__mro__[1:]:
        keys |= set(getattr(base, "__annotations__", {}))
    return keys
