"""Packaging checks without a build: package.xml, setup.py's executables, dependencies.

The real `colcon build` and `ros2 run`-style start of every executable: test/system/test_colcon.py.
"""
from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest
from catkin_pkg.package import parse_package

from support import PACKAGE, REPO, SCRIPT_NAMES, SCRIPTS, SOURCE_DIRS


# Third-party modules and the rosdep key package.xml must declare when they are imported.
PYTHON_MODULE_KEYS = {
    'rclpy': 'rclpy',
    'ament_index_python': 'ament_index_python',
    'numpy': 'python3-numpy',
    'scipy': 'python3-scipy',
    'yaml': 'python3-yaml',
    'matplotlib': 'python3-matplotlib',
    'casadi': 'casadi-pip',
    'mcap': 'mcap-ros2-support',     # pip key; pulls in mcap (rosdep/python.yaml has no mcap key)
    'mcap_ros2': 'mcap-ros2-support',
}

MSG_IMPORT = re.compile(
    r'^\s*(?:from\s+([A-Za-z_]\w*)\.(?:msg|srv|action)\s+import'
    r'|import\s+([A-Za-z_]\w*)\.(?:msg|srv|action)\b)',
    re.MULTILINE)




def source_files() -> list[Path]:
    return sorted(p for d in SOURCE_DIRS for p in (REPO / d).rglob('*.py')
                  if '__pycache__' not in p.parts)


# --------------------------------------------------------------------------- package.xml

@pytest.fixture(scope='module')
def package():
    return parse_package(str(REPO / 'package.xml'))


def test_package_xml_identity(package):
    assert package.name == PACKAGE
    assert package.package_format == 3
    assert package.get_build_type() == 'ament_python'
    assert package.version == '0.1.0'
    assert package.licenses == ['Apache-2.0']
    assert package.maintainers and all(m.email for m in package.maintainers)


def test_setup_py_agrees_with_package_xml(package):
    text = (REPO / 'setup.py').read_text()
    assert re.search(r"^package_name\s*=\s*'%s'" % PACKAGE, text, re.MULTILINE)
    assert re.search(r"version\s*=\s*'%s'" % re.escape(package.version), text)


def test_console_scripts_are_well_formed():
    assert len(SCRIPT_NAMES) == len(set(SCRIPT_NAMES)), 'duplicate executable names'
    for name, target in SCRIPTS:
        assert re.fullmatch(r'[A-Za-z_]\w*', name), name
        assert re.fullmatch(r'[A-Za-z_][\w.]*:[A-Za-z_]\w*', target), f'{name} = {target}'
        assert target.split('.')[0] in SOURCE_DIRS, f'{name} = {target}'


def test_message_packages_are_exec_depends(package):
    exec_depends = {d.name for d in package.exec_depends}
    used: dict[str, set[str]] = {}
    for path in source_files():
        for match in MSG_IMPORT.finditer(path.read_text(errors='replace')):
            pkg = match.group(1) or match.group(2)
            used.setdefault(pkg, set()).add(str(path.relative_to(REPO)))
    missing = {pkg: sorted(files) for pkg, files in used.items() if pkg not in exec_depends}
    assert not missing, f'interface packages imported but not <exec_depend>: {missing}'


def test_python_dependencies_are_exec_depends(package):
    exec_depends = {d.name for d in package.exec_depends}
    missing = {}
    for path in source_files():
        tree = ast.parse(path.read_text(errors='replace'), filename=str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                modules = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                modules = [node.module]
            else:
                continue
            for module in modules:
                key = PYTHON_MODULE_KEYS.get(module.split('.')[0])
                if key and key not in exec_depends:
                    missing.setdefault(key, set()).add(str(path.relative_to(REPO)))
    assert not missing, f'modules imported but their key is not <exec_depend>: {missing}'
