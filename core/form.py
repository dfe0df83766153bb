"""The design parameters as a form: one spec per field of ``DesignParams``, read from the
model itself, so the API's form, its OpenAPI schema, ``/api/options``, the page's form and
the CLI's options (``worker/cli.py``) all follow the model. Add a field to ``DesignParams``
and it appears in all five.

Mitsuba-free: the API and the CLI import this.
"""

from __future__ import annotations

import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any, Literal

import annotated_types as at
from pydantic import ValidationError

from worker.engine.params import DesignParams

# How a field is typed in a form or on a command line.
Kind = Literal["number", "integer", "boolean", "choice", "dims", "text"]

# Extra spellings the CLI has always accepted; the generated --field-name works too.
CLI_ALIASES: dict[str, tuple[str, ...]] = {
    "size_mm": ("--size",), "extent_mm": ("--extent",), "smoothing": ("--lambda",),
    "light_height_mm": ("--light-height",), "lamp_diameter_mm": ("--lamp-diameter",),
    "max_displacement_mm": ("--max-displacement",),
    "mold_wall_mm": ("--wall",),
}
HINTS: dict[str, str] = {
    "size_mm": "'104' or '100x60x50' (mm); empty: the shape's default",
    "extent_mm": "'WxH' in mm; empty: the largest that fits",
}


@dataclass(frozen=True)
class FieldSpec:
    name: str
    kind: Kind
    description: str
    default: Any
    choices: tuple[str, ...] = ()
    minimum: float | None = None
    maximum: float | None = None
    exclusive_minimum: bool = False
    counts: tuple[int, ...] = ()  # dims: how many numbers
    max_length: int | None = None  # text: the most characters
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def cli_flags(self) -> tuple[str, ...]:
        return ("--" + self.name.replace("_", "-"), *CLI_ALIASES.get(self.name, ()))

    def as_json(self) -> dict[str, Any]:
        d: dict[str, Any] = {"name": self.name, "kind": self.kind,
                             "description": self.description, "default": self.default}
        if self.choices:
            d["choices"] = list(self.choices)
        if self.minimum is not None:
            d["minimum"] = self.minimum
            d["exclusive_minimum"] = self.exclusive_minimum
        if self.maximum is not None:
            d["maximum"] = self.maximum
        if self.counts:
            d["counts"] = list(self.counts)
        if self.max_length is not None:
            d["max_length"] = self.max_length
        return {**d, **self.extra}

    def json_schema(self) -> dict[str, Any]:
        """The field in the OpenAPI request body (a form field is text; this says which)."""
        desc = self.description
        if self.kind == "choice":
            return {"type": "string", "enum": list(self.choices), "description": desc}
        if self.kind == "boolean":
            return {"type": "boolean", "description": desc}
        if self.kind == "text":
            return {"type": "string", "description": desc, "maxLength": self.max_length}
        if self.kind == "dims":
            return {"type": "string", "description": desc, "maxLength": 64,
                    "examples": ["104" if 1 in self.counts else "80x60"]}
        s: dict[str, Any] = {"type": self.kind, "description": desc}
        if self.minimum is not None:
            s["exclusiveMinimum" if self.exclusive_minimum else "minimum"] = self.minimum
        if self.maximum is not None:
            s["maximum"] = self.maximum
        return s


def _unwrap(annotation: Any) -> Any:
    """``X | None`` -> ``X``."""
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return annotation


def _spec(name: str, info: Any, default: Any) -> FieldSpec:
    ann = _unwrap(info.annotation)
    desc = HINTS.get(name) or info.description or name.replace("_", " ")
    lo = hi = None
    excl = False
    longest = None
    for m in info.metadata:
        if isinstance(m, at.MaxLen):
            longest = m.max_length
        elif isinstance(m, at.Ge):
            lo = m.ge
        elif isinstance(m, at.Gt):
            lo, excl = m.gt, True
        elif isinstance(m, at.Le):
            hi = m.le
        elif isinstance(m, at.Lt):
            hi = m.lt
    origin = typing.get_origin(ann)
    if origin is Literal:
        return FieldSpec(name, "choice", desc, default, tuple(typing.get_args(ann)))
    if ann is bool:
        return FieldSpec(name, "boolean", desc, default)
    if ann is str:
        return FieldSpec(name, "text", desc, default, max_length=longest)
    if ann is int:
        return FieldSpec(name, "integer", desc, default, minimum=lo, maximum=hi,
                         exclusive_minimum=excl)
    if ann is float:
        return FieldSpec(name, "number", desc, default, minimum=lo, maximum=hi,
                         exclusive_minimum=excl)
    if origin is tuple:
        args = typing.get_args(ann)
        counts = (1, 2, 3) if len(args) == 2 and args[1] is Ellipsis else (len(args),)
        return FieldSpec(name, "dims", desc, list(default) if default else default,
                         counts=counts)
    raise TypeError(f"DesignParams.{name}: no form kind for {ann!r}")


def field_specs() -> list[FieldSpec]:
    """One spec per field of DesignParams, in the model's order."""
    defaults = DesignParams().model_dump(mode="json")
    return [_spec(n, f, defaults[n]) for n, f in DesignParams.model_fields.items()]


SPECS: dict[str, FieldSpec] = {s.name: s for s in field_specs()}


# --- parsing text (form fields, CLI arguments) ---------------------------------------------
def parse_dims(text: str, counts: tuple[int, ...]) -> tuple[float, ...]:
    """'104', '100x60x50' or '100 x 60' (x, X, *, × or ,) as millimetres; raises ValueError."""
    parts = text.lower().replace("×", "x").replace("*", "x").replace(",", "x").split("x")
    try:
        values = tuple(float(p.strip().removesuffix("mm").strip()) for p in parts)
    except ValueError:
        raise ValueError("must be numbers of mm separated by 'x', e.g. "
                         f"{'100x60x50' if 3 in counts else '80x60'}") from None
    if len(values) not in counts:
        want = " or ".join(str(c) for c in counts)
        raise ValueError(f"takes {want} number(s), got {len(values)}")
    if any(not math.isfinite(v) or v <= 0 for v in values):
        raise ValueError("must be positive, finite millimetres")
    return values


_TRUE = {"1", "true", "yes", "on"}
_FALSE = {"0", "false", "no", "off"}


def parse_value(spec: FieldSpec, text: str) -> Any:
    """One field's text as its value; raises ValueError saying what is wrong."""
    if spec.kind == "text":  # kept as given (a code's text is exact), only bounded
        if spec.max_length is not None and len(text) > spec.max_length:
            raise ValueError(f"is too long ({len(text)} characters; at most "
                             f"{spec.max_length})")
        return text
    text = text.strip()
    if len(text) > 64:
        raise ValueError("is too long")
    if spec.kind == "dims":
        return parse_dims(text, spec.counts)
    if spec.kind == "boolean":
        if text.lower() in _TRUE:
            return True
        if text.lower() in _FALSE:
            return False
        raise ValueError("must be true or false")
    if spec.kind == "integer":
        try:
            return int(text)
        except ValueError:
            raise ValueError("must be a whole number") from None
    if spec.kind == "number":
        try:
            v = float(text)
        except ValueError:
            raise ValueError("must be a number") from None
        if not math.isfinite(v):
            raise ValueError("must be a finite number")
        return v
    if text not in spec.choices:
        raise ValueError(f"unknown {spec.name} {text!r}; choose one of {', '.join(spec.choices)}")
    return text


def error(field: str, msg: str, value: Any = None) -> dict[str, Any]:
    """One entry of FastAPI's 422 body: {"loc": [...], "msg": ..., "type": ...}."""
    e: dict[str, Any] = {"loc": ["body", field], "msg": msg, "type": "value_error"}
    if isinstance(value, str) and len(value) <= 200:
        e["input"] = value
    return e


def build_params(fields: dict[str, str]) -> DesignParams:
    """Text fields (empty ones ignored) on top of their preset; raises RequestValidationError
    with one entry per wrong field, in FastAPI's 422 shape."""
    from fastapi.exceptions import RequestValidationError  # not at import: the CLI uses SPECS

    from worker.engine.geometry.shapes import resolve_size

    errors: list[dict[str, Any]] = []
    values: dict[str, Any] = {}
    for name, text in fields.items():
        spec = SPECS.get(name)
        if spec is None:
            errors.append(error(name, f"{name}: not a design parameter"))
            continue
        if text is None or not str(text).strip():
            continue
        try:
            values[name] = parse_value(spec, str(text))
        except ValueError as exc:
            errors.append(error(name, f"{name} {exc}", text))
    if errors:
        raise RequestValidationError(errors)
    preset = values.pop("preset", "standard")
    shape = values.setdefault("shape", "hemisphere")
    try:
        values["size_mm"] = resolve_size(shape, values.get("size_mm"))
    except ValueError as exc:
        raise RequestValidationError([error("size_mm", str(exc), fields.get("size_mm"))]
                                     ) from None
    try:
        return DesignParams.from_preset(preset, **values)
    except ValidationError as exc:
        for e in exc.errors(include_url=False, include_context=False):
            name = str(e["loc"][0]) if e["loc"] else "params"
            msg = e["msg"].removeprefix("Value error, ")
            errors.append(error(name, f"{name}: {msg}" if e["loc"] else msg,
                                fields.get(name)))
        raise RequestValidationError(errors) from None
    except ValueError as exc:
        raise RequestValidationError([error("params", str(exc))]) from None
