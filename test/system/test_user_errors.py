"""Plain user errors give one line on stderr naming the path and the problem, and exit 2, for
every executable that takes a path (no traceback): a missing file, a directory, a file that is
not an MCAP bag, an output where nothing can be written, a params file that does not exist."""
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

