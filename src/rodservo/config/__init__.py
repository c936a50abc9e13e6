"""Configuration: YAML files → typed, validated `Config` objects (see `schema.py`)."""
from __future__ import annotations

import os
from pathlib import Path

import yaml

from rodservo.config.bounded_yaml import parse_yaml, read_text
from rodservo.config.fields import describe, from_mapping, fs_paths, resolve_paths, setting, to_mapping
from rodservo.config.schema import Config
from rodservo.errors import ConfigError

__all__ = ["Config", "ConfigError", "load_config", "config_from_mapping", "describe", "setting", "to_mapping",
           "dump_config", "resolve_config_path", "packaged_config_names", "PACKAGED_CONFIGS"]

PACKAGED_CONFIGS = Path(__file__).resolve().parent.parent / "config_files"  # the repository's config/ folder


def packaged_config_names() -> list[str]:
    return sorted(p.name for p in PACKAGED_CONFIGS.glob("*.yaml"))


def resolve_config_path(name: str | os.PathLike) -> Path:
    """The config file `name` names: a path that exists, else — for a bare name like
    ``dual_ur5.yaml`` or ``dual_ur5`` — the packaged config of that name, from any folder."""
    p = Path(name)
    if p.exists():
        return p
    if p.parent != Path("."):
        packaged = [c.name for c in (PACKAGED_CONFIGS / p.name, PACKAGED_CONFIGS / f"{p.name}.yaml") if c.is_file()]
        if packaged:  # e.g. config/dual_ur5.yaml from a folder without the repository's config/ link
            raise ConfigError(f"{p}: config file not found; {packaged[0]} is a packaged config: give the bare name "
                              f"'--config {packaged[0]}' (a file of that name here, else the packaged one), or "
                              f"'rodservo init --config {packaged[0]}' writes an editable copy here")
        return p
    for cand in (PACKAGED_CONFIGS / p.name, PACKAGED_CONFIGS / f"{p.name}.yaml"):
        if cand.is_file():
            return cand
    raise ConfigError(f"{p}: config file not found here, and no packaged config of that name (packaged: "
                      f"{', '.join(packaged_config_names())}; 'rodservo init' writes an editable dual_ur5.yaml here)")


def config_from_mapping(data: dict | None, source: str = "") -> Config:
    """Validate a plain mapping (e.g. parsed YAML) into a `Config`; its path settings in the form
    the file functions take (`fields.fs_path_text`: a non-ASCII name in the C locale)."""
    cfg = from_mapping(Config, data, source=source)
    fs_paths(cfg)
    return cfg


def load_config(path: str | os.PathLike | None = None) -> Config:
    """Load and validate a YAML config file; None gives the packaged simulated config. The file is
    read within bounds (size, depth, aliases, no repeated keys: `bounded_yaml`)."""
    if path is None:
        return Config()
    p = resolve_config_path(path)
    data = parse_yaml(read_text(p), str(p))
    if data is not None and not isinstance(data, dict):
        raise ConfigError(f"{p}: <top>: {type(data).__name__} is not allowed; expected a mapping of sections")
    cfg = config_from_mapping(data, source=str(p))
    resolve_paths(cfg, p.parent)  # relative paths in a file: relative to the file's folder
    return cfg


def dump_config(cfg: Config) -> str:
    """The YAML text of a config (all keys)."""
    return yaml.safe_dump(to_mapping(cfg), sort_keys=False, default_flow_style=None)
