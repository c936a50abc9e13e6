"""`rodservo config`: print the effective config (YAML) or the key reference (Markdown)."""
from __future__ import annotations

from rodservo.commands.common import add_config_arguments, load_with_overrides


def add_arguments(p):
    add_config_arguments(p)
    p.add_argument("--reference", action="store_true", help="print every key with type, default and meaning")


def reference_markdown() -> str:
    from rodservo.config import describe
    from rodservo.config.schema import Config

    rows = ["| key | type | default | meaning |", "|---|---|---|---|"]
    for key, tp, default, doc in describe(Config):
        if tp in ("mapping", "list of mappings"):
            rows.append(f"| **{key}** | {tp} | | {doc} |")
        else:
            rows.append(f"| `{key}` | {tp} | `{default}` | {doc} |".replace("\n", " "))
    return "\n".join(rows)


def run(args) -> int:
    if args.reference:
        print(reference_markdown())
        return 0
    from rodservo.config import dump_config

    print(dump_config(load_with_overrides(args, connects=False)), end="")  # prints; dials nothing
    return 0
