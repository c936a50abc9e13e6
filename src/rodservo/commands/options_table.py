"""The table of which options every command shares (docs/commands.md), from the parsers themselves."""
from __future__ import annotations

import argparse

SHARED = ("--config", "--driver", "--camera", "--arm-host", "--set", "--seed", "--max-seconds", "--no-progress",
          "--view", "--json")


def _commands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    out: dict[str, argparse.ArgumentParser] = {}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                inner = _commands(sub)
                if inner:
                    out.update({f"{name} {k}": v for k, v in inner.items()})
                else:
                    out[name] = sub
    return out


def options_markdown() -> str:
    """A Markdown table: one row per command (`bench X` each), a column per shared option."""
    from rodservo.cli import build_parser

    cmds = _commands(build_parser())
    head = "| command | " + " | ".join(f"`{o}`" for o in SHARED) + " |"
    rows = [head, "|---|" + "---|" * len(SHARED)]
    for name in sorted(cmds):
        opts = {s for a in cmds[name]._actions for s in a.option_strings}
        rows.append(f"| `{name}` | " + " | ".join("✓" if o in opts else "" for o in SHARED) + " |")
    return "\n".join(rows) + "\n"
