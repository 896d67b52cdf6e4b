"""The layers of the package and the one direction of their imports (eval -> bag -> ros ->
core; sim_ros -> core), checked on the source (static) and on what importing loads."""
from __future__ import annotations

import ast
import subprocess
import sys

import pytest

from support import REPO

ALLOWED = {
    'bcmhe_ros.core': {'bcmhe_ros.core'},
    'bcmhe_ros.ros': {'bcmhe_ros.ros', 'bcmhe_ros.core'},
    'bcmhe_ros.bag': {'bcmhe_ros.bag', 'bcmhe_ros.ros', 'bcmhe_ros.core'},
    'bcmhe_ros.eval': {'bcmhe_ros.eval', 'bcmhe_ros.bag', 'bcmhe_ros.ros', 'bcmhe_ros.core',
                       'sim_ros'},
    'sim_ros': {'sim_ros', 'bcmhe_ros.core'},
}
"""Layer -> the layers its modules may import (``sim_ros.sim_node`` also uses ``ros``)."""
NODES = {'sim_ros.sim_node': {'bcmhe_ros.ros'}}


def modules(package: str):
    root = REPO.joinpath(*package.split('.'))
    for path in sorted(root.rglob('*.py')):
        rel = path.relative_to(REPO).with_suffix('')
        name = '.'.join(rel.parts)
        yield (name[:-len('.__init__')] if name.endswith('.__init__') else name), path


def imported(name: str, path) -> set:
    """Absolute names of the project modules a module imports (anywhere in it)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = name if path.name == '__init__.py' else name.rsplit('.', 1)[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split('.')
                base = base[:len(base) - node.level + 1]
                mod = '.'.join(base + ([node.module] if node.module else []))
            else:
                mod = node.module
            out.add(mod)
            out |= {f'{mod}.{a.name}' for a in node.names}
    return {m for m in out if m.split('.')[0] in ('bcmhe_ros', 'sim_ros')}


def layer_of(module: str):
    for layer in sorted(ALLOWED, key=len, reverse=True):
        if module == layer or module.startswith(layer + '.'):
            return layer
    return None


@pytest.mark.parametrize('layer', sorted(ALLOWED))
def test_imports_run_one_way(layer):
    wrong = []
    for name, path in modules(layer):
        allowed = ALLOWED[layer] | NODES.get(name, set())
        for target in imported(name, path):
            target_layer = layer_of(target)
            if target_layer is None:
                if target not in ('bcmhe_ros', 'sim_ros'):
                    wrong.append((name, target, 'outside every layer'))
            elif target_layer not in allowed:
                wrong.append((name, target))
    assert not wrong, wrong


def test_every_module_is_in_a_layer():
    top = [p.name for p in (REPO / 'bcmhe_ros').glob('*.py')]
    assert top == ['__init__.py'], f'modules outside the four folders: {top}'


def _loaded_after_import(module_names) -> set:
    code = ('import sys\n' + ''.join(f'import {m}\n' for m in module_names)
            + 'print(" ".join(sorted(sys.modules)))')
    out = subprocess.run([sys.executable, '-c', code], check=True, cwd=str(REPO),
                         capture_output=True, text=True).stdout
    return set(out.split())


def test_core_never_imports_rclpy_or_message_packages():
    loaded = _loaded_after_import(name for name, _ in modules('bcmhe_ros.core'))
    assert 'rclpy' not in loaded
    assert not [m for m in loaded if m.endswith('_msgs') or m == 'builtin_interfaces']


def test_simulator_core_needs_neither_ros_nor_casadi():
    sim_core = [n for n, _ in modules('sim_ros') if n != 'sim_ros.sim_node']
    loaded = _loaded_after_import(sim_core)
    assert 'rclpy' not in loaded and 'casadi' not in loaded
    assert not [m for m in loaded if m.startswith('bcmhe_ros.') and
                m not in ('bcmhe_ros.core', 'bcmhe_ros.core.robot', 'bcmhe_ros.core.measurements')]
