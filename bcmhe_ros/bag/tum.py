"""Trajectories of a bag in the TUM format, for the field's evaluation tools (``evo_ape tum``).

One line per pose, ``t x y z qx qy qz qw``: t = the header stamp in seconds (9 decimals, exact
to the nanosecond), position [m] and orientation quaternion in the map frame. ``write_tum``
writes ``estimate.tum`` (``/bcmhe/pose``) and ``ground_truth.tum`` (``/ground_truth/pose``, when
the bag has it) into a directory; ``read_tum`` reads such a file back.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Dict, List, Tuple, Union

from ..ros import topics
from .mcap_io import read_messages, topics_and_types

ESTIMATE_FILE = 'estimate.tum'
GROUND_TRUTH_FILE = 'ground_truth.tum'
_SOURCES = ((ESTIMATE_FILE, topics.ESTIMATE_POSE), (GROUND_TRUTH_FILE, topics.GROUND_TRUTH_POSE))

Row = Tuple[int, float, float, float, float, float, float, float]
"""(stamp_ns, x, y, z, qx, qy, qz, qw)."""


def _row(msg) -> Row:
    pose = msg.pose.pose if hasattr(msg.pose, 'pose') else msg.pose
    p, q = pose.position, pose.orientation
    stamp = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
    return stamp, p.x, p.y, p.z, q.x, q.y, q.z, q.w


def format_row(row: Row) -> str:
    stamp = row[0]
    return f'{stamp // 10**9}.{stamp % 10**9:09d} ' + ' '.join(repr(float(v)) for v in row[1:])


def write_tum(bag: Union[str, os.PathLike], out_dir: Union[str, os.PathLike]
              ) -> Dict[str, Path]:
    """Write the bag's trajectories into ``out_dir`` (created); returns {file name: path} of
    the files written (a topic the bag lacks gives no file)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    available = topics_and_types(bag)
    written = {}
    for name, topic in _SOURCES:
        if available.get(topic.name) != topic.type:
            continue
        rows = [_row(m) for _t, _ty, m, _l, _p in read_messages(bag, [topic.name])]
        rows.sort(key=lambda r: r[0])
        path = out / name
        path.write_text(''.join(format_row(r) + '\n' for r in rows))
        written[name] = path
    return written


def read_tum(path: Union[str, os.PathLike]) -> List[Row]:
    """The rows of a TUM file (comments and blank lines skipped); stamps back in integer ns."""
    rows = []
    for line in Path(path).read_text().splitlines():
        line = line.strip()
        if not line or line.startswith('#'):
            continue
        t, *values = line.split()
        sec, _, frac = t.partition('.')
        stamp = int(sec) * 10**9 + int((frac + '000000000')[:9])
        rows.append((stamp, *(float(v) for v in values)))
    return rows
