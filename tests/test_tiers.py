"""The quick tier's lists (tests/conftest.py) name tests that exist, and the front page's and CI's
test command still runs everything."""
from pathlib import Path

import conftest

TESTS = Path(__file__).resolve().parent


def test_the_slow_lists_name_real_tests():
    for module in conftest.SLOW_MODULES:
        assert (TESTS / f"{module}.py").is_file(), module
    for node in conftest.SLOW_TESTS:
        file, name = node.split("::")
        assert f"def {name}(" in (TESTS / file).read_text(), node


def test_the_whole_suite_is_the_default():
    pyproject = (TESTS.parent / "pyproject.toml").read_text()
    assert "slow:" in pyproject and "addopts" not in pyproject  # registered, and not deselected by default
