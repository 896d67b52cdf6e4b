"""Plain user errors give one line on stderr naming the path and the problem, and exit 2, for
every executable that takes a path (no traceback): a missing file, a directory, a file that is
not an MCAP bag, an output where nothing can be written, a params file that does not exist.
The study commands of `bcmhe_ros.eval` (run with ``python -m``) likewise."""
from __future__ import annotations

import os
import subprocess
import sys

import pytest

from support import REPO, SCRIPTS, child_env

UNWRITABLE = '/sys' if os.geteuid() == 0 else '/proc'
"""A directory nobody can create files in (root may write in a chmod-555 directory)."""


def _cases(tmp):
    readme = str(REPO / 'README.md')
    nope = '/nope/none.mcap'
    out = f'{UNWRITABLE}/x.mcap'
    return {
        'replay': [[nope], [str(tmp)], [readme]],
        'run_bag': [[nope], [str(tmp)], [readme], [str(tmp / 'ok.mcap'), '-o', out]],
        'record': [['-o', out], ['-o', str(tmp)]],
        'main_job': [['--out', UNWRITABLE], ['--params-file', '/nope.yaml'],
                     ['--scenario', '/nope.yaml']],
        'estimator_node': [['--ros-args', '--params-file', '/nope.yaml']],
        'sim_node': [['--ros-args', '--params-file', '/nope.yaml'],
                     ['--ros-args', '-p', 'scenario:=/nope.yaml']],
        'demo': [['--scenario', '/nope.yaml'], ['--plot', f'{UNWRITABLE}/x.png']],
        'benchmark': [['--scenario', '/nope.yaml']],
    }


MODULES = {name: target.split(':')[0] for name, target in SCRIPTS}
CASES = [(exe, i) for exe, cases in _cases(REPO).items() for i in range(len(cases))]


@pytest.mark.parametrize('exe, i', CASES, ids=[f'{e}-{i}' for e, i in CASES])
def test_user_error_is_one_line_and_exit_2(tmp_path, sim_bag, exe, i):
    (tmp_path / 'ok.mcap').write_bytes(sim_bag.read_bytes())
    args = _cases(tmp_path)[exe][i]
    result = subprocess.run([sys.executable, '-m', MODULES[exe], *args], cwd=tmp_path,
                            env=child_env(), capture_output=True, text=True, timeout=120)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2, (result.returncode, result.stderr)
    assert len(lines) == 1 and 'Traceback' not in result.stderr, result.stderr
    named = [a for a in args if '/' in a][-1].split(':=')[-1]
    assert named.rstrip('/') in lines[0] or UNWRITABLE in lines[0], lines[0]



EXCERPT = REPO / 'test' / 'data' / 'mrclam6_r3_excerpt'
"""An MRCLAM run directory holding robot 3 only."""


def _module_cases(tmp):
    """module -> [(arguments, what the one line must name)]."""
    readme = str(REPO / 'README.md')
    run = ['run', str(EXCERPT), '--robots', '3']
    bad_out = f'{UNWRITABLE}/x'
    return {
        'bcmhe_ros.eval.peers': [(['--scenario', '/nope.yaml'], '/nope.yaml'),
                                 (['--suite', '--scenarios', '/nope.yaml'], '/nope.yaml'),
                                 (['--suite', '--out', bad_out], bad_out)],
        'bcmhe_ros.eval.study': [(['--out', bad_out], bad_out)],
        'bcmhe_ros.eval.mrclam': [(['run', '/nope/run'], '/nope/run'),
                                  (['run', str(EXCERPT), '--robots', '6'], 'Robot6_Odometry.dat'),
                                  ([*run, '--params-file', '/nope.yaml'], '/nope.yaml'),
                                  ([*run, '--out', bad_out], bad_out),
                                  (['calibrate', '/nope/none.mcap'], '/nope/none.mcap'),
                                  (['calibrate', readme], readme),
                                  (['calibrate', str(tmp)], str(tmp))],
        'bcmhe_ros.bag.import_mrclam': [(['/nope/run', '--robot', '1', '-o', 'x.mcap'],
                                         '/nope/run'),
                                        ([str(EXCERPT), '--robot', '1', '-o', 'x.mcap'],
                                         'Robot1_Odometry.dat')],
    }


MODULE_CASES = [(m, i) for m, cases in _module_cases(REPO).items() for i in range(len(cases))]


@pytest.mark.parametrize('module, i', MODULE_CASES,
                         ids=[f'{m.rsplit(".", 1)[1]}-{i}' for m, i in MODULE_CASES])
def test_study_command_user_error_is_one_line_and_exit_2(tmp_path, module, i):
    args, named = _module_cases(tmp_path)[module][i]
    result = subprocess.run([sys.executable, '-m', module, *args], cwd=tmp_path,
                            env=child_env(), capture_output=True, text=True, timeout=120)
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert result.returncode == 2, (result.returncode, result.stderr)
    assert len(lines) == 1 and 'Traceback' not in result.stderr, result.stderr
    assert named in lines[0], lines[0]
    assert not list(tmp_path.rglob('*.mcap')), 'nothing is written on a user error'
