"""The README documents every parameter and topic the code has (so they cannot drift), and
every file that the code or the README refers to exists."""
import dataclasses
import re

import pytest

from bcmhe_ros.core.settings import EstimatorSettings
from bcmhe_ros.ros import topics
from bcmhe_ros.ros.parameters import NODE_PARAMETERS
from sim_ros.sim_node import PARAMETERS as SIM_PARAMETERS
from support import REPO, SOURCE_DIRS

README = (REPO / "README.md").read_text()


def test_every_parameter_is_in_the_readme():
    names = [f.name for f in dataclasses.fields(EstimatorSettings)]
    names += [p.name for p in NODE_PARAMETERS] + list(SIM_PARAMETERS)
    missing = [n for n in names if f"`{n}`" not in README]
    assert not missing, missing


def test_every_topic_of_the_table_is_in_the_readme_with_its_type():
    rows = {line.split("|")[1].strip(): line for line in README.splitlines()
            if line.startswith("| `")}
    for t in topics.TOPICS:
        row = rows.get(f"`{t.relative}`")
        assert row is not None, f"{t.relative} has no row in the README's topic table"
        pkg, _, name = t.type.split("/")
        assert f"`{pkg}/{name}`" in row, (t.relative, row)


def test_nodes_take_their_topic_names_from_the_table():
    literal = re.compile(r"create_(?:publisher|subscription)\(\s*\w+,\s*['\"]")
    for path in [REPO / "bcmhe_ros" / "ros" / "estimator_node.py", REPO / "sim_ros" / "sim_node.py"]:
        assert not literal.search(path.read_text()), f"{path.name} spells a topic name itself"


def test_readme_has_the_two_commands_and_ci_calls_the_test_one():
    assert "bash scripts/main.sh" in README and "bash scripts/test.sh" in README
    ci = (REPO / ".ci" / "run").read_text()
    assert "scripts/test.sh" in ci


def test_readme_parameter_defaults_match_the_code():
    wrong = []
    for f in dataclasses.fields(EstimatorSettings):
        v = list(f.default) if isinstance(f.default, tuple) else f.default
        if f"| `{f.name}` | `{v}` |" not in README:
            wrong.append((f.name, v))
    defaults = {p.name: p.default for p in NODE_PARAMETERS}
    defaults.update({name: d for name, (d, _) in SIM_PARAMETERS.items()})
    for name, default in defaults.items():
        if f"| `{name}` | `{default}` |" not in README:
            wrong.append((name, default))
    assert not wrong, wrong


def _texts():
    yield REPO / "README.md"
    for d in SOURCE_DIRS:
        yield from (REPO / d).rglob("*.py")
    yield from (REPO / "docs").rglob("*.md")
    yield from (REPO / "config").glob("*.yaml")


REFERENCE = re.compile(r"(?<![\w/.])((?:docs|config|scripts|test)/[\w./-]+\.(?:md|yaml|sh|py))")


@pytest.mark.parametrize("path", list(_texts()), ids=lambda p: str(p.relative_to(REPO)))
def test_every_file_reference_exists(path):
    text = path.read_text()
    for outside in ("PAPER" "-NOTES", "STYLE" ".md", "../" "shared"):   # not in a user's clone
        assert outside not in text, outside
    missing = [ref for ref in REFERENCE.findall(text) if not (REPO / ref).exists()]
    assert not missing, missing
