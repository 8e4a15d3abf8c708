"""Command lines from dataclass configurations: one ``--flag`` per field, typed by the
field's default, documented by the field's attribute docstring (the string literal
written right under it), so that a configuration is described once."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import itertools
from collections.abc import Iterable
from typing import Any


def parse_bool(text: str) -> bool:
    """``true/false``-style flag values (``1/0``, ``yes/no``, ``on/off``)."""
    if text.lower() in ("1", "true", "yes", "on"):
        return True
    if text.lower() in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true/false, got {text!r}")


def field_docs(cls: type) -> dict[str, str]:
    """The attribute docstrings of a dataclass's fields, inherited ones included."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        body = ast.parse(inspect.getsource(klass)).body[0].body
        for node, doc in itertools.pairwise(body):
            name = getattr(getattr(node, "target", None), "id", None)
            if isinstance(node, ast.AnnAssign) and name is not None:
                if isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant):
                    docs[name] = " ".join(str(doc.value.value).split())
    return docs


_TYPES = {"float": float, "int": int, "str": str, "bool": parse_bool}


def _flag_type(f: dataclasses.Field, default: Any) -> Any:
    """The type a flag parses to: the default's, or for an optional field whose default
    is ``None`` (meaning "the library's default") the annotation's other type."""
    if default is not None:
        return parse_bool if isinstance(default, bool) else type(default)
    names = [part.strip() for part in str(f.type).split("|") if part.strip() != "None"]
    if len(names) != 1 or names[0] not in _TYPES:
        raise TypeError(f"field {f.name!r}: cannot make a flag of type {f.type!r}")
    return _TYPES[names[0]]


def add_config_flags(
    parser: argparse.ArgumentParser,
    cls: type,
    *,
    only: Iterable[str] | None = None,
    skip: Iterable[str] = (),
    choices: dict[str, tuple[Any, ...]] | None = None,
) -> None:
    """``--field-name`` for every field of ``cls`` (or the fields in ``only``) but
    ``skip``. The flags default to ``None``, meaning "not given" (see
    :func:`given_values`); their help shows the field's docstring and default."""
    docs, choices, skip = field_docs(cls), choices or {}, set(skip)
    wanted = None if only is None else set(only)
    for f in dataclasses.fields(cls):
        if f.name in skip or (wanted is not None and f.name not in wanted):
            continue
        default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
        kind = _flag_type(f, default)
        doc = docs.get(f.name, "")
        parser.add_argument(
            f"--{f.name.replace('_', '-')}",
            type=kind,
            default=None,
            choices=choices.get(f.name),
            help=f"{doc} (default: {'the library default' if default is None else default})"
            if doc
            else f"default: {default}",
        )


def given_values(args: argparse.Namespace, cls: type) -> dict[str, Any]:
    """The fields of ``cls`` given on the command line (flags of :func:`add_config_flags`)."""
    return {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(cls)
        if getattr(args, f.name, None) is not None
    }
