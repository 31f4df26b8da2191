"""User options declared once: a dataclass field per option, its bounds and doc in `option(...)`.

`TrainConfig` (worker/rl/config.py) and `EvalSpec` (worker/rl/eval_spec.py)
declare every option as

    herd_size: int = option(10, low=0, high=MAX_HERD_SIZE, doc="m, adversaries in the herd.")

and everything else is derived from that one line: the range check of
`validate()` (`check`), the `rolah train` / `rolah evaluate` flags with their
help text (`add_arguments`, `values_from_args`, `flag_of`) and the REST API's
request models (server/schemas.py builds TrainSpec and EvalTests from
`options(cls)`, so /openapi.json, and the dashboard's form built from it,
carry the same bounds and docs). Only cross-field checks (a herd for the
herd methods, worst_k <= herd_size, the env's body names, the grid's syntax)
stay hand-written in the classes' `validate()` and `parse`.

An option's type is its field's annotation: bool, int, float, str,
`str | None`, `tuple[int, ...]` or `tuple[str, ...]` (a list in JSON, commas
on the command line). `low`/`high` bound a number or each item of a tuple,
`min_items`/`max_items` a tuple's length, `choices`, `pattern` (anchored,
`^...$`, as JSON Schema reads it) and `max_length` a string or each item.
`api=False` keeps an option out of the REST API (the worker chooses it, or
the API names it another way), `cli=False` off the command line. An option
whose users give another form than the one stored (the evaluation grid:
text, stored as a `Grid`) names that form in `wire`, its default in
`wire_default`, and the function turning it into the stored value in
`parse`, which is then the value's check. This module imports nothing
beyond the standard library: the API process loads it (docs/service.md).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, TypeVar, overload

T = TypeVar("T")

METADATA_KEY = "rolah.option"
"""The key of a dataclass field's `metadata` that holds its `Option`."""


@dataclass(frozen=True)
class Option:
    """One user option: its doc, bounds, and how the command line and the API see it."""

    doc: str
    """One line: the flag's help text and the API field's description."""
    low: int | float | None = None
    high: int | float | None = None
    choices: tuple[str, ...] | None = None
    pattern: str | None = None
    max_length: int | None = None
    min_items: int | None = None
    max_items: int | None = None
    flag: str | None = None
    """The command-line flag; None: `--` and the name with dashes (`--no-NAME` for a
    bool that defaults to true). A bool's flag always sets the opposite of its default."""
    metavar: str | None = None
    """The flag's value in `--help`; None: N (int), X (float), NAME (str)."""
    api: bool = True
    cli: bool = True
    wire: Any = None
    """The type users give when it is not the stored one (see the module doc)."""
    wire_default: Any = None
    parse: Callable[[Any], Any] | None = None
    # Filled in by `options(cls)` from the dataclass field:
    name: str = ""
    type: Any = None
    default: Any = None

    @property
    def base(self) -> Any:
        """The scalar type: the annotation without `| None` and without `tuple[..., ...]`."""
        return _shape(self.type)[0]

    @property
    def optional(self) -> bool:
        return _shape(self.type)[1]

    @property
    def is_tuple(self) -> bool:
        return _shape(self.type)[2]

    @property
    def user_shape(self) -> tuple[Any, bool, bool]:
        """(scalar type, optional, list) of the form users give (JSON, flags)."""
        return _shape(self.type if self.wire is None else self.wire)

    @property
    def cli_flag(self) -> str:
        if self.flag:
            return self.flag
        dashed = self.name.replace("_", "-")
        return f"--no-{dashed}" if self.base is bool and self.default is True else f"--{dashed}"

    @property
    def user_default(self) -> Any:
        """The default as users give it: JSON / command-line form (a list for a tuple)."""
        if self.wire is not None:
            return self.wire_default
        return list(self.default) if self.is_tuple else self.default


@overload
def option(default: T, *, doc: str, **kw: Any) -> T: ...
@overload
def option(*, factory: Callable[[], T], doc: str, **kw: Any) -> T: ...
def option(
    default: Any = dataclasses.MISSING,
    *,
    factory: Callable[[], Any] | None = None,
    doc: str,
    **kw: Any,
) -> Any:
    """A dataclass field declaring an option; `kw` are `Option`'s fields (low=, high=, ...)."""
    meta = {METADATA_KEY: Option(doc=doc, **kw)}
    if factory is not None:
        return dataclasses.field(default_factory=factory, metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


_DECLARED: dict[type, tuple[Option, ...]] = {}


def options(cls: type) -> tuple[Option, ...]:
    """The options a dataclass declares, in field order, with name, type and default set."""
    if cls not in _DECLARED:
        _DECLARED[cls] = _collect(cls)
    return _DECLARED[cls]


def _collect(cls: type) -> tuple[Option, ...]:
    hints = typing.get_type_hints(cls)
    found = []
    for f in dataclasses.fields(cls):
        declared = f.metadata.get(METADATA_KEY)
        if declared is None:
            continue
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            raise TypeError(f"option {cls.__name__}.{f.name} has no default")
        found.append(
            dataclasses.replace(declared, name=f.name, type=hints[f.name], default=default)
        )
    return tuple(found)


def option_of(cls: type, name: str) -> Option | None:
    return next((o for o in options(cls) if o.name == name), None)


# --- the one range checker -------------------------------------------------------------


def check(obj: object, error: Callable[[str, str], Exception]) -> None:
    """Check every declared option of `obj` against its type and bounds.

    Raises `error(name, message)` (ConfigError, SpecError) on the first bad value.
    """
    for o in options(type(obj)):
        check_value(o, getattr(obj, o.name), error)


def check_value(o: Option, value: object, error: Callable[[str, str], Exception]) -> None:
    base, optional, is_tuple = _shape(o.type)
    if value is None and optional:
        return
    if o.wire is not None:  # `parse` checked the user's form; only the stored type is left
        if not isinstance(value, base):
            raise error(o.name, f"expected {base.__name__}, got {value!r}")
        return
    if base is dict:
        if not isinstance(value, dict):
            raise error(o.name, f"must be an object, got {value!r}")
        return
    if is_tuple:
        if not isinstance(value, tuple | list):
            raise error(o.name, f"must be a list, got {value!r}")
        lo, hi = o.min_items or 0, o.max_items
        if len(value) < lo or (hi is not None and len(value) > hi):
            raise error(o.name, f"between {lo} and {hi} items, got {len(value)}")
        for item in value:
            _check_scalar(o, base, item, error)
        return
    _check_scalar(o, base, value, error)


def _check_scalar(
    o: Option, base: Any, value: object, error: Callable[[str, str], Exception]
) -> None:
    name = o.name
    if base is bool:
        if not isinstance(value, bool):
            raise error(name, f"must be true or false, got {value!r}")
        return
    if base is int or base is float:
        accepted: tuple[type, ...] = (int,) if base is int else (int, float)
        if isinstance(value, bool) or not isinstance(value, accepted):
            kind = "an integer" if base is int else "a number"
            raise error(name, f"must be {kind}, got {value!r}")
        assert isinstance(value, int | float)
        if not math.isfinite(value):
            raise error(name, f"must be finite, got {value}")
        low = -math.inf if o.low is None else o.low
        high = math.inf if o.high is None else o.high
        if not low <= value <= high:
            raise error(name, f"must be between {o.low} and {o.high}, got {value}")
        return
    if base is str:
        if not isinstance(value, str):
            raise error(name, f"must be a string, got {value!r}")
        if o.choices is not None and value not in o.choices:
            raise error(name, f"one of {list(o.choices)}, got {value!r}")
        if o.max_length is not None and len(value) > o.max_length:
            raise error(name, f"at most {o.max_length} characters")
        if o.pattern is not None and not re.fullmatch(o.pattern, value):
            raise error(name, f"must match {o.pattern}, got {value!r}")
        return
    raise TypeError(f"option {name}: unsupported type {o.type!r}")


# --- the command line --------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser, cls: type) -> None:
    """One flag per `cli` option of `cls`, its dest the option's name, its help the doc."""
    for o in options(cls):
        if not o.cli:
            continue
        help_text = _help(o)
        if o.base is bool and o.wire is None:
            action = "store_false" if o.default else "store_true"
            parser.add_argument(o.cli_flag, dest=o.name, action=action, help=help_text)
            continue
        kw: dict[str, Any] = {"dest": o.name, "default": o.user_default, "help": help_text}
        if o.metavar is not None:
            kw["metavar"] = o.metavar
        if o.wire is not None:
            kw["type"] = str
        elif o.is_tuple:
            kw["type"] = _comma_list(o.base)
            kw.setdefault("metavar", "{0},{0},...".format(_METAVAR[o.base]))
        else:
            kw["type"] = o.base
            if o.choices is not None:
                kw["choices"] = o.choices
            else:
                kw.setdefault("metavar", _METAVAR[o.base])
        parser.add_argument(o.cli_flag, **kw)


def values_from_args(cls: type, args: argparse.Namespace) -> dict[str, Any]:
    """The `cli` options' values from parsed flags, keyed by option name (users' form)."""
    return {o.name: getattr(args, o.name) for o in options(cls) if o.cli}


def flag_of(cls: type, name: str) -> str:
    """The flag of option `name`, for error messages; `--` and dashes for other names."""
    o = option_of(cls, name)
    return o.cli_flag if o is not None and o.cli else "--" + name.replace("_", "-")


_METAVAR = {int: "N", float: "X", str: "NAME"}


def _help(o: Option) -> str:
    parts = []
    if o.low is not None or o.high is not None:
        each = "each " if o.is_tuple else ""
        parts.append(f"{each}{_num(o.low)}..{_num(o.high)}")
    if o.min_items is not None or o.max_items is not None:
        parts.append(f"{o.min_items or 0}..{_num(o.max_items)} items")
    if o.base is not bool or o.wire is not None:
        d = o.user_default
        shown = ",".join(str(x) for x in d) if isinstance(d, list) else str(d)
        parts.append(f"default {'(none)' if d is None or shown == '' else shown}")
    if o.base is bool and o.wire is None:
        parts.append(f"sets {o.name} to {str(not o.default).lower()}")
    text = o.doc + (f" [{'; '.join(parts)}]" if parts else "")
    return text.replace("%", "%%")  # argparse %-formats help


def _num(x: int | float | None) -> str:
    return "" if x is None else str(x)


def _comma_list(item: type) -> Callable[[str], list[Any]]:
    def parse(text: str) -> list[Any]:
        try:
            return [item(x.strip()) for x in text.split(",") if x.strip()]
        except ValueError:
            msg = f"expected {item.__name__} values separated by commas, got {text!r}"
            raise argparse.ArgumentTypeError(msg) from None

    parse.__name__ = f"{item.__name__} list"  # argparse names the type in its errors
    return parse


# --- types -------------------------------------------------------------------------------


def _shape(tp: Any) -> tuple[Any, bool, bool]:
    """(scalar type, optional, tuple) of an annotation."""
    optional = False
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        optional = len(args) < len(typing.get_args(tp))
        (tp,) = args
    origin = typing.get_origin(tp)
    if origin is tuple:
        return typing.get_args(tp)[0], optional, True
    if origin is dict:
        return dict, optional, False
    return tp, optional, False


def stored_values(cls: type, values: dict[str, Any]) -> dict[str, Any]:
    """`values` in the users' form (JSON, flags) as `cls` stores them.

    A tuple option's list becomes a tuple; a `wire` option's value goes through its
    `parse` (which raises naming the option). Unknown keys pass through unchanged.
    """
    out = dict(values)
    for o in options(cls):
        if o.name not in out:
            continue
        if o.parse is not None:
            out[o.name] = o.parse(out[o.name])
        elif o.is_tuple and isinstance(out[o.name], list):
            out[o.name] = tuple(out[o.name])
    return out
