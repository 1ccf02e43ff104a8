"""Command lines generated from dataclasses, for the example scripts (standard library only,
so that ``--help`` answers before torch or MuJoCo is imported).

Each option is declared once: a dataclass field with its type and default, and its help
text in the string literal right below it, as cleanrl's scripts write them::

    @dataclasses.dataclass
    class Args:
        seed: int = 0
        \"\"\"training randomness and online rollout seeds\"\"\"

:func:`parse` turns that into ``--seed`` (underscores become dashes) with the annotation's
type and the default shown in ``--help``. A ``Literal`` gives the choices; ``X | None`` also
takes ``none`` (unless "none" is one of its choices); a ``bool`` becomes ``--flag`` /
``--no-flag`` (a ``bool`` that defaults to False: ``--flag`` alone);
``Annotated[X, function]`` parses the text with ``function``; a field without
a default is positional (``list[str]``: one or more). A field without help text is an error
when the parser is built.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import itertools
import sys
import textwrap
import types
import typing
from collections.abc import Callable, Mapping
from typing import Any

NONE_WORDS = ("none", "None")


def field_docs(cls: type) -> dict[str, str]:
    """``{field: the string literal right below it}`` from the class's source."""
    tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    body = tree.body[0].body  # type: ignore[attr-defined]
    docs = {}
    for node, after in itertools.pairwise(body):
        if (
            isinstance(node, ast.AnnAssign)
            and isinstance(node.target, ast.Name)
            and isinstance(after, ast.Expr)
            and isinstance(after.value, ast.Constant)
            and isinstance(after.value.value, str)
        ):
            docs[node.target.id] = " ".join(after.value.value.split())
    return docs


def _hints(cls: type) -> dict[str, Any]:
    module = sys.modules.get(cls.__module__)
    return typing.get_type_hints(cls, vars(module) if module else None, include_extras=True)


def _unwrap(hint: Any) -> tuple[Any, bool, Callable[[str], Any] | None]:
    """``(base type, whether None is allowed, a custom parse function or None)``."""
    optional = False
    if typing.get_origin(hint) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        optional = len(args) < len(typing.get_args(hint))
        hint = args[0] if len(args) == 1 else hint
    parser = None
    if typing.get_origin(hint) is typing.Annotated:
        hint, *extras = typing.get_args(hint)
        parser = next((e for e in extras if callable(e)), None)
    return hint, optional, parser


def show(value: Any) -> str:
    """A default as the command line spells it."""
    if value is None:
        return "none"
    if isinstance(value, tuple | list):
        return " ".join(show(v) for v in value)
    return str(value)


def _converter(base: Any, optional: bool, parser: Callable[[str], Any] | None) -> Callable:
    convert = parser or base
    choices: tuple[Any, ...] = ()
    if typing.get_origin(base) is typing.Literal:
        choices = typing.get_args(base)
        convert = type(choices[0])

    def parse_value(text: str) -> Any:
        if optional and text in NONE_WORDS and text not in choices:
            return None
        return convert(text)

    parse_value.__name__ = getattr(convert, "__name__", "value")
    return parse_value


def build_parser(
    cls: type,
    description: str,
    defaults: Mapping[str, str] | None = None,
    choices: Mapping[str, list[str]] | None = None,
) -> argparse.ArgumentParser:
    """An argparse parser with one option (or positional) per field of ``cls``;
    ``defaults`` replaces the shown default of some fields (e.g. "the preset's: ..."),
    ``choices`` gives the valid values of some ``str`` fields."""
    docs, hints = field_docs(cls), _hints(cls)
    parser = argparse.ArgumentParser(
        description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    for field in dataclasses.fields(cls):
        if field.name not in docs:
            raise TypeError(f"{cls.__name__}.{field.name} has no help text (a string below it)")
        base, optional, custom = _unwrap(hints[field.name])
        text = docs[field.name]
        kwargs: dict[str, Any] = {"help": text}
        if field.default is dataclasses.MISSING and field.default_factory is dataclasses.MISSING:
            if typing.get_origin(base) is list:
                kwargs.update(nargs="+", type=typing.get_args(base)[0])
            parser.add_argument(field.name, **kwargs)
            continue
        default = (
            field.default if field.default is not dataclasses.MISSING else field.default_factory()
        )  # type: ignore[misc]
        flag = "--" + field.name.replace("_", "-")
        kwargs["default"] = default
        if base is bool and default:
            kwargs["action"] = argparse.BooleanOptionalAction
            kwargs["help"] = f"{text} (default: {flag})"
        elif base is bool:
            kwargs["action"] = "store_true"
            kwargs["help"] = f"{text} (default: off)"
        else:
            kwargs["type"] = _converter(base, optional, custom)
            if typing.get_origin(base) is typing.Literal:
                kwargs["choices"] = list(typing.get_args(base))
            if field.name in (choices or {}):
                kwargs["choices"] = list(choices[field.name])  # type: ignore[index]
            shown = (defaults or {}).get(field.name, show(default))
            kwargs["help"] = f"{text} (default: {shown})"
        parser.add_argument(flag, dest=field.name, **kwargs)
    return parser


def parse(
    cls: type,
    argv: list[str] | None,
    description: str,
    defaults: Mapping[str, str] | None = None,
    choices: Mapping[str, list[str]] | None = None,
) -> Any:
    """``cls(**options)`` from ``argv`` (default: ``sys.argv[1:]``)."""
    namespace = build_parser(cls, description, defaults, choices).parse_args(argv)
    return cls(**vars(namespace))


def check_types(instance: Any) -> None:
    """Raise TypeError unless every field of the dataclass ``instance`` holds a value of its
    annotated type (ints, floats, str, bool, Literal, ``X | None``, ``tuple[X, ...]``)."""
    hints = _hints(type(instance))
    for field in dataclasses.fields(instance):
        value = getattr(instance, field.name)
        if not _matches(value, hints[field.name]):
            raise TypeError(
                f"{type(instance).__name__}.{field.name}: {value!r} is not a {hints[field.name]}"
            )


def _matches(value: Any, hint: Any) -> bool:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Annotated:
        return _matches(value, args[0])
    if origin in (typing.Union, types.UnionType):
        return any(_matches(value, a) for a in args)
    if origin is typing.Literal:
        return value in args
    if origin is tuple:
        return isinstance(value, tuple) and all(_matches(v, args[0]) for v in value)
    if hint is type(None):
        return value is None
    if hint is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, hint)
