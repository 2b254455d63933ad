"""Load the JSON Schemas shipped with pwconvert and turn schema errors into messages a user can act on."""

from __future__ import annotations

import difflib
import json
from functools import cache
from importlib.resources import files
from typing import Any

import jsonschema
from referencing import Registry, Resource


@cache
def load_schema(name: str) -> dict[str, Any]:
    """The schema `schemas/NAME.schema.json`, as shipped inside the installed package."""
    return json.loads(files("pwconvert").joinpath("schemas", f"{name}.schema.json").read_text())


def field_path(path: Any) -> str:
    """`actions[0].prototypes[1].weight` from a jsonschema error path; `(top level)` for the root."""
    out = ""
    for part in path:
        out += f"[{part}]" if isinstance(part, int) else (f".{part}" if out else str(part))
    return out or "(top level)"


def _show(value: Any) -> str:
    """A value as the user wrote it, shortened; YAML can give values JSON cannot encode (dates), so fall back to str."""
    text = json.dumps(value, default=str)
    return text if len(text) <= 80 else text[:77] + "..."


def _describe(error: jsonschema.ValidationError) -> str:
    """One sentence saying what is wrong with one field and how to fix it."""
    where = field_path(error.absolute_path)
    if error.validator == "additionalProperties":
        allowed = sorted(error.schema.get("properties", {}))
        extra = sorted(str(k) for k in set(error.instance) - set(allowed))
        hints = []
        for key in extra:
            close = difflib.get_close_matches(key, allowed, n=1)
            hints.append(f"'{key}'" + (f" (did you mean '{close[0]}'?)" if close else ""))
        return f"{where}: unknown key {', '.join(hints)}; allowed keys are {', '.join(allowed)}"
    if error.validator == "required":
        return f"{where}: {error.message}; add it"
    if error.validator == "oneOf" and where.endswith(".state"):
        return (
            f"{where}: {_show(error.instance)} is not a prototype state; use one of "
            "{select: confident}, {select: class_mean}, {select: random}, {index: N}, {file: state.npy}, {ideal: [a1, a2, ...]}"
        )
    if error.validator == "enum":
        choices = ", ".join(json.dumps(v) for v in error.validator_value)
        return f"{where}: {_show(error.instance)} is not allowed; choose one of {choices}"
    if error.validator == "type":
        return f"{where}: {_show(error.instance)} should be of type {error.validator_value}"
    if error.validator == "not" and where == "data":
        return "data: give either 'episodes' or 'steps', not both"
    return f"{where}: {error.message}"


@cache
def _registry() -> Registry:
    """Every shipped schema under its $id, so one schema can $ref another (bundle -> evaluation)."""
    schemas = [json.loads(p.read_text()) for p in files("pwconvert").joinpath("schemas").iterdir() if p.name.endswith(".schema.json")]
    return Registry().with_resources((schema["$id"], Resource.from_contents(schema)) for schema in schemas)


def schema_problems(instance: Any, schema_name: str, limit: int = 8) -> list[tuple[tuple[Any, ...], str]]:
    """Every schema violation of `instance` (up to `limit`) as (path in the document, actionable sentence), in document order."""
    validator = jsonschema.Draft202012Validator(load_schema(schema_name), registry=_registry())
    errors = sorted(validator.iter_errors(instance), key=lambda e: [str(p) for p in e.absolute_path])
    return [(tuple(e.absolute_path), _describe(e)) for e in errors[:limit]]


def schema_errors(instance: Any, schema_name: str, limit: int = 8) -> list[str]:
    """Every schema violation of `instance` (up to `limit`), as actionable sentences, in document order."""
    return [text for _, text in schema_problems(instance, schema_name, limit)]
