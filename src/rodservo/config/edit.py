"""Set keys of one top-level section of a YAML config file in place, keeping everything else.

`rodservo snapshot --tune --write` puts the proposed ``perception:`` settings into the user's
config: the file `rodservo init` wrote, with its comments. Text in, text out (`merge_section`);
no YAML round trip, which would drop the comments and reorder the keys. Each key already in
the section has its value replaced on its own line (its trailing comment kept); the others are
added at the end of the section; a missing section is added at the end of the file. Only plain
``key: value`` lines at the section's indentation are read as keys (values inline, as
`tuning.yaml_text` writes them); a key written as a nested block under the section is refused
(one line saying which), since replacing only its first line would leave the rest behind.
"""
from __future__ import annotations

import re

from rodservo.errors import ConfigError

_TOP = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)\s*:(.*)$")


def _is_content(line: str) -> bool:
    s = line.strip()
    return bool(s) and not s.startswith("#")


def merge_section(text: str, section: str, values: dict[str, str], where: str = "config") -> tuple[str, list]:
    """(new text, [(key, old value text or None, new value text)]): `text` with `section.key` set to
    each of `values` (key → YAML value text, inline)."""
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines[-1] += "\n"
    start = None
    for i, line in enumerate(lines):
        m = _TOP.match(line)
        if m and m.group(1) == section:
            rest = m.group(2).split("#", 1)[0].strip()
            if rest and rest not in ("{}", "null", "~"):
                raise ConfigError(f"{where}: {section}: is written inline ({rest!r}); write it as a block of "
                                  f"'key: value' lines to have keys set in it")
            if rest:  # `section: {}` / null: an empty block from here (its comment kept)
                comment = line.rstrip("\n").split("#", 1)[1] if "#" in line else None
                lines[i] = f"{section}:" + (f"  #{comment}" if comment is not None else "") + "\n"
            start = i
            break
    changes: list[tuple[str, str | None, str]] = []
    if start is None:
        out = lines + ([] if not lines or lines[-1].strip() == "" else ["\n"]) + [f"{section}:\n"]
        for k, v in values.items():
            out.append(f"  {k}: {v}\n")
            changes.append((k, None, v))
        return "".join(out), changes
    end = start + 1  # the section: indented lines, blank lines and comments, up to the next top-level key
    last = start
    indent = None
    while end < len(lines):
        line = lines[end]
        if _is_content(line) and not line[0].isspace():
            break
        if _is_content(line):
            last = end
            if indent is None:
                indent = len(line) - len(line.lstrip(" "))
        end += 1
    indent = indent or 2
    key_re = re.compile(r"^( {" + str(indent) + r"})([A-Za-z_][A-Za-z0-9_]*)\s*:(\s*)([^#\n]*?)(\s*#.*)?$")
    found = {}
    for i in range(start + 1, last + 1):
        m = key_re.match(lines[i].rstrip("\n"))
        if m and m.group(2) in values:
            found[m.group(2)] = (i, m)
    for k, v in values.items():
        if k in found:
            i, m = found[k]
            old = m.group(4).strip()
            if old == "" and i + 1 <= last and lines[i + 1].startswith(" " * (indent + 1)):
                raise ConfigError(f"{where}: {section}.{k} is written as a nested block (line {i + 1}); write it "
                                  f"inline ('{k}: [...]') to have it set, or set it by hand")
            lines[i] = f"{m.group(1)}{k}: {v}{m.group(5) or ''}\n"
            changes.append((k, old, v))
    new = [f"{' ' * indent}{k}: {v}\n" for k, v in values.items() if k not in found]
    changes += [(k, None, v) for k, v in values.items() if k not in found]
    out = lines[:last + 1] + new + lines[last + 1:]
    return "".join(out), changes
