"""Command-line pieces shared by several sub-commands: config loading with overrides, estimator lists."""
from __future__ import annotations

import argparse
import math
import re
from pathlib import Path

from rodservo.config import config_from_mapping, to_mapping
from rodservo.config.addresses import check_arm_addresses, host_problem
from rodservo.config.bounded_yaml import parse_yaml
from rodservo.config.caps import check_run_time
from rodservo.config.fields import shown
from rodservo.config.schema import Config
from rodservo.errors import ConfigError


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    from rodservo.drivers.registry import camera_driver_names, robot_driver_names

    p.add_argument("--config", metavar="YAML", help="config file (default: the packaged simulated config)")
    p.add_argument("--driver", choices=robot_driver_names(), help="override robot.driver")
    p.add_argument("--camera", choices=camera_driver_names(), help="override camera.driver")
    p.add_argument("--arm-host", action="append", default=[], metavar="NAME=IP",
                   help="override one arm's controller address (repeatable)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="override any config key, e.g. --set estimator.kind=r1 --set mpc.horizon=5 (YAML value)")


def parse_estimators(text: str) -> list[str]:
    """'r1, bfgs' → ['r1', 'bfgs'] (`--estimators`); unknown names or none → InputError."""
    from rodservo.controller.control.estimators import ESTIMATORS
    from rodservo.errors import InputError

    kinds = [k.strip() for k in text.split(",") if k.strip()]
    bad = [k for k in kinds if k not in ESTIMATORS]
    if bad or not kinds:
        raise InputError(f"--estimators: {', '.join(bad) or 'none'} not allowed; expected some of "
                         f"{', '.join(ESTIMATORS)}")
    return kinds


_PART = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)((?:\[[0-9]+\])*)$")


def _set_key(data: dict, dotted: str, value, source: str) -> None:
    """Set ``a.b[1].c`` in the plain config data (--set); a path that does not fit the data → ConfigError."""
    parts = dotted.split(".")
    steps: list = []  # keys (str) and list indices (int), in order
    for part in parts:
        m = _PART.match(part)
        if not m:
            raise ConfigError(f"{source}: {shown(dotted)}: {shown(part)} is not a key; expected names and "
                              f"[index] joined by dots, e.g. robot.arms[0].host")
        steps.append(m.group(1))
        steps.extend(int(i) for i in re.findall(r"\[([0-9]+)\]", m.group(2)))
    node = data
    for step, nxt in zip(steps[:-1], steps[1:]):
        if isinstance(step, int):  # node is a list (checked below)
            if step >= len(node):
                raise ConfigError(f"{source}: {dotted}: no item {step}; the list has {len(node)}")
            child = node[step]
        else:
            if not isinstance(node, dict):
                raise ConfigError(f"{source}: {dotted}: {step} is inside a list; give an [index] first")
            child = node.get(step)
            if child is None and not isinstance(nxt, int):
                child = node[step] = {}
        want = list if isinstance(nxt, int) else dict
        if not isinstance(child, want):
            what = "a list" if want is list else "a section"
            raise ConfigError(f"{source}: {dotted}: {step} is not {what}")
        node = child
    last = steps[-1]
    if isinstance(last, int):
        if last >= len(node):
            raise ConfigError(f"{source}: {dotted}: no item {last}; the list has {len(node)}")
        node[last] = value
    else:
        node[last] = value


def positive_seconds(text: str) -> float:
    """argparse type: a finite number of seconds > 0 (nan, inf, 0 and negatives are refused)."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number of seconds") from None
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} is not allowed; expected a finite number of seconds > 0")
    return v


def _arm_names_used(args) -> list[tuple[str, str]]:
    """(option, arm name) for every option that names an arm (--inject-fault ARM:...)."""
    out = []
    for spec in getattr(args, "inject_fault", None) or []:
        arm = getattr(spec, "arm", None)
        if arm is not None:
            out.append(("--inject-fault", arm))
    return out


def load_with_overrides(args, *, resolve_hosts: bool = True) -> Config:
    """The config file (or defaults) with the command line's overrides, validated once; for a
    driver that connects to the arms' hosts (ur5), the hosts are resolved too, bounded in time
    (`rodservo.config.addresses`; `resolve_hosts=False` skips it)."""
    if args.config:
        from rodservo.config import load_config

        base = load_config(args.config)  # validates the file itself, naming it in errors
        source = str(Path(args.config))
    else:
        base = Config()
        source = "<defaults>"
    data = to_mapping(base)
    if getattr(args, "driver", None):
        data["robot"]["driver"] = args.driver
    if getattr(args, "camera", None):
        data["camera"]["driver"] = args.camera
    elif getattr(args, "driver", None) == "sim":
        data["camera"]["driver"] = "sim"  # a dry run simulates the camera too, unless --camera says otherwise
    arms = data["robot"]["arms"]
    for item in getattr(args, "arm_host", []) or []:
        name, sep, host = item.partition("=")
        if not sep or not name:
            raise ConfigError(f"--arm-host: {shown(item)} is not allowed; expected NAME=IP")
        match = [a for a in arms if a["name"] == name]
        if not match:
            raise ConfigError(f"--arm-host: no arm named {shown(name)}; arms: {', '.join(a['name'] for a in arms)}")
        problem = host_problem(host)
        if problem:
            raise ConfigError(f"--arm-host: {shown(host)} (arm '{name}') {problem}")
        match[0]["host"] = host
    for item in getattr(args, "overrides", []) or []:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set: {shown(item)} is not allowed; expected KEY=VALUE")
        value = parse_yaml(text, f"--set {shown(key)}")
        _set_key(data, key, value, "--set")
    changed = (getattr(args, "overrides", None) or getattr(args, "arm_host", None) or getattr(args, "driver", None)
               or getattr(args, "camera", None) or getattr(args, "max_seconds", None) is not None)
    cfg = config_from_mapping(data, source=source + (" + command line" if changed else ""))
    if getattr(args, "max_seconds", None) is not None:  # within the caps; the log header records what is used
        cfg.loop.max_seconds = check_run_time(args.max_seconds, cfg, "--max-seconds")
    names = [a.name for a in cfg.robot.arms]
    for option, arm in _arm_names_used(args):
        if arm not in names:
            raise ConfigError(f"{option}: no arm named {shown(arm)}; arms: {', '.join(names)}")
    if resolve_hosts:
        check_arm_addresses(cfg)
    return cfg


def same_config_command(command: str, args) -> str:
    """The command line of `rodservo <command>` with the same config and overrides as `args`
    (--config, --driver, --camera, --arm-host, --set), quoted for a shell: the exact next command a
    line tells the user to run (e.g. ``rodservo home --config dual_ur5.yaml``)."""
    import shlex

    words = ["rodservo", command]
    if getattr(args, "config", None):
        words += ["--config", str(args.config)]
    for flag, key in (("--driver", "driver"), ("--camera", "camera")):
        if getattr(args, key, None):
            words += [flag, str(getattr(args, key))]
    for item in getattr(args, "arm_host", None) or []:
        words += ["--arm-host", item]
    for item in getattr(args, "overrides", None) or []:
        words += ["--set", item]
    return " ".join(shlex.quote(w) for w in words)
