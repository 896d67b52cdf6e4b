"""Packaging checks: package.xml, and a real `colcon build` of a copy of the repository.

The colcon build runs once per session (module-scoped fixture) in a temporary workspace,
with the colcon of the running venv, so that what a Jazzy user gets from
`colcon build` + `ros2 run bcmhe_ros <exe>` is what is tested here.
"""
from __future__ import annotations

import ast
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from catkin_pkg.package import parse_package

REPO = Path(__file__).resolve().parents[1]
PACKAGE = 'bcmhe_ros'
SOURCE_DIRS = ('bcmhe_ros', 'sim_ros')
# Top-level entries of the repository that are not part of the package source.
NOT_COPIED = {'.venv', 'build', 'install', 'log', 'runs', '.git'}
COLCON_TIMEOUT_S = 600
HELP_TIMEOUT_S = 60

# Third-party modules and the rosdep key package.xml must declare when they are imported.
PYTHON_MODULE_KEYS = {
    'rclpy': 'rclpy',
    'ament_index_python': 'ament_index_python',
    'numpy': 'python3-numpy',
    'scipy': 'python3-scipy',
    'yaml': 'python3-yaml',
    'matplotlib': 'python3-matplotlib',
    'casadi': 'casadi-pip',
    'mcap': 'python3-mcap-pip',
}

MSG_IMPORT = re.compile(
    r'^\s*(?:from\s+([A-Za-z_]\w*)\.(?:msg|srv|action)\s+import'
    r'|import\s+([A-Za-z_]\w*)\.(?:msg|srv|action)\b)',
    re.MULTILINE)


def console_scripts() -> list[tuple[str, str]]:
    """(name, 'module:function') of every console script, read from setup.py's CONSOLE_SCRIPTS.

    Parsed with ast, so setup() is never run.
    """
    tree = ast.parse((REPO / 'setup.py').read_text(), filename='setup.py')
    for node in tree.body:
        if (isinstance(node, ast.Assign)
                and any(isinstance(t, ast.Name) and t.id == 'CONSOLE_SCRIPTS'
                        for t in node.targets)):
            specs = ast.literal_eval(node.value)
            break
    else:
        raise AssertionError('setup.py defines no module-level CONSOLE_SCRIPTS list')
    scripts = []
    for spec in specs:
        name, _, target = (part.strip() for part in spec.partition('='))
        scripts.append((name, target))
    return scripts


SCRIPTS = console_scripts()
SCRIPT_NAMES = [name for name, _ in SCRIPTS]


def source_files() -> list[Path]:
    return sorted(p for d in SOURCE_DIRS for p in (REPO / d).rglob('*.py')
                  if '__pycache__' not in p.parts)


def isolated_env(**extra: str) -> dict[str, str]:
    """The current environment with DDS on loopback in this run's domain (set by conftest)."""
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env.setdefault('ROS_DOMAIN_ID', str(os.getpid() % 100 + 1))
    env.setdefault('MPLBACKEND', 'Agg')
    env['PYTHONDONTWRITEBYTECODE'] = '1'
    env.update(extra)
    return env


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


# --------------------------------------------------------------------------- colcon build

def _ignore(directory: str, names: list[str]) -> set[str]:
    ignored = {n for n in names
               if n in ('__pycache__', '.pytest_cache') or n.endswith('.egg-info')}
    if Path(directory).resolve() == REPO:
        ignored |= NOT_COPIED & set(names)
    return ignored


class ColconBuild:
    def __init__(self, workspace: Path, result: subprocess.CompletedProcess, seconds: float):
        self.workspace = workspace
        self.result = result
        self.seconds = seconds
        self.prefix = workspace / 'install' / PACKAGE
        py = f'python{sys.version_info.major}.{sys.version_info.minor}'
        self.site_packages = self.prefix / 'lib' / py / 'site-packages'
        self.lib = self.prefix / 'lib' / PACKAGE
        self.share = self.prefix / 'share' / PACKAGE

    def output(self) -> str:
        return f'--- stdout ---\n{self.result.stdout}\n--- stderr ---\n{self.result.stderr}'


@pytest.fixture(scope='module')
def colcon(tmp_path_factory) -> ColconBuild:
    """One `colcon build` of a copy of the repository, shared by the tests of this module."""
    workspace = tmp_path_factory.mktemp('colcon_ws')
    source = workspace / 'src' / PACKAGE
    shutil.copytree(REPO, source, ignore=_ignore, symlinks=True)
    colcon_exe = Path(sys.executable).parent / 'colcon'
    assert colcon_exe.exists(), f'colcon not found next to {sys.executable}'
    env = isolated_env(COLCON_HOME=str(workspace / '.colcon_home'))
    for var in ('COLCON_DEFAULTS_FILE', 'COLCON_PREFIX_PATH', 'AMENT_PREFIX_PATH'):
        env.pop(var, None)
    start = time.monotonic()
    result = subprocess.run(
        [str(colcon_exe), 'build', '--base-paths', str(source),
         '--event-handlers', 'console_cohesion+'],
        cwd=workspace, env=env, capture_output=True, text=True, timeout=COLCON_TIMEOUT_S)
    build = ColconBuild(workspace, result, time.monotonic() - start)
    print(f'colcon build took {build.seconds:.1f} s in {workspace}')
    return build


def test_colcon_build_succeeds(colcon):
    assert colcon.result.returncode == 0, colcon.output()


def test_installed_package_layout(colcon):
    assert colcon.result.returncode == 0, colcon.output()
    marker = colcon.prefix / 'share' / 'ament_index' / 'resource_index' / 'packages' / PACKAGE
    assert marker.is_file(), marker
    assert (colcon.share / 'package.xml').is_file()
    for yaml_file in sorted((REPO / 'config').glob('*.yaml')):
        assert (colcon.share / 'config' / yaml_file.name).is_file(), yaml_file.name
    if (REPO / 'README.md').is_file():
        assert (colcon.share / 'README.md').is_file()
    for pkg in SOURCE_DIRS:
        assert (colcon.site_packages / pkg / '__init__.py').is_file(), (
            f'{pkg} is not installed as a package: does {pkg}/__init__.py exist?')


@pytest.mark.parametrize('name', SCRIPT_NAMES)
def test_executable_installed(colcon, name):
    assert colcon.result.returncode == 0, colcon.output()
    exe = colcon.lib / name
    assert exe.is_file(), f'{exe} missing; lib/{PACKAGE}/ holds {sorted(os.listdir(colcon.lib))}'
    assert os.access(exe, os.X_OK), f'{exe} is not executable'


@pytest.mark.parametrize('name', SCRIPT_NAMES)
def test_executable_starts(colcon, name):
    """`<exe> --help` of the built executable exits 0 and prints something."""
    exe = colcon.lib / name
    if not exe.is_file():
        pytest.fail(f'{exe} was not built')
    pythonpath = os.pathsep.join(
        p for p in (str(colcon.site_packages), os.environ.get('PYTHONPATH', '')) if p)
    try:
        result = subprocess.run(
            [str(exe), '--help'], cwd=colcon.workspace, env=isolated_env(PYTHONPATH=pythonpath),
            capture_output=True, text=True, timeout=HELP_TIMEOUT_S)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f'{name} --help did not exit within {HELP_TIMEOUT_S} s: {exc}')
    detail = f'--- stdout ---\n{result.stdout[-3000:]}\n--- stderr ---\n{result.stderr[-3000:]}'
    assert result.returncode == 0, f'{name} --help exited {result.returncode}\n{detail}'
    assert result.stdout.strip(), f'{name} --help printed nothing on stdout\n{detail}'
