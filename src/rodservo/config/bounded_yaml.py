"""YAML input with bounds: file size, nesting depth, expanded size (aliases), duplicate keys.

A config file is a few kilobytes of a few nested sections. What a file may make the loader do
is bounded before anything is built from it, so a hostile or broken file costs milliseconds
and ends in one `ConfigError` line:

* at most `MAX_BYTES` are read (``--config /dev/zero`` is refused after 1 MiB, not read forever);
* the event stream is scanned first (libyaml's parser is iterative: no recursion): collections
  nested deeper than `MAX_DEPTH` and more than `MAX_NODES` values *after alias expansion* are
  refused, so a 600-byte "billion laughs" alias bomb is refused at its first few aliases;
* a mapping that repeats a key is refused, naming the key and both lines (YAML's "the last one
  wins" would silently drop a setting, e.g. a second ``saturation:``).

YAML 1.1 (PyYAML) reads ``1e300`` as a *string*; numbers need a dot and a signed exponent
(``1.0e+300``). `rodservo.config.fields` says so where such a string meets a number key.
"""
from __future__ import annotations

import os
import re
from pathlib import Path

import yaml

from rodservo.errors import ConfigError

MAX_BYTES = 1 << 20  # 1 MiB; the shipped configs are ~3 kB
MAX_DEPTH = 32  # the schema nests 4 deep (robot.arms[0].saturation)
MAX_NODES = 20000  # values after alias expansion; a full config has ~300
MAX_NUMBER_CHARS = 4300  # a plain scalar YAML reads as an integer: Python reads at most 4300 digits (the schema
# then says what the key allows)
_INT_LIKE = re.compile(r"[-+]?(0b[0-1_]+|0x[0-9a-fA-F_]+|[0-9][0-9_:]*)")

_Base = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


class _Loader(_Base):  # type: ignore[misc, valid-type]
    """The safe loader, refusing repeated keys in a mapping."""

    def construct_mapping(self, node: yaml.Node, deep: bool = False) -> dict:
        if isinstance(node, yaml.MappingNode):
            seen: dict[tuple[str, object], int] = {}  # (tag, key) → its line
            for key_node, _ in node.value:
                if not isinstance(key_node, yaml.ScalarNode) or key_node.tag == "tag:yaml.org,2002:merge":
                    continue
                ident = (key_node.tag, key_node.value)
                if ident in seen:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"duplicate key {key_node.value!r} (first at line {seen[ident] + 1})",
                        key_node.start_mark)
                seen[ident] = key_node.start_mark.line
        return super().construct_mapping(node, deep=deep)



def _where(mark) -> str:
    return f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""


def _scan(text: str, source: str) -> None:
    """Walk the event stream once: refuse too deep nesting and too many (expanded) values."""
    depth, nodes = 0, 0
    sizes: dict[str, int] = {}  # anchor → expanded values of its node
    open_nodes: list[list] = []  # per open collection: [anchor, values so far]

    def close(anchor, n):
        nonlocal nodes
        if open_nodes:
            open_nodes[-1][1] += n
        if anchor:
            sizes[anchor] = n

    for ev in yaml.parse(text, Loader=_Base):
        if isinstance(ev, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
            depth += 1
            nodes += 1
            if depth > MAX_DEPTH:
                raise ConfigError(f"{source}: nested more than {MAX_DEPTH} levels deep{_where(ev.start_mark)} "
                                  f"(a config is a few nested sections)")
            open_nodes.append([ev.anchor, 1])
        elif isinstance(ev, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
            depth -= 1
            anchor, n = open_nodes.pop()
            close(anchor, n)
        elif isinstance(ev, yaml.ScalarEvent):
            nodes += 1
            close(ev.anchor, 1)
            if not ev.style and len(ev.value) > MAX_NUMBER_CHARS and _INT_LIKE.fullmatch(ev.value):
                raise ConfigError(f"{source}: a number of {len(ev.value)} digits{_where(ev.start_mark)}; a number in a "
                                  f"config has at most {MAX_NUMBER_CHARS} digits")
        elif isinstance(ev, yaml.AliasEvent):
            n = sizes.get(ev.anchor, 1)  # an undefined alias: the composer reports it below
            nodes += n
            close(None, n)
        if nodes > MAX_NODES:
            raise ConfigError(f"{source}: more than {MAX_NODES} values{_where(ev.start_mark)} "
                              f"(aliases counted as expanded); a config has a few hundred")


def parse_yaml(text: str, source: str):
    """YAML text → plain data, within the bounds above; ConfigError (one line) otherwise."""
    try:
        _scan(text, source)
        return yaml.load(text, Loader=_Loader)  # noqa: S506 - a SafeLoader subclass
    except ConfigError:
        raise
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(f"{source}: not valid YAML{_where(mark)}: {problem}") from None
    except RecursionError:  # not reached after _scan's depth bound; kept as the last guard
        raise ConfigError(f"{source}: nested too deep") from None
    except ValueError as exc:  # a constructor's conversion (int digits): not reached after _scan; the last guard
        raise ConfigError(f"{source}: a value YAML cannot read ({str(exc).split(';')[0]})") from None


def read_text(path: str | os.PathLike, what: str = "config file", max_bytes: int = MAX_BYTES) -> str:
    """A text file's contents, at most `max_bytes` (more → ConfigError naming the file and the limit)."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            raw = fh.read(max_bytes + 1)
    except FileNotFoundError:
        raise ConfigError(f"{p}: {what} not found") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read {what} ({exc.__class__.__name__}: {exc.strerror or exc})") from None
    if len(raw) > max_bytes:
        raise ConfigError(f"{p}: {what} is larger than {max_bytes // 1024} KiB; a config is a few kB")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: {what} is not UTF-8 text (byte {exc.start})") from None
