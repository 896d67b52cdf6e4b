"""The one loop that feeds simulated measurements to the estimator, for every study.

Each ``SimTick`` is delivered as the simulator node publishes it (the m wheel samples, the
inertial increment, the bearing frame) into a ``TickAssembler``: the path the nodes and
``run_bag`` use too (``ros.measurement_input`` converts messages into the same records), so
a study measures what a robot runs. Clean simulated data completes exactly one tick per
``SimTick``, when its bearing frame arrives.
"""
from __future__ import annotations

from typing import Iterable, Iterator, Optional

from ..core.settings import EstimatorSettings
from ..core.tick_assembler import TickAssembler


def feed_ticks(ticks: Iterable, settings: Optional[EstimatorSettings] = None,
               assembler: Optional[TickAssembler] = None) -> Iterator[tuple]:
    """Yield (sim tick, TickEstimate) for every tick, through a TickAssembler (a fresh one of
    ``settings`` unless given; a fresh one is closed at the end)."""
    own = assembler is None
    a = TickAssembler(settings or EstimatorSettings()) if own else assembler
    try:
        for tick in ticks:
            estimates = []
            for sample in tick.odometry:
                estimates += a.add_wheel_speeds(sample)
            if tick.inertial is not None:
                estimates += a.add_inertial(tick.inertial)
            estimates += a.add_bearings(tick.bearings)
            if len(estimates) != 1 or estimates[0].stamp_ns != tick.bearings.stamp_ns:
                raise RuntimeError(f'tick {tick.k}: the assembler completed {len(estimates)} '
                                   f'ticks; simulated data should complete exactly this one '
                                   f'(problems: {a.problems()})')
            yield tick, estimates[0]
    finally:
        if own:
            a.close()
