"""Command-line flags from a config dataclass's fields, and the config back from the flags.

    ap = argparse.ArgumentParser()
    flags.add(ap, TunerConfig, aliases={"duration_s": "--duration"})
    args = ap.parse_args()
    cfg = TunerConfig(**flags.values(args, TunerConfig))

Each field becomes `--field-name` (nested dataclass fields `--outer-inner`), typed by its
annotation, its default the dataclass's, its help the field's entry in the class docstring
(`name: text` lines). So a new config field is a new flag, with no map to keep by hand:
- `bool`: `--name` / `--no-name`;
- `int`, `float`, `str`: one value; `X | None`: one value or `none`;
- `tuple[str, ...]`: one or more values (`a b` or `a,b`); `str | tuple[str, ...]`: the
  same, one value given as a str;
- a nested frozen dataclass: its fields, prefixed;
- anything else (dicts, other dataclasses' instances such as a loss configuration): left
  to the script (`skip`), which builds it from flags of its own.
A field's valid `choices` are checked by the parser; the config's own validation still runs
when it is built (one-line errors through `cli`).
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import types
import typing
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

NONE = "none"


def _docstring_fields(cls: type) -> dict[str, str]:
    """{field: text} from a class docstring's `name: text` entries (continuation lines
    indented deeper), whitespace collapsed."""
    doc = cls.__doc__ or ""
    out: dict[str, str] = {}
    current = None
    for line in doc.splitlines():
        m = re.match(r"^(\s*)(\w+(?:,\s*\w+)*):\s+(.*)$", line)
        if m and (current is None or len(m.group(1)) <= current[1]):
            names = [n.strip() for n in m.group(2).split(",")]
            current = (names, len(m.group(1)))
            for n in names:
                out[n] = m.group(3)
        elif current is not None and line.strip() and line.startswith(" " * (current[1] + 1)):
            for n in current[0]:
                out[n] += " " + line.strip()
        else:
            current = None
    return {k: " ".join(v.split()) for k, v in out.items()}


def _classify(hint: Any) -> tuple[str, type | None, bool]:
    """(kind, scalar type, optional) of a field's type hint; kind "skip" if unsupported."""
    args = typing.get_args(hint)
    is_union = typing.get_origin(hint) in (typing.Union, types.UnionType)
    optional = is_union and type(None) in args
    members = [a for a in args if a is not type(None)] if is_union else [hint]
    if members == [bool]:
        return "bool", bool, optional
    if len(members) == 1 and members[0] in (int, float, str):
        return "scalar", members[0], optional
    tuples = [m for m in members if typing.get_origin(m) is tuple]
    if tuples and typing.get_args(tuples[0]) in ((str, ...), (int, ...), (float, ...)):
        scalar = typing.get_args(tuples[0])[0]
        if len(members) == 1:
            return "many", scalar, optional
        if members == [str, tuples[0]] or members == [tuples[0], str]:
            return "str_or_many", scalar, optional
    return "skip", None, optional


def _parse_scalar(scalar: type, optional: bool, none_values: Sequence[Any]):
    def parse(text: str):
        if optional and text.lower() == NONE:
            return None
        value = scalar(text)
        return None if optional and value in none_values else value

    parse.__name__ = scalar.__name__  # argparse names the type in its error message
    return parse


def _walk(cls: type, path: tuple[str, ...], skip: set[str]) -> Iterable[tuple[tuple, Any, Any]]:
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        full = (*path, f.name)
        if ".".join(full) in skip or not f.init:
            continue
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            yield from _walk(hint, full, skip)
        else:
            yield full, hint, cls


def add(
    ap: argparse.ArgumentParser | argparse._ArgumentGroup,
    cls: type,
    *,
    skip: Iterable[str] = (),
    aliases: Mapping[str, str | Sequence[str]] | None = None,
    choices: Mapping[str, Sequence[Any]] | None = None,
    helps: Mapping[str, str] | None = None,
    none_values: Mapping[str, Sequence[Any]] | None = None,
) -> None:
    """Add a flag for every field of `cls` (recursively into nested dataclasses).

    Fields are named by their dotted path ("estimator.name"). skip: fields left to the
    caller. aliases: extra flag names per field (older spellings keep working). choices:
    the valid values per field. helps: help text per field, in place of the docstring's.
    none_values: values of an optional field that also mean None (e.g. {"backtrack": (-1,)}).
    """
    aliases, choices = dict(aliases or {}), dict(choices or {})
    helps, none_values = dict(helps or {}), dict(none_values or {})
    defaults = cls()
    for path, hint, owner in _walk(cls, (), set(skip)):
        name = ".".join(path)
        kind, scalar, optional = _classify(hint)
        if kind == "skip":
            raise TypeError(f"flags.add: field {name!r} of type {hint} needs skip= or a flag")
        default = defaults
        for p in path:
            default = getattr(default, p)
        opts = ["--" + "-".join(path).replace("_", "-")]
        extra = aliases.get(name, ())
        opts += [extra] if isinstance(extra, str) else list(extra)
        text = helps.get(name, _docstring_fields(owner).get(path[-1], "")).replace("%", "%%")
        dest = flag_dest(cls, name)  # what `values` reads back
        kw: dict[str, Any] = {"dest": dest, "default": default, "help": text or f"({name})"}
        if kind == "bool":
            kw["action"] = argparse.BooleanOptionalAction
        else:
            kw["type"] = _parse_scalar(scalar, optional, none_values.get(name, ()))
            if kind != "scalar":
                kw["nargs"] = "+"
            if name in choices:
                kw["choices"] = list(choices[name]) + ([None] if optional else [])
            kw["metavar"] = name.rsplit(".", 1)[-1].upper()
            kw["help"] += " (default: %(default)s)"
        ap.add_argument(*opts, **kw)


def _split_commas(items: list) -> list:
    """["a,b", "c"] -> ["a", "b", "c"]: a list flag also takes the comma form."""
    out: list = []
    for item in items:
        out += (
            [p.strip() for p in item.split(",") if p.strip()] if isinstance(item, str) else [item]
        )
    return out


def values(args: argparse.Namespace, cls: type) -> dict[str, Any]:
    """The keyword arguments of `cls(...)` from flags that `add` made: every flagged field
    (nested dataclasses rebuilt from their flags); fields without a flag are left out."""
    return _build(cls, (), typing.get_type_hints(cls), args, cls)


def flag_dest(cls: type, name: str) -> str:
    """The argparse dest of field `name` (dotted for nested fields) of `cls`'s flags: apart
    from any flag the script adds itself (e.g. `ap.set_defaults(**{flag_dest(C, "n"): 4})`)."""
    return f"{cls.__name__}:{name}"


def _build(cls: type, path: tuple[str, ...], hints: dict, args, top: type) -> dict[str, Any]:
    kw: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        full = (*path, f.name)
        hint = hints[f.name]
        if dataclasses.is_dataclass(hint):
            inner = _build(hint, full, typing.get_type_hints(hint), args, top)
            if inner:
                kw[f.name] = hint(**inner)
            continue
        dest = flag_dest(top, ".".join(full))
        if not hasattr(args, dest):
            continue
        value = getattr(args, dest)
        kind = _classify(hint)[0]
        if kind in ("many", "str_or_many") and isinstance(value, list):
            value = tuple(_split_commas(value))
            if kind == "str_or_many" and len(value) == 1:
                value = value[0]
        kw[f.name] = value
    return kw
