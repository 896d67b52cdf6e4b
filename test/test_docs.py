"""The README documents every parameter and topic the code has (so they cannot drift)."""
import dataclasses
import pathlib
import re

from bcmhe_ros.estimator_node import NODE_PARAMETERS
from bcmhe_ros.settings import EstimatorSettings
from sim_ros.sim_node import PARAMETERS as SIM_PARAMETERS

ROOT = pathlib.Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def test_every_parameter_is_in_the_readme():
    names = [f.name for f in dataclasses.fields(EstimatorSettings)]
    names += list(NODE_PARAMETERS) + list(SIM_PARAMETERS)
    missing = [n for n in names if f"`{n}`" not in README]
    assert not missing, missing


def test_every_topic_the_nodes_create_is_in_the_readme():
    topics = set()
    for path in ["bcmhe_ros/estimator_node.py", "sim_ros/sim_node.py"]:
        src = (ROOT / path).read_text()
        topics |= set(re.findall(r"create_(?:publisher|subscription)\(\s*\w+,\s*'([^']+)'", src))
    assert topics, "no topics found: the regex no longer matches the nodes"
    missing = [t for t in topics if f"`{t}`" not in README]
    assert not missing, missing


def test_readme_has_the_two_commands_and_ci_calls_the_test_one():
    assert "bash scripts/main.sh" in README and "bash scripts/test.sh" in README
    ci = (ROOT / ".ci" / "run").read_text()
    assert "scripts/test.sh" in ci


def test_readme_parameter_defaults_match_the_code():
    wrong = []
    for f in dataclasses.fields(EstimatorSettings):
        v = list(f.default) if isinstance(f.default, tuple) else f.default
        if f"| `{f.name}` | `{v}` |" not in README:
            wrong.append((f.name, v))
    for name, (default, _) in {**NODE_PARAMETERS, **SIM_PARAMETERS}.items():
        if f"| `{name}` | `{default}` |" not in README:
            wrong.append((name, default))
    assert not wrong, wrong
