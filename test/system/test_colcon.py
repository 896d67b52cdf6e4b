"""A real `colcon build` of a copy of the repository, and every built executable started.

The colcon build runs once per session (module-scoped fixture) in a temporary workspace,
with the colcon of the running venv, so that what a Jazzy user gets from
`colcon build` + `ros2 run bcmhe_ros <exe>` (which runs `<prefix>/lib/bcmhe_ros/<exe>` once the
ament index marker lists the package) is what is tested here.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from support import PACKAGE, REPO, SCRIPT_NAMES, SOURCE_DIRS, isolated_env

# Top-level entries of the repository that are not part of the package source.
NOT_COPIED = {'.venv', 'build', 'install', 'log', 'runs', '.git'}
COLCON_TIMEOUT_S = 600
HELP_TIMEOUT_S = 60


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
