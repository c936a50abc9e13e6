"""Command-line pieces shared by several sub-commands: config loading with overrides, estimator lists."""
from __future__ import annotations

import argparse
import math
import re
from pathlib import Path

from rodservo.config import config_from_mapping, to_mapping
from rodservo.config.addresses import host_problem
from rodservo.config.bounded_yaml import parse_yaml
from rodservo.config.controllers import check_arm_addresses
from rodservo.config.fields import shown
from rodservo.config.schema import Config, check_run_time
from rodservo.errors import ConfigError
from rodservo.pathargs import (  # noqa: F401 - the path types (rodservo.pathargs), where the commands look for them
    check_output_file,
    check_output_folder,
    input_path,
    output_file,
    output_folder,
    output_path,
    path_role,
)


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    from rodservo.drivers.registry import camera_driver_names, robot_driver_names

    p.add_argument("--config", metavar="YAML", type=input_path,
                   help="config file (default: the packaged simulated config)")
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
    node: dict | list = data
    for step, nxt in zip(steps[:-1], steps[1:], strict=True):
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


# --- argparse types: every number and path of every command is checked here, before any work -----
# (a bad one is one line and exit 2 through the parser; rodservo.cli.guard_args checks what a
# command left as a plain float or seed)

def number(lo: float | None = None, hi: float | None = None, *, low_open: bool = False, what: str = "a number"):
    """argparse type: a finite float within [lo, hi] (`low_open`: > lo); nan and inf are refused."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            v = math.nan
        ok = math.isfinite(v) and (lo is None or (v > lo if low_open else v >= lo)) and (hi is None or v <= hi)
        if not ok:
            raise argparse.ArgumentTypeError(f"{shown(text)} is not allowed; expected {_range(what, lo, hi, low_open)}")
        return v

    parse.__name__ = "number"  # argparse names the type in its own messages
    return parse


def integer(lo: int | None = None, hi: int | None = None, *, what: str = "a whole number"):
    """argparse type: an int within [lo, hi]."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            v = None
        if v is None or (lo is not None and v < lo) or (hi is not None and v > hi):
            raise argparse.ArgumentTypeError(f"{shown(text)} is not allowed; expected {_range(what, lo, hi, False)}")
        return v

    parse.__name__ = "integer"
    return parse


def _range(what: str, lo, hi, low_open: bool) -> str:
    def n(x) -> str:
        return str(int(x)) if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"

    if lo is not None and hi is not None and not low_open:
        return f"{what} from {n(lo)} to {n(hi)}"
    parts = [f"{'>' if low_open else '>='} {n(lo)}" if lo is not None else "", f"<= {n(hi)}" if hi is not None else ""]
    what = what.replace("a ", "a finite ", 1) if what.startswith("a ") else what
    return f"{what} " + " and ".join(x for x in parts if x) if any(parts) else what


SEED_MAX = 2 ** 32 - 1  # numpy's SeedSequence takes any int >= 0; torch's manual_seed up to 2**64-1
seed = integer(0, SEED_MAX, what="a seed")
seed.__name__ = "seed"
positive_number = number(0, low_open=True)


def device(text: str) -> str:
    """argparse type: a torch device this machine has: cpu, or cuda / cuda:N when CUDA is there."""
    m = re.fullmatch(r"cpu|cuda(?::([0-9]{1,2}))?", text)
    if not m:
        raise argparse.ArgumentTypeError(f"{shown(text)} is not allowed; expected cpu, cuda or cuda:N")
    if text.startswith("cuda"):
        import torch

        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if n == 0 or int(m.group(1) or 0) >= n:
            found = f"{n} CUDA device(s) (cuda:0..cuda:{n - 1})" if n else "no CUDA device"
            raise argparse.ArgumentTypeError(f"{shown(text)}: this machine has {found}; use cpu")
    return text


def refuse_devices(args, command: str) -> None:
    """A command that runs the simulated arms and camera whatever the config says: an option that
    asks for other devices would not act, so it is refused (InputError, one line) instead of ignored."""
    from rodservo.errors import InputError

    asked = []
    if getattr(args, "driver", None) not in (None, "sim"):
        asked.append(f"--driver {args.driver}")
    if getattr(args, "camera", None) not in (None, "sim"):
        asked.append(f"--camera {args.camera}")
    if getattr(args, "arm_host", None):
        asked.append("--arm-host")
    for item in getattr(args, "overrides", None) or []:
        key = item.partition("=")[0].strip()
        if key in ("robot.driver", "camera.driver") or key.endswith(".host"):
            asked.append(f"--set {key}")
    if asked:
        raise InputError(f"{', '.join(asked)}: not allowed with {command}, which runs in the simulator only "
                         f"(simulated arms and camera; real or fake arms: rodservo run)")


def _arm_names_used(args) -> list[tuple[str, str]]:
    """(option, arm name) for every option that names an arm (--inject-fault ARM:...)."""
    out = []
    for spec in getattr(args, "inject_fault", None) or []:
        arm = getattr(spec, "arm", None)
        if arm is not None:
            out.append(("--inject-fault", arm))
    return out


def load_with_overrides(args, *, resolve_hosts: bool = True, connects: bool = True) -> Config:
    """The config file (or defaults) with the command line's overrides, validated once; for a
    driver that connects to the arms' hosts (ur5), the hosts are resolved too, bounded in time
    (`rodservo.config.controllers`; `resolve_hosts=False` skips it), and an example address (a
    placeholder of the packaged configs) is refused unless the command never dials the arms
    (`connects=False`: `config` prints it, `snapshot` opens the camera only)."""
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
    elif getattr(args, "driver", None):
        from rodservo.drivers.registry import robot_driver_class

        if getattr(robot_driver_class(args.driver), "simulated", False):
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
        check_arm_addresses(cfg, refuse_examples=connects)
    from rodservo.models import adopt_model_features

    args.features_note = adopt_model_features(cfg)  # a model file records its kind and p (run prints the note)
    return cfg


def overrun_advice(reason: str, cfg, sim_time_option: bool = True) -> str:
    """What to do after a stop on loop overruns (a busy PC starved the fixed-rate loop), in one line;
    '' for other stops. `sim_time_option`: the command has --sim-time (run)."""
    if "loop overruns in a row" not in (reason or ""):
        return ""
    import os

    tips = ["close other jobs (builds, browsers, other runs, test suites)"]
    try:
        raised = os.getpriority(os.PRIO_PROCESS, 0) <= cfg.loop.nice
    except (AttributeError, OSError):
        raised = False
    if not raised:  # the loop ran at the normal priority: it needs the right to raise it
        tips.append(f"give loop.nice ({cfg.loop.nice}) its right: run as root, or once 'sudo setcap cap_sys_nice+ep "
                    f"$(readlink -f $(which python3))'")
    from rodservo.drivers.registry import camera_simulated, robot_simulated

    if robot_simulated(cfg) and sim_time_option:
        tips.append("for a dry run add --sim-time (a simulated clock: no deadline to miss)")
    if camera_simulated(cfg) and sim_time_option:  # (not for a collection: it is another camera)
        tips.append("--set camera.sim.preset=ideal renders cheaper frames (the exact rod, no webcam effects)")
    return "the PC did not keep up with the loop: " + "; ".join(tips)


def device_words(args, drop_keys: tuple[str, ...] = ()) -> list[str]:
    """The options of `args` that chose the devices and settings (--driver, --camera, --arm-host, --set; not
    --config), as words: what every `next:` line carries on, so that the command it names runs on what got
    the user here. `drop_keys`: --set keys the next command sets itself (e.g. features.model)."""
    words: list[str] = []
    for flag, key in (("--driver", "driver"), ("--camera", "camera")):
        if getattr(args, key, None):
            words += [flag, str(getattr(args, key))]
    for item in getattr(args, "arm_host", None) or []:
        words += ["--arm-host", item]
    for item in getattr(args, "overrides", None) or []:
        if item.partition("=")[0].strip() not in drop_keys:
            words += ["--set", item]
    return words


def run_command(args) -> str:
    """The `rodservo run` line that repeats the run `args` came from (home's `next:`), in the form train's `next:`
    gave it (the README's step 6: `rodservo run --config C --set features.model=M`, then the device options and
    the other overrides in the order typed), so that a user who pasted train's line gets the same line back."""
    models = [item.partition("=")[2].strip() for item in getattr(args, "overrides", None) or []
              if item.partition("=")[0].strip() == "features.model"]
    if not models:
        return same_config_command("run", args)
    return same_config_command("run", args, "--set", f"features.model={models[-1]}", drop_keys=("features.model",))


def shell_words(words) -> str:
    """Words quoted for a shell, joined: a command line to paste (each as `rodservo.streams.shell_word`
    quotes it: pasteable whatever bytes a name has)."""
    from rodservo.streams import shell_word

    return " ".join(shell_word(w) for w in words)


def same_config_command(command: str, args, *more: str, drop_keys: tuple[str, ...] = ()) -> str:
    """The command line of `rodservo <command>` with the same config as `args`, then `more` words (the command's
    own), then the same device options and overrides (--driver, --camera, --arm-host, --set), quoted for a
    shell: the exact next command a line tells the user to run (e.g. ``rodservo home --config dual_ur5.yaml``;
    ``rodservo snapshot --config dual_ur5.yaml --tune --out tune.png --camera sim``: the README's command first,
    then what the user added to it)."""
    words = ["rodservo", command]
    if getattr(args, "config", None):
        words += ["--config", str(args.config)]
    return shell_words([*words, *more, *device_words(args, drop_keys)])
