"""``mrclam_excerpt``: the first seconds of one robot of a UTIAS MRCLAM run, as gzip text files.

    python -m bcmhe_ros.bag.mrclam_excerpt DIR --robot 3 --seconds 150 -o OUT_DIR

Writes ``OUT_DIR/Robot<r>_Odometry.dat.gz``, ``Robot<r>_Measurement.dat.gz``,
``Robot<r>_Groundtruth.dat.gz``, ``Landmark_Groundtruth.dat.gz`` and ``Barcodes.dat.gz``: the
same text as the files in ``DIR`` (``X.dat`` or ``X.dat.gz``, read by ``import_mrclam``'s
reader, so a bad file stops it with the file and the line), cut as follows, which
``import_mrclam`` reads like the full run (it takes ``X.dat.gz`` when there is no ``X.dat``).

* T_s = the later of the robot's first odometry and first ground-truth stamps (where the
  importer's grid starts, before rounding up to a multiple of dt_vis); T_e = T_s + seconds.
* Each of the robot's three timed files keeps its leading ``#`` comment lines and every line
  up to (not including) its first data row stamped after T_e: a prefix of the file, byte for
  byte (stamps never decrease, checked). Ground truth recorded before T_s stays in, so the
  truth at t_0 interpolates between the same two samples as in the full run.
* ``Landmark_Groundtruth.dat`` and ``Barcodes.dat`` are copied whole.
* gzip with no file name and mtime 0 in the header, level 9: the same input and arguments
  give the same bytes.

This is how the test fixture ``test/data/mrclam6_r3_excerpt`` was cut (its README.md has the
command, the citation and the counts). Prints one line per file: rows kept of rows read and
the time span kept.
"""
from __future__ import annotations

import argparse
import gzip
import os
import sys
from dataclasses import dataclass
from typing import Optional, Sequence

from .import_mrclam import MrclamFormatError, data_file, open_text, read_table

TIMED = (('Odometry', 3), ('Measurement', 4), ('Groundtruth', 4))
"""The robot's timed files (Robot<r>_<kind>.dat) and their column counts."""
WHOLE = ('Landmark_Groundtruth.dat', 'Barcodes.dat')


@dataclass(frozen=True)
class ExcerptFile:
    """One file written: its name, data rows kept and read, first and last stamp kept [s]."""

    name: str
    rows: int
    rows_read: int
    first_s: float
    last_s: float


def _write_gzip(path: str, lines) -> None:
    with open(path, 'wb') as raw, gzip.GzipFile(filename='', mode='wb', fileobj=raw,
                                                compresslevel=9, mtime=0) as f:
        for line in lines:
            f.write(line.encode('ascii'))


def _cut(path: str, end_us: Optional[int]) -> tuple:
    """(lines, data rows kept, first stamp, last stamp) of ``path`` up to its first data row
    stamped after ``end_us`` (None: all of it)."""
    lines, rows, first, last = [], 0, float('nan'), float('nan')
    with open_text(path) as f:
        for line in f:
            text = line.strip()
            if text and not text.startswith('#'):
                t = float(text.split()[0])
                if end_us is not None and round(t * 1e6) > end_us:
                    break
                rows += 1
                first = t if rows == 1 else first
                last = t
            lines.append(line if line.endswith('\n') else line + '\n')
    return lines, rows, first, last


def write_excerpt(directory: str, robot: int, seconds: float, out_dir: str) -> list:
    """Write the first ``seconds`` of robot ``robot`` of the run in ``directory`` to ``out_dir``
    (module doc); returns one :class:`ExcerptFile` per file written."""
    if not seconds > 0:
        raise ValueError(f'seconds must be > 0, got {seconds}')
    names = [f'Robot{robot}_{kind}.dat' for kind, _ in TIMED]
    paths = {name: data_file(directory, name) for name in (*names, *WHOLE)}
    tables = {name: read_table(paths[name], cols) for name, (_, cols) in zip(names, TIMED)}
    start_us = max(round(tables[names[0]][0, 0] * 1e6), round(tables[names[2]][0, 0] * 1e6))
    end_us = int(start_us) + round(seconds * 1e6)    # stamps as integer us, like the importer
    if os.path.abspath(out_dir) == os.path.abspath(directory):
        raise ValueError(f'{out_dir}: the excerpt would overwrite its input')
    os.makedirs(out_dir, exist_ok=True)
    written = []
    for name in (*names, *WHOLE):
        if name in WHOLE:
            read_table(paths[name], 5 if name.startswith('Landmark') else 2, timed=False)
        lines, rows, first, last = _cut(paths[name], end_us if name in names else None)
        if rows == 0:
            raise MrclamFormatError(f'{paths[name]}: no data rows in the first {seconds} s')
        _write_gzip(os.path.join(out_dir, name + '.gz'), lines)
        read = len(tables[name]) if name in tables else rows
        written.append(ExcerptFile(name + '.gz', rows, read, first, last))
    return written


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(
        prog='mrclam_excerpt', description='Cut the first SECONDS of one robot of a UTIAS '
        'MRCLAM run (the five text files) into gzip files that import_mrclam reads.')
    parser.add_argument('directory', metavar='DIR', help='the unpacked MRCLAM_Dataset<n>/')
    parser.add_argument('--robot', type=int, required=True, choices=range(1, 6))
    parser.add_argument('--seconds', type=float, required=True,
                        help='length of the excerpt [s] from the later of the first odometry '
                             'and the first ground-truth stamps')
    parser.add_argument('-o', '--output', required=True, metavar='OUT_DIR')
    args = parser.parse_args(argv)
    try:
        files = write_excerpt(args.directory, args.robot, args.seconds, args.output)
    except (ValueError, OSError) as e:
        print(f'mrclam_excerpt: {e}', file=sys.stderr)
        return 1
    for f in files:
        span = '' if f.name.startswith(WHOLE) else f', {f.first_s:.3f} .. {f.last_s:.3f} s'
        print(f'{f.name}: {f.rows} of {f.rows_read} rows{span}')
    print(f'wrote {args.output}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
