"""The front page and the docs site: the library example runs, the config reference is up to date,
the README is a front page whose links resolve and whose figures the docs back, and the site builds
strictly (a broken link or anchor fails)."""
import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"


def test_library_example_runs():
    text = (DOCS / "library.md").read_text()
    block = re.search(r"```python\n(.*?)```", text, re.S).group(1)
    exec(compile(block, "docs/library.md", "exec"), {})


def test_config_reference_is_current():
    from rodservo.commands.config import reference_markdown

    assert (DOCS / "config_reference.md").read_text().strip() == reference_markdown().strip(), \
        "regenerate with: rodservo config --reference > docs/config_reference.md"


def _extras(text: str) -> set[str]:
    m = re.search(r"pip install (?:-q )?-e '\.\[([a-z,]+)\]'", text)
    assert m, "no pip install -e '.[...]' line"
    return set(m.group(1).split(","))


def test_readme_fresh_machine_commands_are_the_ci_commands():
    readme = README.read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    test_cmd = re.search(r"pip install -e '\.\[[a-z,]+\]' && python -m pytest\n", readme)
    assert test_cmd, "the README's test command: pip install -e '.[...]' && python -m pytest"
    # CI installs at least what the README's test command installs (it adds the static checkers), and runs
    # the same whole suite: `python -m pytest` with no marker filter
    assert _extras(test_cmd.group(0)) <= _extras(ci), (_extras(test_cmd.group(0)), _extras(ci))
    assert {"test", "docs"} <= _extras(test_cmd.group(0))
    assert re.search(r"^python -m pytest$", ci, re.M)
    assert "rodservo run --driver sim" in readme


def test_readme_is_a_front_page_whose_links_resolve():
    text = README.read_text()
    assert len(text.splitlines()) <= 250
    for section in ("## Fresh machine: two commands", "## The lab's first day", "## The loop", "## Safety"):
        assert section in text
    links = re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", text)
    assert links
    for link in links:
        if "://" in link:
            continue
        assert (ROOT / link).exists(), f"README links to {link}, which is not there"


def test_every_figure_on_the_front_page_is_backed_by_the_docs():
    """A number with a unit on the front page appears in the docs, where its measurement is described."""
    readme = README.read_text()
    docs = "\n".join(p.read_text() for p in DOCS.rglob("*.md"))
    figure = re.compile(r"(?<![\w.])\d[\d  .,]*(?:[-–]\d[\d.]*)?\s?"
                        r"(?:ms|s|min|px|MB|Hz|m/s|rad/s|%|mm|rad|cm|m|tests|samples|epochs)\b")
    found = [m.group(0) for m in figure.finditer(readme)]
    assert len(found) > 10
    missing = sorted({f for f in found if f not in docs})
    assert not missing, f"figures on the front page that no docs page states: {missing}"


@pytest.mark.slow
def test_the_docs_site_builds_strictly(tmp_path):
    """`mkdocs build --strict`, as a user builds it: a broken link, anchor, include or API reference fails."""
    if importlib.util.find_spec("mkdocs") is None:
        if os.environ.get("CI"):
            pytest.fail("mkdocs is not installed: CI installs the docs extra (pip install -e '.[test,viz,docs]')")
        pytest.skip("mkdocs is not installed: pip install -e '.[docs]'")
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    p = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
                       cwd=ROOT, capture_output=True, text=True, timeout=600, env=env)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-5000:]
    for page in ("index.html", "first_day/index.html", "api/estimators/index.html", "results/control/index.html"):
        assert (tmp_path / "site" / page).is_file(), page
    api = (tmp_path / "site" / "api" / "estimators" / "index.html").read_text()
    assert "secant condition" in api  # the docstrings made it into the reference
    first_day = (tmp_path / "site" / "first_day" / "index.html").read_text()
    from rodservo.models import RECOMMENDED_SAMPLES

    collect = f"rodservo collect --config dual_ur5.yaml --samples {RECOMMENDED_SAMPLES} --out data/rod1"
    assert collect in first_day  # the README's table, with the measured count


def test_the_shared_options_table_is_current():
    from rodservo.commands.options_table import options_markdown

    text = (DOCS / "commands.md").read_text()
    table = text.split("<!-- options-table:start -->\n", 1)[1].split("<!-- options-table:end -->", 1)[0]
    assert table == options_markdown(), "regenerate the table in docs/commands.md from options_markdown()"
    assert "| `train` | ✓ |  |  |  | ✓ |" in table  # train takes --set, as every config-reading command does
