"""The `next:` lines built from what the user typed (rodservo.commands.common): home's `next:` gives back the run
line that train's `next:` gave, byte for byte, whatever order the options reached home in."""
from __future__ import annotations

import shlex

from rodservo.cli import build_parser
from rodservo.commands.common import run_command, same_config_command

HOSTS = ["--camera", "sim", "--arm-host", "left=127.0.0.2", "--arm-host", "right=127.0.0.3"]


def _args(line: str):
    return build_parser().parse_args(shlex.split(line)[1:])


def test_home_gives_back_the_run_line_train_gave():
    run = ("rodservo run --config dual_ur5.yaml --set features.model=models/rod1.pt " + shlex.join(HOSTS)
           + " --set loop.max_stall_s=1.0")
    home = same_config_command("home", _args(run))  # the run's refusal names this home line
    assert home == "rodservo home --config dual_ur5.yaml " + shlex.join(HOSTS) + \
        " --set features.model=models/rod1.pt --set loop.max_stall_s=1.0"
    assert run_command(_args(home)) == run


def test_the_last_model_given_is_the_one_carried_and_no_model_is_no_model():
    home = "rodservo home --config c.yaml --set features.model=a.pt --set rod.length=0.55 --set features.model=b.pt"
    assert run_command(_args(home)) == "rodservo run --config c.yaml --set features.model=b.pt --set rod.length=0.55"
    assert run_command(_args("rodservo home --driver sim")) == "rodservo run --driver sim"
