"""Config overrides (`--set`, `--train`, sweep spaces): checked against a dataclass before any work.

`check_overrides(cls, overrides, what)` is the one validator that `LabellerSpec.make_config`
(labeller configs), `PolicySpec.make_configs` (the policies' model and trainer configs) and
the sweep spaces use. It
rejects unknown fields and values whose type does not match the field's annotation, with one
line naming the field, the value and the expected type (a BenchError: exit code 2), so a typo
such as `--train iters=abc` fails before demos, labels or training start instead of ending in a
TypeError deep inside the trainer.

Values arrive as JSON (`parse_overrides`, the `--set`/`--train` parser), so the checks follow JSON's types:

- `bool` fields take only true/false; `int` fields take integers but not booleans;
- `float` fields also take integers (converted to float, so `lr=1` and `lr=1.0` hash alike),
  never NaN or infinity;
- `str` fields take strings; `X | None` also takes null;
- `tuple[...]` / `list[...]` fields take JSON arrays (converted to the field's container, items
  checked), `dict[...]` fields take JSON objects;
- annotations this module does not know (Any, classes) accept any value: the dataclass's own
  `__post_init__` still checks ranges and choices.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
import types
import typing
from collections.abc import Mapping, Sequence
from typing import Any

from bench.errors import BenchError

_UNCHECKED = object()  # marker: the annotation is not one we check


def check_overrides(
    cls: type, overrides: Mapping[str, Any] | None, what: str, also: Sequence[str] = ()
) -> dict[str, Any]:
    """Validate `overrides` against dataclass `cls`; returns them with JSON values converted.

    `what` names the config in messages (e.g. "awe", "train"); `also`: further names the same
    option accepts (routed to another config), listed among the valid ones. Raises BenchError
    on an unknown field or a value of the wrong type.
    """
    hints = field_types(cls)
    bad = sorted(set(overrides or {}) - set(hints))
    if bad:
        raise BenchError(
            f"{what}: unknown config field(s) {', '.join(bad)}; "
            f"valid: {', '.join(sorted([*hints, *also])) or '(none)'}"
        )
    return {k: _coerce(what, k, v, hints[k]) for k, v in (overrides or {}).items()}


@functools.cache
def field_types(cls: type) -> dict[str, Any]:
    """Field name -> resolved type annotation of dataclass `cls` (string annotations evaluated)."""
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    hints = typing.get_type_hints(cls)
    return {f.name: hints.get(f.name, Any) for f in dataclasses.fields(cls) if f.init}


def _coerce(what: str, name: str, value: Any, tp: Any) -> Any:
    out = _convert(value, tp)
    if out is _UNCHECKED:
        raise BenchError(
            f"{what}: {name}={value!r} is a {_json_type(value)}, expected {_type_name(tp)}"
        )
    return out


def _convert(value: Any, tp: Any) -> Any:
    """`value` as type `tp`, or _UNCHECKED when it does not fit (unknown annotations pass)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if tp is Any or isinstance(tp, typing.TypeVar):
        return value
    if origin in (typing.Union, types.UnionType):
        return _convert_union(value, args)
    if origin is typing.Literal:
        return value if value in args else _UNCHECKED
    if origin in (tuple, list) or tp in (tuple, list):
        return _convert_sequence(value, origin or tp, args)
    if origin is dict or tp is dict:
        return value if isinstance(value, dict) else _UNCHECKED
    if tp is type(None):
        return value if value is None else _UNCHECKED
    return _convert_scalar(value, tp)


def _convert_union(value: Any, args: tuple[Any, ...]) -> Any:
    for a in args:
        out = _convert(value, a)
        if out is not _UNCHECKED:
            return out
    return _UNCHECKED


def _convert_sequence(value: Any, container: type, args: tuple[Any, ...]) -> Any:
    if not isinstance(value, list | tuple):
        return _UNCHECKED
    if container is tuple and len(args) == 2 and args[1] is Ellipsis:
        item_types: list[Any] = [args[0]] * len(value)
    elif container is tuple and args:
        if len(args) != len(value):
            return _UNCHECKED
        item_types = list(args)
    else:
        item_types = [args[0] if args else Any] * len(value)
    items = [_convert(v, t) for v, t in zip(value, item_types, strict=True)]
    return _UNCHECKED if any(i is _UNCHECKED for i in items) else container(items)


def _convert_scalar(value: Any, tp: Any) -> Any:
    if tp is bool:
        return value if isinstance(value, bool) else _UNCHECKED
    if tp is int:
        return value if isinstance(value, int) and not isinstance(value, bool) else _UNCHECKED
    if tp is float:
        if not isinstance(value, int | float) or isinstance(value, bool):
            return _UNCHECKED
        try:
            out = float(value)
        except OverflowError:  # an integer beyond float's range
            return _UNCHECKED
        return out if math.isfinite(out) else _UNCHECKED
    if tp is str:
        return value if isinstance(value, str) else _UNCHECKED
    return value  # classes and other annotations: left to the dataclass's own checks


def _type_name(tp: Any) -> str:
    """'int', 'float | null', 'tuple[int, ...]': the expected type as a message shows it."""
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        return " | ".join(_type_name(a) for a in typing.get_args(tp))
    if tp is type(None):
        return "null"
    if typing.get_args(tp):
        return str(tp).replace("typing.", "")
    return str(getattr(tp, "__name__", tp))


def _json_type(value: Any) -> str:
    if isinstance(value, bool):
        return "bool"
    if value is None:
        return "null"
    if isinstance(value, float) and not math.isfinite(value):
        return "non-finite float"
    return {int: "int", float: "float", str: "string", list: "list", dict: "object"}.get(
        type(value), type(value).__name__
    )


def parse_overrides(items: list[str] | None) -> dict:
    """['k=1', 'name="x"', 'flag=true'] -> {'k': 1, 'name': 'x', 'flag': True} (bare strings allowed)."""
    out = {}
    for it in items or []:
        if "=" not in it:
            raise BenchError(f"override {it!r} must look like KEY=VALUE")
        k, v = it.split("=", 1)
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v
        except ValueError:  # an integer of more digits than Python converts
            raise BenchError(
                f"override {k.strip()}: the value ({len(v)} characters) is too large"
            ) from None
    return out
