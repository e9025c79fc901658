"""Typed study configurations: one parser, one override mechanism and one digest for every study.

A study's configuration is a frozen dataclass whose fields are scalars, tuples, nested frozen
dataclasses (the TOML tables) or a custom table (``predictors``).  Each field's metadata carries
its allowed range or choices and a description (``field_range``, ``field_choices``).  ``parse``
builds the dataclass from a TOML table and refuses unknown keys, wrong types, non-finite numbers
and out-of-range values with a ``ConfigError`` naming the dotted key, the value and what is
allowed.  ``set_key`` applies one ``--set key=value`` to a raw table before it is parsed, so an
override is validated exactly like the file.  ``to_dict`` / ``config_digest`` give the canonical
form a result records and the digest its resumable pieces are keyed by.  A field marked
``"path": True`` names a file or folder: relative, it is read against the folder of the config
file that gives it (``resolve_paths``); given by ``--set`` or in a table, against the working
folder.

Custom tables name a parser and a dumper in their metadata: ``{"parse": fn(raw, path),
"dump": fn(value)}`` (``predictor_table`` for ``[predictors.<name>]``).
"""
from __future__ import annotations

import dataclasses
import math
import os
import tomllib
import typing
from dataclasses import dataclass, field
from typing import Any

class ConfigError(ValueError):
    """A configuration value that cannot be accepted; the message names key, value and range."""


def field_range(lo, hi, lo_incl=True, hi_incl=True, doc=""):
    """Field metadata: allowed range [lo, hi] (bounds open or closed) and a description."""
    return {"range": (lo, hi, lo_incl, hi_incl), "doc": doc}


def field_choices(*options, doc=""):
    """Field metadata: the allowed values and a description."""
    return {"choices": options, "doc": doc}


def describe_range(lo, hi, lo_incl, hi_incl) -> str:
    return f"{'[' if lo_incl else '('}{lo}, {hi}{']' if hi_incl else ')'}"


def check_value(path: str, value, meta: dict) -> None:
    if "range" in meta:
        lo, hi, lo_incl, hi_incl = meta["range"]
        ok = (value >= lo if lo_incl else value > lo) and (value <= hi if hi_incl else value < hi)
        if not ok or (isinstance(value, float) and not math.isfinite(value)):
            raise ConfigError(f"{path} = {value!r} is out of range; allowed {describe_range(*meta['range'])}")
    if "choices" in meta and value not in meta["choices"]:
        raise ConfigError(f"{path} = {value!r} is not allowed; choose one of {list(meta['choices'])}")



NAME_DOC = "study name: names the result files (letters, digits, '_' or '-')"


@dataclass(frozen=True)
class Common:
    """The keys every study has at the top level of its TOML file."""

    kind: str = field(default="", metadata={"doc": "the study kind (``mocomp list`` shows them)"})
    name: str = field(default="study", metadata={"doc": NAME_DOC, "pattern": "name"})
    title: str = field(default="", metadata={"doc": "plot title"})
    seed: int = field(default=0, metadata=field_range(0, 2 ** 32 - 1, doc="root jax.random key"))
    dtype: str = field(default="float32", metadata=field_choices("float32", "float64",
                                                                 doc="floating-point precision"))


def _is_config_class(typ) -> bool:
    return isinstance(typ, type) and dataclasses.is_dataclass(typ)


def coerce(path: str, value, typ):
    """``value`` as ``typ`` (bool, int, float, str, tuple[X, ...], tuple[X, Y]); else ConfigError."""
    origin = typing.get_origin(typ)
    if typ is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{path} = {value!r} must be true or false")
        return value
    if typ is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{path} = {value!r} must be an integer")
        return value
    if typ is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{path} = {value!r} must be a number")
        if not math.isfinite(value):
            raise ConfigError(f"{path} = {value!r} must be a finite number")
        return float(value)
    if typ is str:
        if not isinstance(value, str):
            raise ConfigError(f"{path} = {value!r} must be a string")
        return value
    if origin is tuple:
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{path} = {value!r} must be a list")
        args = typing.get_args(typ)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(coerce(f"{path}[{i}]", v, args[0]) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{path} = {value!r} must be a list of {len(args)} values")
        return tuple(coerce(f"{path}[{i}]", v, a) for i, (v, a) in enumerate(zip(value, args)))
    raise TypeError(f"unsupported field type {typ} at {path}")


def _check(path: str, value, meta: dict) -> None:
    if isinstance(value, tuple):
        for i, v in enumerate(value):
            if not isinstance(v, tuple):
                check_value(f"{path}[{i}]", v, meta)
        return
    check_value(path, value, meta)
    if meta.get("pattern") == "name":
        check_name(path, value)


def check_field(cls, name: str, path: str, value):
    """``value`` coerced to the type of field ``name`` of the config class ``cls`` and checked
    against its metadata (range, choices) as a config file's value would be; errors name
    ``path`` (a command-line option, say).  Returns the coerced value."""
    f = {f.name: f for f in dataclasses.fields(cls)}[name]
    value = coerce(path, value, typing.get_type_hints(cls)[name])
    _check(path, value, dict(f.metadata))
    return value


def check_name(path: str, value) -> None:
    """Refuse a name that cannot name files: letters, digits, '_' or '-' only (no '/', no '.',
    not empty), so ``<out>/<name>.csv`` stays a plain file of ``<out>``."""
    if not (isinstance(value, str) and value and value.replace("_", "").replace("-", "").isalnum()):
        raise ConfigError(f"{path} = {value!r} must be letters, digits, '_' or '-' (it names files)")


def parse(cls, data: Any, path: str = ""):
    """Build the config dataclass ``cls`` from the TOML table ``data``; errors name ``path.key``."""
    where = path or "the configuration"
    if not isinstance(data, dict):
        raise ConfigError(f"{where} must be a table, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        scope = f"{path}: unknown key(s)" if path else "unknown top-level key(s)"
        raise ConfigError(f"{scope} {unknown}; allowed keys {sorted(fields)}")
    kwargs = {}
    for name, f in fields.items():
        key = f"{path}.{name}" if path else name
        meta = dict(f.metadata)
        if name not in data:
            if "parse" in meta and "default_raw" in meta:  # a custom table's default, parsed too
                kwargs[name] = meta["parse"](meta["default_raw"], key)
            continue
        typ = hints[name]
        if "parse" in meta:
            kwargs[name] = meta["parse"](data[name], key)
        elif _is_config_class(typ):
            kwargs[name] = parse(typ, data[name], key)
        else:
            value = coerce(key, data[name], typ)
            _check(key, value, meta)
            kwargs[name] = value
    return cls(**kwargs)


def resolve_paths(cls, data: Any, base) -> Any:
    """A copy of the raw table ``data`` in which every relative path of a field marked
    ``"path": True`` is read against the folder ``base`` (the config file's own), written relative
    to the working folder (so it stays free of machine paths). Empty and absolute values, and
    anything that is not a string, are left as they are (``parse`` checks them)."""
    if not isinstance(data, dict):
        return data
    hints = typing.get_type_hints(cls)
    out = dict(data)
    for f in dataclasses.fields(cls):
        if f.name not in data or "parse" in f.metadata:
            continue
        value = data[f.name]
        if _is_config_class(hints[f.name]):
            out[f.name] = resolve_paths(hints[f.name], value, base)
        elif f.metadata.get("path") and isinstance(value, str) and value and not os.path.isabs(value):
            out[f.name] = os.path.relpath(os.path.join(base, value))
    return out


def to_dict(cfg) -> dict:
    """The canonical JSON-able form of a config (tuples as lists, custom tables dumped)."""
    out = {}
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if "dump" in f.metadata:
            out[f.name] = f.metadata["dump"](value)
        elif dataclasses.is_dataclass(value):
            out[f.name] = to_dict(value)
        else:
            out[f.name] = _plain(value)
    return out


def _plain(v):
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    return v


# ---- --set KEY=VALUE -------------------------------------------------------------------------

def parse_value(text: str):
    """A command-line value read as TOML (``2``, ``1.5e-3``, ``true``, ``[1, 2]``, ``"x"``, ``nan``);
    anything TOML cannot read is taken as a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def known_key(cls, parts: list[str]) -> bool:
    """Whether the dotted key ``parts`` exists in the config class ``cls`` (custom tables, such as
    ``predictors``, accept any sub-key: their own parser checks it)."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    head, rest = parts[0], parts[1:]
    if head not in fields:
        return False
    if "parse" in fields[head].metadata:
        return True
    if _is_config_class(hints[head]):
        return bool(rest) and known_key(hints[head], rest)
    return not rest


def _table_class(cls, parts: list[str]):
    """The config class of the table at dotted key ``parts``, or None if it is not a table."""
    for p in parts:
        hints = typing.get_type_hints(cls)
        names = {f.name for f in dataclasses.fields(cls)}
        if p not in names or not _is_config_class(hints[p]):
            return None
        cls = hints[p]
    return cls


def keys_of(cls, prefix: str = "") -> list[str]:
    """Every settable dotted key of the config class ``cls``."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in dataclasses.fields(cls):
        key = f"{prefix}{f.name}"
        if "parse" in f.metadata:
            out.append(f"{key}.<...>")
        elif _is_config_class(hints[f.name]):
            out.extend(keys_of(hints[f.name], key + "."))
        else:
            out.append(key)
    return out


def split_override(item: str) -> tuple[str, Any]:
    """``"a.b=value"`` -> ("a.b", value read as TOML)."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: use key=value, e.g. --set eval.trials=10")
    key, text = (x.strip() for x in item.split("=", 1))
    if not key or any(not p for p in key.split(".")):
        raise ConfigError(f"--set {item!r}: the key must be a dotted path such as eval.trials")
    return key, parse_value(text)


def set_key(cls, raw: dict, item: str) -> tuple[str, dict]:
    """(key, a copy of the raw table ``raw`` with the override ``item`` applied); the key must
    exist in ``cls`` (the value is checked when the table is parsed)."""
    key, value = split_override(item)
    parts = key.split(".")
    table = _table_class(cls, parts)
    if table is not None:
        raise ConfigError(f"--set {key}: {key} is a table; set one of its keys: "
                          f"{', '.join(keys_of(table, key + '.'))}")
    if not known_key(cls, parts):
        raise ConfigError(f"--set {key}: no such key in a {raw.get('kind', '?')!r} study; keys: "
                          f"{', '.join(keys_of(cls))}")
    out = _copy(raw)
    node = out
    for p in parts[:-1]:
        nxt = node.get(p)
        if nxt is None:
            nxt = node[p] = {}
        elif not isinstance(nxt, dict):
            raise ConfigError(f"--set {key}: {p!r} is not a table")
        node = nxt
    node[parts[-1]] = value
    return key, out


def _copy(obj):
    if isinstance(obj, dict):
        return {k: _copy(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_copy(v) for v in obj]
    return obj


__all__ = ["Common", "ConfigError", "coerce", "field_choices", "field_range", "describe_range",
           "check_field", "keys_of", "known_key", "parse", "parse_value", "resolve_paths", "set_key", "split_override", "to_dict"]
