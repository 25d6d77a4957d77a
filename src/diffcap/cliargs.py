"""Command-line options from typed dataclasses, and dataclasses back from the parsed options.

Each field of a dataclass becomes one option, ``--field-name``; its help is the field's
attribute docstring (the string literal right after the field, read from the class source);
``Literal[...]`` gives its choices; a ``bool`` that defaults to True becomes ``--no-field-name``
(store_false), one that defaults to False ``--field-name`` (store_true); ``X | None`` is an
``X`` defaulting to None; a field without a default is a required option. A command may
override, per field, what it shows (:class:`Opt`: another default, required, extra option
strings, a ``type=`` parser that validates at parse time, a positional argument).
:func:`from_args` builds the dataclass back from the parsed namespace. Fields of several
dataclasses that share a name share one option (add it once: ``skip`` it on the others).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import re
import textwrap
import types
import typing
from collections.abc import Callable, Sequence
from typing import Any, Literal

from diffcap.errors import InputError

_MISSING = dataclasses.MISSING
_FROM_FIELD: Any = object()  # an Opt value not given: the field's own


@dataclasses.dataclass(frozen=True)
class Opt:
    """How one command shows one field; what is not set here comes from the field."""

    default: Any = _FROM_FIELD
    required: bool | None = None
    aliases: tuple[str, ...] = ()
    """Extra option strings, e.g. ``("--precision",)``."""
    type: Callable[[str], Any] | None = None
    """Parses (and validates) the text; raise ``argparse.ArgumentTypeError`` (see :func:`checked`)."""
    choices: Sequence | None = None
    help: str | None = None
    metavar: str | None = None
    positional: bool = False


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstring of each field of dataclass ``cls`` (and of its dataclass bases)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):  # no source (e.g. made at run time)
            continue
        body = next(n for n in ast.walk(tree) if isinstance(n, ast.ClassDef)).body
        for node, after in zip(body, body[1:], strict=False):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                    and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
                    and isinstance(after.value.value, str)):
                docs[node.target.id] = inspect.cleandoc(after.value.value)
    return docs


def _plain(doc: str) -> str:
    """A docstring as help text: reST roles and literals unwrapped, ``%`` escaped for argparse."""
    doc = re.sub(r":\w+:`(~?)([^`]+)`", lambda m: m[2].rsplit(".", 1)[-1] if m[1] else m[2], doc)
    return " ".join(doc.replace("``", "").split()).replace("%", "%%")


def _unwrap(t: Any) -> Any:
    """``X | None`` -> X (the None is the field's default); anything else as it is."""
    if typing.get_origin(t) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(t) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return t


def checked(parse: Callable[[str], Any]) -> Callable[[str], Any]:
    """An argparse ``type=`` from ``parse``, whose ValueError becomes a usage error (exit 2)."""

    def convert(text: str) -> Any:
        try:
            return parse(text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    convert.__name__ = getattr(parse, "__name__", "value")
    return convert


def validated(check: Callable[[str], Any]) -> Callable[[str], str]:
    """An argparse ``type=`` that keeps the text itself, once ``check`` (raising ValueError) accepts it."""

    def keep(text: str) -> str:
        check(text)
        return text

    keep.__name__ = getattr(check, "__name__", "value")
    return checked(keep)


def add_options(parser: argparse.ArgumentParser, cls: type, /, only: Sequence[str] | None = None,
                skip: Sequence[str] = (), **opts: Opt) -> None:
    """Add one option per field of dataclass ``cls`` (``only`` these, in this order; not ``skip``);
    ``opts`` change how a field shows (:class:`Opt`)."""
    hints = typing.get_type_hints(cls)
    by_name = {f.name: f for f in dataclasses.fields(cls) if f.init}
    if unknown := (set(opts) | set(skip) | set(only or ())) - set(by_name):
        raise TypeError(f"{cls.__name__} has no field {sorted(unknown)}")
    for name in only or by_name:
        if name not in skip:
            flags, kw = _option(cls, by_name[name], hints[name], opts.get(name, Opt()))
            parser.add_argument(*flags, **kw)


def _option(cls: type, f: dataclasses.Field, hint: Any, o: Opt) -> tuple[list[str], dict[str, Any]]:
    """The option strings and ``add_argument`` keywords of field ``f``."""
    t = _unwrap(hint)
    default = o.default
    if default is _FROM_FIELD:
        default = f.default if f.default_factory is _MISSING else f.default_factory()
    flag = "--" + f.name.replace("_", "-")
    doc = o.help or _plain(field_docs(cls).get(f.name, "")) or f"{cls.__name__}.{f.name}."
    if t is bool and o.type is None:
        if default is True:
            flag, doc = "--no-" + flag[2:], f"Turn off: {doc[:1].lower()}{doc[1:]}"
        # "on"/"off" rather than the dest's True/False; "%(default).0s" stops argparse adding it.
        return [flag, *o.aliases], {
            "dest": f.name, "action": "store_false" if default is True else "store_true",
            "default": bool(default), "help": f"{doc} (default: {'on' if default else 'off'})%(default).0s"}
    choices = o.choices
    if typing.get_origin(t) is Literal:
        choices = choices or typing.get_args(t)
        t = type(choices[0])
    if o.type is None and t not in (int, float, str):
        raise TypeError(f"{cls.__name__}.{f.name}: {t} needs a type= parser (Opt(type=...))")
    kw: dict[str, Any] = {"type": o.type or t, "choices": choices, "help": doc, "metavar": o.metavar}
    if o.positional:
        return [f.name], kw
    required = default is _MISSING if o.required is None else o.required
    kw.update(dest=f.name, required=required,
              default=argparse.SUPPRESS if required or default is _MISSING else default)
    return [flag, *o.aliases], kw


def from_args(cls: type, ns: argparse.Namespace, **fixed: Any) -> Any:
    """An instance of dataclass ``cls`` from the parsed options (``fixed`` values win); a field
    the command has no option for keeps its default. A value the class refuses (ValueError in
    its ``__post_init__``) is an :class:`~diffcap.errors.InputError`."""
    kwargs = {f.name: getattr(ns, f.name) for f in dataclasses.fields(cls) if f.init and hasattr(ns, f.name)}
    try:
        return cls(**(kwargs | fixed))
    except InputError:
        raise
    except ValueError as e:
        raise InputError(cls.__name__, str(e)) from None
