"""Configuration: YAML files → typed, validated `Config` objects (see `schema.py`)."""
from __future__ import annotations

import os
from pathlib import Path

import yaml

from rodservo.config.fields import describe, from_mapping, setting, to_mapping
from rodservo.config.schema import Config
from rodservo.errors import ConfigError

__all__ = ["Config", "ConfigError", "load_config", "config_from_mapping", "describe", "setting", "to_mapping",
           "dump_config"]


def config_from_mapping(data: dict | None, source: str = "") -> Config:
    """Validate a plain mapping (e.g. parsed YAML) into a `Config`."""
    return from_mapping(Config, data, source=source)


def load_config(path: str | os.PathLike | None = None) -> Config:
    """Load and validate a YAML config file; None gives the packaged simulated config."""
    if path is None:
        return Config()
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read config file ({exc.__class__.__name__}: {exc})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(f"{p}: not valid YAML{where}: {problem}") from None
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f"{p}: <top>: {type(data).__name__} is not allowed; expected a mapping of sections")
    return config_from_mapping(data, source=str(p))


def dump_config(cfg: Config) -> str:
    """The YAML text of a config (all keys)."""
    return yaml.safe_dump(to_mapping(cfg), sort_keys=False, default_flow_style=None)
