"""Typed, validated configuration objects built from plain dataclasses.

Any dataclass whose fields are declared with `setting(...)` can be loaded from YAML with
`from_mapping`. Unknown keys, wrong types and out-of-range values raise `ConfigError`
with one line naming the file, the dotted key, the bad value and what is allowed.

Supported field types: bool, int, float, str, ``Literal[...]``, ``list[float]`` /
``list[int]`` / ``list[str]`` (optionally of a fixed length), nested dataclasses, lists of
dataclasses, and ``X | None``.

Driver blocks. A section whose devices come from a registry (``robot``: one block per robot
driver, ``camera``: one per camera driver) subclasses `BlockSection`: besides its own fields it
holds one config block per registered driver, keyed by the driver's name and read and written
inline (``robot.ur5.speedl_time``), each block a dataclass that lives beside its driver. The
registry is asked for the blocks when a section is built, so a new driver adds its block with
its registry line and nothing here changes.
"""
from __future__ import annotations

import dataclasses
import math
import reprlib
import types
import typing
from typing import Any, Literal, get_args, get_origin

from rodservo.errors import ConfigError


def setting(default: Any = dataclasses.MISSING, *, min: float | None = None,
            max: float | None = None, length: int | None = None, doc: str = "",
            default_factory: Any = dataclasses.MISSING, gt: float | None = None,
            choices: tuple | typing.Callable[[], tuple] | None = None, path: bool = False):
    """A config field with bounds (`min`/`max` inclusive, `gt` exclusive) and a doc line; `path`: the
    string is a file or folder path (relative in a file: to that file's folder, `resolve_paths`)."""
    meta = {"min": min, "max": max, "gt": gt, "length": length, "doc": doc, "choices": choices, "path": path}
    if default_factory is not dataclasses.MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=meta)
    if isinstance(default, (list, dict)):
        items = default
        return dataclasses.field(default_factory=lambda: _copy(items), metadata=meta)
    if dataclasses.is_dataclass(default) and not isinstance(default, type):
        proto = default
        return dataclasses.field(default_factory=lambda: dataclasses.replace(proto), metadata=meta)
    return dataclasses.field(default=default, metadata=meta)


class BlockSection:
    """Mixin for a config section with one block per registered driver (see module docstring).

    Subclasses implement `block_classes()` → {name: config dataclass}; the blocks are in
    ``self.blocks`` and read as attributes (``cfg.robot.ur5``)."""

    @classmethod
    def block_classes(cls) -> dict[str, type]:  # pragma: no cover - interface
        raise NotImplementedError

    def __post_init__(self):
        blocks = dict(self.blocks)
        for name, bcls in self.block_classes().items():
            if name not in blocks:
                blocks[name] = bcls()
        self.blocks = blocks

    def __getattr__(self, name):
        blocks = self.__dict__.get("blocks")
        if blocks is not None and name in blocks:
            return blocks[name]
        raise AttributeError(f"{type(self).__name__} has no setting or driver block {name!r}")


def blocks_setting():
    """The `blocks` field of a `BlockSection` (filled from the registry, never given by hand)."""
    return dataclasses.field(default_factory=dict, repr=False, metadata={"blocks": True})


def _is_blocks(f) -> bool:
    return bool(f.metadata.get("blocks"))


def _choices(meta) -> tuple:
    c = meta.get("choices")
    return tuple(c() if callable(c) else c) if c else ()


def _copy(v):
    import copy

    return copy.deepcopy(v)


def _type_name(tp) -> str:
    if get_origin(tp) is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if _is_optional(tp):
        return _type_name(_strip_optional(tp)) + " or null"
    if get_origin(tp) in (list, tuple):
        return f"a list of {_type_name(get_args(tp)[0])}"
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    return {float: "a number", int: "an integer", bool: "true or false", str: "a string"}.get(tp, str(tp))


def _is_optional(tp) -> bool:
    origin = get_origin(tp)
    return origin in (typing.Union, types.UnionType) and type(None) in get_args(tp)


def _strip_optional(tp):
    args = [a for a in get_args(tp) if a is not type(None)]
    return args[0]


class _Ctx:
    def __init__(self, source: str):
        self.source = source

    def fail(self, key: str, value: Any, allowed: str) -> typing.NoReturn:
        where = f"{self.source}: " if self.source else ""
        raise ConfigError(f"{where}{key or '<top>'}: {shown(value)} is not allowed; expected {allowed}")


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxtuple, _REPR.maxdict, _REPR.maxstring, _REPR.maxother = 2, 6, 6, 4, 40, 40
_REPR.maxlong = 24


def shown(value: Any) -> str:
    """A value as it appears in an error line: bounded in length and in the work it takes (a huge
    or self-referencing value from YAML aliases is never walked whole)."""
    text = _REPR.repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


MAX_STR = 4096  # characters of a string setting (PATH_MAX)
# integers a config may hold: what fits an int64 (numpy, C libraries); beyond it → refused
INT_LIMIT = 2 ** 63 - 1


def _number_hint(value) -> str:
    """YAML 1.1 reads 1e300 (no dot, no exponent sign) as a string: say how to write the number."""
    if isinstance(value, str):
        try:
            float(value)
        except ValueError:
            return ""
        return " (YAML reads this as text: write a number with a dot and a signed exponent, e.g. 1.0e+3)"
    return ""


def _convert(tp, value, key: str, meta: dict, ctx: _Ctx):
    if _is_optional(tp):
        if value is None:
            return None
        tp = _strip_optional(tp)
    origin = get_origin(tp)
    if origin is Literal:
        allowed = get_args(tp)
        if value not in allowed or isinstance(value, bool) != isinstance(allowed[0], bool):
            ctx.fail(key, value, _type_name(tp))
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            ctx.fail(key, value, "a mapping of " + ", ".join(f.name for f in dataclasses.fields(tp)))
        return from_mapping(tp, value, source=ctx.source, prefix=key)
    if origin in (list, tuple):
        (inner,) = get_args(tp)[:1]
        if not isinstance(value, (list, tuple)):
            ctx.fail(key, value, _type_name(tp) + _len_text(meta))
        if meta.get("length") is not None and len(value) != meta["length"]:
            ctx.fail(key, value, _type_name(tp) + _len_text(meta))
        inner_meta = {k: v for k, v in meta.items() if k != "length"}
        return [_convert(inner, v, f"{key}[{i}]", inner_meta, ctx) for i, v in enumerate(value)]
    if tp is bool:
        if not isinstance(value, bool):
            ctx.fail(key, value, "true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int) or abs(value) > INT_LIMIT:
            ctx.fail(key, value, "an integer" + _range_text(meta) + _number_hint(value))
        _check_range(value, key, meta, ctx, "an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) \
                or (isinstance(value, int) and abs(value) > INT_LIMIT) or not math.isfinite(value):
            # (the size test before isfinite: float() of a 400-digit integer overflows)
            ctx.fail(key, value, "a finite number" + _range_text(meta) + _number_hint(value))
        value = float(value)
        _check_range(value, key, meta, ctx, "a number")
        return value
    if tp is str:
        if not isinstance(value, str) or len(value) > MAX_STR:
            ctx.fail(key, value, f"a string of at most {MAX_STR} characters")
        choices = _choices(meta)
        if choices and value not in choices:
            ctx.fail(key, value, "one of " + ", ".join(repr(c) for c in choices))
        return value
    raise TypeError(f"unsupported config type {tp!r} for {key}")


def _len_text(meta) -> str:
    return f" of length {meta['length']}" if meta.get("length") is not None else ""


def _range_text(meta) -> str:
    lo, hi, gt = meta.get("min"), meta.get("max"), meta.get("gt")
    parts = []
    if gt is not None:
        parts.append(f"> {gt:g}")
    if lo is not None:
        parts.append(f">= {lo:g}")
    if hi is not None:
        parts.append(f"<= {hi:g}")
    return (" " + " and ".join(parts)) if parts else ""


def _check_range(value, key, meta, ctx, kind):
    lo, hi, gt = meta.get("min"), meta.get("max"), meta.get("gt")
    if (lo is not None and value < lo) or (hi is not None and value > hi) or (gt is not None and value <= gt):
        ctx.fail(key, value, kind + _range_text(meta))


_HINTS: dict[type, dict] = {}


def _hints(cls) -> dict:
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def from_mapping(cls, data: dict | None, *, source: str = "", prefix: str = ""):
    """Build dataclass `cls` from a mapping, validating every key (see module docstring)."""
    ctx = _Ctx(source)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        ctx.fail(prefix, data, "a mapping")
    hints = _hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if not _is_blocks(f)}
    block_classes = cls.block_classes() if issubclass(cls, BlockSection) else {}
    kwargs, blocks = {}, {}
    for k, v in data.items():
        key = f"{prefix}.{k}" if prefix else str(k)
        if k in block_classes:
            blocks[k] = _convert(block_classes[k], v, key, {}, ctx)
            continue
        if k not in fields:
            close = ", ".join(sorted([*fields, *block_classes]))
            where = f"{source}: " if source else ""
            raise ConfigError(f"{where}{key}: unknown key; allowed keys here: {close}")
        f = fields[k]
        kwargs[k] = _convert(hints[k], v, key, dict(f.metadata), ctx)
    if block_classes:
        kwargs["blocks"] = blocks
    try:
        obj = cls(**kwargs)
    except TypeError as exc:  # a required field is missing
        where = f"{source}: " if source else ""
        raise ConfigError(f"{where}{prefix or '<top>'}: {exc}") from None
    check = getattr(obj, "validate", None)
    if callable(check):
        try:
            check()
        except ConfigError as exc:
            where = f"{source}: " if source else ""
            raise ConfigError(f"{where}{prefix + '.' if prefix else ''}{exc}") from None
    return obj


def to_mapping(obj) -> Any:
    """The plain-data form of a config object (for YAML output and run logs)."""
    if dataclasses.is_dataclass(obj):
        out = {f.name: to_mapping(getattr(obj, f.name)) for f in dataclasses.fields(obj) if not _is_blocks(f)}
        if isinstance(obj, BlockSection):
            out.update({name: to_mapping(block) for name, block in obj.blocks.items()})
        return out
    if isinstance(obj, (list, tuple)):
        return [to_mapping(v) for v in obj]
    return obj


def describe(cls, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """(key, type, default, doc) rows for every setting: the config reference (docs/config_reference.md)."""
    rows = []
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        if _is_blocks(f):
            for name, bcls in cls.block_classes().items():
                key = f"{prefix}.{name}" if prefix else name
                rows.append((key, "mapping", "", (bcls.__doc__ or "").strip().splitlines()[0]))
                rows.extend(describe(bcls, key))
            continue
        key = f"{prefix}.{f.name}" if prefix else f.name
        tp = hints[f.name]
        base = _strip_optional(tp) if _is_optional(tp) else tp
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = None
        if dataclasses.is_dataclass(base):
            rows.append((key, "mapping", "", f.metadata.get("doc", "")))
            rows.extend(describe(base, key))
            continue
        inner = get_args(base)[0] if get_origin(base) in (list, tuple) else None
        if inner is not None and dataclasses.is_dataclass(inner):
            rows.append((key, "list of mappings", "", f.metadata.get("doc", "")))
            rows.extend(describe(inner, key + "[]"))
            continue
        doc = f.metadata.get("doc", "")
        rng = _range_text(f.metadata).strip()
        kind = _type_name(tp)
        if _choices(f.metadata):
            kind = "one of " + ", ".join(repr(c) for c in _choices(f.metadata))
        rows.append((key, kind + (f" ({rng})" if rng else ""), repr(to_mapping(default)), doc))
    return rows


def resolve_paths(obj, base, prefix: str = "") -> list[tuple[str, str, str]]:
    """Make every relative path setting (`setting(path=True)`) of config object `obj` relative to the
    folder `base` (a config file's folder) in place; (key, as written, as resolved) for each one changed.
    Absolute paths, empty strings and None are left alone; ``~`` is the user's home."""
    import os
    from pathlib import Path

    changed: list[tuple[str, str, str]] = []
    if not dataclasses.is_dataclass(obj):
        return changed
    for f in dataclasses.fields(obj):
        key = f"{prefix}.{f.name}" if prefix else f.name
        value = getattr(obj, f.name)
        if _is_blocks(f):
            for name, block in value.items():
                changed += resolve_paths(block, base, f"{prefix}.{name}" if prefix else name)
        elif f.metadata.get("path"):
            if isinstance(value, str) and value:
                p = Path(os.path.expanduser(value))
                if not p.is_absolute() and Path(base) != Path("."):
                    p = Path(os.path.normpath(Path(base) / p))
                if str(p) != value:
                    setattr(obj, f.name, str(p))
                    changed.append((key, value, str(p)))
        elif dataclasses.is_dataclass(value):
            changed += resolve_paths(value, base, key)
        elif isinstance(value, list):
            for i, item in enumerate(value):
                changed += resolve_paths(item, base, f"{key}[{i}]")
    return changed
