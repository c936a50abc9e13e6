"""A clone in a folder named `rodservo` must not shadow the installed package (issue 20, item 12).

A script saved in the clone's parent folder has that folder first on sys.path, where the clone's
root (no __init__.py) is a *namespace package* `rodservo`, and its `config` link
`rodservo.config`. An editable install of the flat layout is found by setuptools' finder hook,
which Python asks only after that folder: ``from rodservo.config import load_config`` fails with
"cannot import name 'load_config' from 'rodservo.config' (unknown location)". With the src layout
(`src/rodservo/`, ``[tool.setuptools.packages.find] where = ["src"]``) the editable install is a
plain path entry (``src/``), where the regular package `rodservo` wins over the namespace portion.

Until the package moves to `src/`, this test is an expected failure (strict: it must fail, so it
shows the bug); after the move (and ``pip install -e .`` again) it runs as a plain test and must pass.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC_LAYOUT = (ROOT / "src" / "rodservo" / "__init__.py").is_file()

SCRIPT = """\
from rodservo.config import load_config
import rodservo
print(rodservo.__file__, load_config("sim.yaml").robot.driver)
"""


@pytest.mark.xfail(not SRC_LAYOUT, strict=True,
                   reason="flat layout: the clone's root is a namespace package `rodservo` (moves to src/ at merge)")
def test_a_script_beside_a_clone_named_rodservo_imports_the_installed_package(tmp_path):
    (tmp_path / "rodservo").symlink_to(ROOT, target_is_directory=True)  # the clone, in a folder named rodservo
    (tmp_path / "lab_script.py").write_text(SCRIPT)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}  # as a user runs it: the install only
    p = subprocess.run([sys.executable, "lab_script.py"], cwd=tmp_path, capture_output=True, text=True,
                       timeout=120, env=env)
    assert p.returncode == 0, p.stderr[-2000:]
    where, driver = p.stdout.split()
    assert driver == "sim" and where.endswith("__init__.py")
