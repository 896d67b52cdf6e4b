"""The paper's Monte Carlo study: an alias of ``bcmhe_ros.eval.study`` (same options).

    python -m bcmhe_ros.eval.monte_carlo --seeds 50      (= python -m bcmhe_ros.eval.study ...)
"""
from __future__ import annotations

import sys

from .study import main as study_main


def main(argv=None):
    return study_main(list(sys.argv[1:] if argv is None else argv), prog="monte_carlo")


if __name__ == "__main__":
    raise SystemExit(main())
