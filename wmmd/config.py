"""Strict configuration: YAML mapped onto typed, frozen option dataclasses.

Every layer declares its options as a frozen dataclass whose fields carry their type, a
default (a field without one is required) and ``metadata`` with ``doc``, and optionally
``unit``, ``min`` and ``max``. A layer that must not import this module (``wmmd.fnn``
imports only numpy) gives its dataclass a ``from_mapping(data, path)`` that validates
itself and raises ``ValueError`` naming the key path; its message is passed on.

This module maps a YAML document onto such a tree and refuses, with the file, the key path,
the value and what was expected: unknown keys, wrong types, missing required keys and
out-of-range values. Nothing is half-built: a configuration either loads whole or raises
:class:`ConfigError`.

It knows no section of ``wmmd.yaml``: the daemon's tree is ``wmmd/options.py``, which the
``*/options.py`` modules of the parts fill. The names stay as they are (no rename): this
module is the configuration-file machinery (load, layer, map, refuse, document) any layer
may use, ``wmmd.options`` the daemon's options; each says so here.
"""

from __future__ import annotations

import ast
import dataclasses
import enum
import hashlib
import inspect
import itertools
import math
import textwrap
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin, get_type_hints

import yaml

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration that cannot be used; ``str()`` names file, key path and problem."""

    def __init__(self, file: str, path: str, message: str) -> None:
        self.file = file
        self.path = path
        super().__init__(f"{file}: {path}: {message}" if path else f"{file}: {message}")


def load_yaml(path: Path) -> Any:
    """Read one YAML document; raise ConfigError on a missing or malformed file."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(str(path), "", f"cannot read: {exc.strerror}") from exc
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ConfigError(str(path), "", f"not valid YAML{where}: {exc}") from exc


def _merge(base: Any, over: Any) -> Any:
    """``over`` laid onto ``base``: mappings merge key by key, anything else replaces."""
    if isinstance(base, dict) and isinstance(over, dict):
        out = dict(base)
        for key, value in over.items():
            out[key] = _merge(base[key], value) if key in base else value
        return out
    return over


def load_layered(path: Path, _seen: tuple[Path, ...] = ()) -> Any:
    """The YAML document of ``path`` with the file its ``base:`` key names (relative to
    ``path``'s directory) merged underneath, recursively: a file may override only what
    differs from another (the service's configuration overrides the robot's)."""
    data = load_yaml(path)
    if not isinstance(data, dict) or "base" not in data:
        return data
    base = data.pop("base")
    if not isinstance(base, str):
        raise ConfigError(str(path), "base", f"got {base!r}, expected a file name")
    base_path = (path.parent / base).resolve()
    if base_path in _seen or base_path == path.resolve():
        raise ConfigError(str(path), "base", f"{base_path} includes itself")
    return _merge(load_layered(base_path, (*_seen, path.resolve())), data)


def build(cls: type[T], data: Any, file: str = "<config>", path: str = "") -> T:
    """Build dataclass ``cls`` from plain YAML data, validating every field."""
    return typing.cast(T, _convert(cls, data, file, path))


def digest(data: Any) -> str:
    """A short, stable digest of plain configuration data (for status and identity)."""
    text = yaml.safe_dump(data, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _describe(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return "one of " + ", ".join(repr(m.value) for m in tp)
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    if origin in (tuple, list):
        return "a list"
    if origin is dict:
        return "a mapping"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) for a in get_args(tp))
    return {float: "a number", int: "an integer", bool: "true or false", str: "a string",
            type(None): "null"}.get(tp, str(tp))


def _fail(file: str, path: str, value: Any, tp: Any) -> typing.NoReturn:
    raise ConfigError(file, path, f"got {value!r}, expected {_describe(tp)}")


def _convert(tp: Any, value: Any, file: str, path: str) -> Any:
    origin = get_origin(tp)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return _convert_dataclass(tp, value, file, path)
    if origin in (typing.Union, types.UnionType):
        return _convert_union(tp, value, file, path)
    if origin is Literal:
        if value in get_args(tp) and not isinstance(value, bool):
            return value
        _fail(file, path, value, tp)
    if origin is tuple:
        return _convert_tuple(tp, value, file, path)
    if origin is dict:
        return _convert_dict(tp, value, file, path)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        try:
            return tp(value)
        except ValueError:
            _fail(file, path, value, tp)
    return _convert_scalar(tp, value, file, path)


def _convert_scalar(tp: Any, value: Any, file: str, path: str) -> Any:
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            _fail(file, path, value, tp)
        if math.isnan(value):
            raise ConfigError(file, path, "got NaN, expected a number")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            _fail(file, path, value, tp)
        return value
    if tp is bool or tp is str:
        if not isinstance(value, tp):
            _fail(file, path, value, tp)
        return value
    if tp is type(None):
        if value is not None:
            _fail(file, path, value, tp)
        return None
    raise TypeError(f"unsupported option type {tp!r} at {path}")


def _convert_union(tp: Any, value: Any, file: str, path: str) -> Any:
    args = get_args(tp)
    if value is None and type(None) in args:
        return None
    errors: list[ConfigError] = []
    for arg in args:
        if arg is type(None):
            continue
        try:
            return _convert(arg, value, file, path)
        except ConfigError as exc:
            errors.append(exc)
    if len(errors) == 1:
        raise errors[0]
    _fail(file, path, value, tp)


def _convert_tuple(tp: Any, value: Any, file: str, path: str) -> tuple[Any, ...]:
    if not isinstance(value, list | tuple):
        _fail(file, path, value, tp)
    args = get_args(tp)
    if args[1:] == (Ellipsis,):  # tuple[X, ...]: any number of X
        return tuple(_convert(args[0], v, file, f"{path}[{i}]") for i, v in enumerate(value))
    if len(value) != len(args):
        raise ConfigError(file, path, f"got {len(value)} items, expected {len(args)}")
    return tuple(_convert(a, v, file, f"{path}[{i}]")
                 for i, (a, v) in enumerate(zip(args, value, strict=True)))


def _convert_dict(tp: Any, value: Any, file: str, path: str) -> dict[str, Any]:
    if not isinstance(value, Mapping):
        _fail(file, path, value, tp)
    key_tp, val_tp = get_args(tp)
    out: dict[str, Any] = {}
    for k, v in value.items():
        key = _convert(key_tp, k, file, f"{path}.{k}" if path else str(k))
        out[key] = _convert(val_tp, v, file, f"{path}.{k}" if path else str(k))
    return out


def _convert_dataclass(cls: type[Any], value: Any, file: str, path: str) -> Any:
    if value is None:
        value = {}
    if not isinstance(value, Mapping):
        _fail(file, path, value, cls)
    own = getattr(cls, "from_mapping", None)
    if own is not None:  # a layer that may not import this module validates itself
        try:
            return own(value, path)
        except ValueError as exc:
            raise ConfigError(file, "", str(exc)) from exc
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    unknown = [k for k in value if k not in fields]
    if unknown:
        known = ", ".join(sorted(fields))
        raise ConfigError(file, _join(path, str(unknown[0])),
                          f"unknown key (known keys here: {known})")
    hints = get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        sub = _join(path, name)
        if name not in value:
            if (f.default is dataclasses.MISSING
                    and f.default_factory is dataclasses.MISSING):
                raise ConfigError(file, sub, f"missing required key ({_doc(f)})")
            continue
        kwargs[name] = _convert(hints[name], value[name], file, sub)
        _check_range(f, kwargs[name], file, sub)
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as exc:
        raise ConfigError(file, path, str(exc)) from exc


def _check_range(f: dataclasses.Field[Any], value: Any, file: str, path: str) -> None:
    lo, hi = f.metadata.get("min"), f.metadata.get("max")
    if isinstance(value, tuple):
        items = [(f"{path}[{i}]", v) for i, v in enumerate(value)]
    elif isinstance(value, dict):
        items = [(f"{path}.{k}", v) for k, v in value.items()]
    else:
        items = [(path, value)]
    for where, v in items:
        if not isinstance(v, int | float) or isinstance(v, bool):
            continue
        unit = f" {f.metadata['unit']}" if "unit" in f.metadata else ""
        if lo is not None and v < lo:
            raise ConfigError(file, where, f"got {v!r}, expected >= {lo}{unit}")
        if hi is not None and v > hi:
            raise ConfigError(file, where, f"got {v!r}, expected <= {hi}{unit}")


def _doc(f: dataclasses.Field[Any], cls: type[Any] | None = None) -> str:
    if "doc" in f.metadata:
        return str(f.metadata["doc"])
    return _attribute_docs(cls).get(f.name, f.name) if cls is not None else f.name


def _item_dataclass(tp: Any) -> type[Any] | None:
    """The dataclass of the items of a ``tuple[D, ...]`` or ``dict[str, D]``, else None."""
    args = get_args(tp)
    item = args[0] if get_origin(tp) is tuple else args[1] if get_origin(tp) is dict else None
    return item if dataclasses.is_dataclass(item) and isinstance(item, type) else None


def reference_markdown(cls: type[Any], skip: frozenset[str] = frozenset()) -> str:
    """The reference of ``cls`` as a Markdown table."""
    lines = ["| key | type | default | meaning |", "|---|---|---|---|"]
    for key, tp, default, doc in reference(cls, skip=skip):
        cells = [f"`{key}`", tp, f"`{default}`" if default else "", doc]
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines) + "\n"


def _attribute_docs(cls: type[Any]) -> dict[str, str]:
    """The string literal under each annotated field of ``cls``'s source (the attribute
    docstrings of a layer that documents its fields that way)."""
    try:
        tree = ast.parse(textwrap.dedent(inspect.getsource(cls)))
    except (OSError, TypeError):
        return {}
    body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
    docs: dict[str, str] = {}
    for node, nxt in itertools.pairwise(body):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def reference(cls: type[Any], prefix: str = "",
              skip: frozenset[str] = frozenset()) -> list[tuple[str, str, str, str]]:
    """Rows (key path, type, default, doc) documenting every option under ``cls``, but
    the key paths in ``skip``."""
    rows: list[tuple[str, str, str, str]] = []
    hints = get_type_hints(cls)
    for f in dataclasses.fields(cls):
        key = _join(prefix, f.name)
        if not f.init or key in skip:
            continue
        tp = hints[f.name]
        if dataclasses.is_dataclass(tp) and isinstance(tp, type):
            rows.append((key, "mapping", "", _doc(f, cls)))
            rows.extend(reference(tp, key, skip))
            continue
        item = _item_dataclass(tp)
        if item is not None:
            kind, sub = ("list", f"{key}[]") if get_origin(tp) is tuple else (
                "mapping", f"{key}.<name>")
            rows.append((key, f"a {kind} of mappings", "", _doc(f, cls)))
            rows.extend(reference(item, sub, skip))
            continue
        if f.default is not dataclasses.MISSING:
            default = repr(f.default.value if isinstance(f.default, enum.Enum) else f.default)
        elif f.default_factory is not dataclasses.MISSING:
            default = "(see file)"
        else:
            default = "required"
        unit = f" [{f.metadata['unit']}]" if "unit" in f.metadata else ""
        rows.append((key, _describe(tp), default, _doc(f, cls) + unit))
    return rows
