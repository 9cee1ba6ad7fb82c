"""The one way to build a frozen config dataclass: from a TOML/JSON table with ``dacite`` in
strict mode (:func:`dataclass_from_mapping`), and from a command line with ``tyro``
(:func:`cli_from_dataclass`, each flag declared once, as the field it fills).

:func:`dataclass_from_mapping` is every config loader of comms, autonomy and experiments
(sitl, which imports no other package of ours, calls dacite itself for its flat scenario
table: strict, lists to tuples, types checked, without the hooks below). What it guarantees,
at every level of nesting (a dataclass field, or dataclasses in a tuple):

- unknown keys fail with the sorted allowed ones (``init=False`` fields are not allowed:
  derived values are recomputed, never read);
- every value is type-checked against its annotation, and a wrong one fails naming the
  dotted field path; a string is never split into a tuple, ``true`` is not a number;
- JSON/TOML lists fill tuple fields, ints fill float fields (as floats), and integer-keyed
  tables (TOML keys are strings) get int keys.

Errors are raised as the caller's exception type, so each loader keeps its own.
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from collections.abc import Mapping
from typing import Any, Callable

import dacite
from dacite.types import is_generic_collection

__all__ = ["cli_from_dataclass", "dataclass_from_mapping", "text_flag"]


class _Refused(dacite.DaciteFieldError):
    """A table refused by a type hook; dacite prefixes the field path as it unwinds."""

    def __init__(self, reason: str):
        super().__init__()
        self.reason = reason


def _check_table(cls: type, data: Any) -> Any:
    if isinstance(data, cls):
        return data
    if not isinstance(data, Mapping):
        raise _Refused(f"must be a table of {cls.__name__} keys, got {data!r}")
    allowed = sorted(f.name for f in dataclasses.fields(cls) if f.init)
    unknown = sorted(set(data) - set(allowed), key=str)
    if unknown:
        raise _Refused(f"unknown keys {unknown}; allowed keys are {allowed}")
    return data


def _number(kind: type) -> Callable[[Any], Any]:
    def hook(v: Any) -> Any:
        if isinstance(v, bool):
            raise dacite.WrongTypeError(field_type=kind, value=v)
        return float(v) if kind is float and isinstance(v, int) else v
    return hook


def _collection(type_: Any) -> Callable[[Any], Any]:
    int_keys = issubclass(typing.get_origin(type_), Mapping) and typing.get_args(type_)[:1] == (int,)

    def hook(v: Any) -> Any:
        if isinstance(v, (str, bytes)):  # dacite would turn "ab" into ('a', 'b')
            raise dacite.WrongTypeError(field_type=type_, value=v)
        if int_keys and isinstance(v, Mapping):
            return {int(k) if isinstance(k, str) and k.lstrip("-").isdigit() else k: x for k, x in v.items()}
        return v
    return hook


def _hooks(type_: Any, out: dict) -> dict:
    """Type hooks for ``type_`` and every type inside it (fields of nested dataclasses too)."""
    if type_ in out:
        return out
    if dataclasses.is_dataclass(type_):
        out[type_] = functools.partial(_check_table, type_)
        for t in typing.get_type_hints(type_).values():
            _hooks(t, out)
    elif type_ in (int, float):
        out[type_] = _number(type_)
    elif is_generic_collection(type_):
        out[type_] = _collection(type_)
    for t in typing.get_args(type_):
        if t is not Ellipsis:
            _hooks(t, out)
    return out


@functools.cache
def _config(cls: type) -> dacite.Config:
    return dacite.Config(type_hooks=_hooks(cls, {}), cast=[tuple], strict=True, check_types=True)


def _type_name(t: Any) -> str:
    return str(t) if typing.get_args(t) else getattr(t, "__name__", str(t))


def dataclass_from_mapping(cls: type, data: Mapping[str, Any], where: str, error: type[Exception] = ValueError):
    """Build the frozen dataclass ``cls`` from a TOML/JSON table, strictly (see the module).

    Every refusal is raised as ``error`` with a message that starts with ``where`` and the
    dotted path of the field: ``EnvConfig.reward: unknown keys ['x']; allowed keys are [...]``,
    ``EnvConfig.reward.hit_slope must be float, got 'steep'``; what ``__post_init__`` raises
    passes through unchanged.
    """
    try:
        return dacite.from_dict(cls, _check_table(cls, data), _config(cls))
    except dacite.DaciteError as e:
        path = getattr(e, "field_path", None)
        at = f"{where}.{path}" if path else where
        if isinstance(e, dacite.WrongTypeError):
            raise error(f"{at} must be {_type_name(e.field_type)}, got {e.value!r}") from None
        if isinstance(e, dacite.MissingValueError):
            raise error(f"{at} is required") from None
        raise error(f"{at}: {e.reason if isinstance(e, _Refused) else e}") from None


# ---- command lines from the same dataclasses: tyro ------------------------------------------------

def text_flag(parse: Callable[[str], Any], show: Callable[[Any], str], metavar: str):
    """``Annotated[T, text_flag(...)]``: a flag whose one string ``parse`` turns into the field's
    value (a ValueError is the user's error, shown with the flag), and ``show`` turns a value
    (the default in ``--help``) back into that string: ``--radio HOST:PORT``, ``--target N,E``."""
    from tyro.constructors import PrimitiveConstructorSpec
    return PrimitiveConstructorSpec(nargs=1, metavar=metavar, instance_from_str=lambda args: parse(args[0]),
                                    is_instance=lambda _: True, str_from_instance=lambda v: [show(v)])


def cli_from_dataclass(cls: type, argv: list[str] | None, *, prog: str, description: str, default: Any = None):
    """Parse ``argv`` (None: ``sys.argv[1:]``) into the dataclass ``cls`` with tyro: one flag per
    field (``--field-name``, or the name its ``tyro.conf.arg`` gives), its docstring the help,
    bools as ``--x/--no-x``, fields of a nested dataclass without a prefix. Bad input (an unknown
    flag, a wrong type, a ValueError from ``__post_init__`` or a :func:`text_flag`) is printed
    with the flag it concerns and exits with status 2."""
    import tyro
    _join_docstring_lines()
    return tyro.cli(cls, args=argv, prog=prog, description=description, default=default,
                    config=(tyro.conf.OmitArgPrefixes,))


@functools.cache
def _join_docstring_lines() -> None:
    """tyro 1.0 joins a field docstring's lines before it dedents them, so each indented
    continuation line of ours became a line break in ``--help``: dedent first (the first line
    has no indent in an attribute docstring)."""
    from tyro import _strings
    join = _strings.remove_single_line_breaks
    _strings.remove_single_line_breaks = lambda text: join(_strings.dedent(text))
