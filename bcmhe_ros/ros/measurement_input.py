"""The one path from measurement messages to the estimator, for the live node and run_bag.

A message of a measurement topic (``ros.topics.MEASUREMENTS``) is converted to its record
(``ros.conversions``, checking the frame) and handed to the ``TickAssembler`` stream it feeds;
a message that cannot be converted is counted as malformed there. The simulator-driven studies
feed the same assembler with records directly (``eval.feed``).
"""
from __future__ import annotations

from ..core.tick_assembler import TickAssembler
from . import conversions as conv
from . import topics


class MeasurementInput:
    """Messages in, TickEstimates out: ``add(stream, msg)`` returns the ticks it completed."""

    def __init__(self, assembler: TickAssembler, base_frame: str = 'base_link',
                 map_frame: str = 'map'):
        self.assembler = assembler
        self.base_frame, self.map_frame = base_frame, map_frame

    def add(self, stream: str, msg) -> list:
        a = self.assembler
        try:
            if stream == 'wheel_speeds':
                rec, feed = conv.wheel_speeds_from_msg(msg, self.base_frame), a.add_wheel_speeds
            elif stream == 'inertial':
                rec, feed = conv.inertial_from_msg(msg, a.dt_vis_ns, self.map_frame), a.add_inertial
            elif stream == 'bearings':
                rec, feed = conv.bearings_from_msg(msg, self.base_frame), a.add_bearings
            else:
                raise ValueError(f'unknown stream {stream!r}')
        except conv.MalformedMessage as e:
            a.note_malformed(stream, str(e))
            return []
        return feed(rec)

    def add_topic(self, topic_name: str, msg) -> list:
        """As ``add``, by absolute topic name (``/wheel_speeds``, ...)."""
        return self.add(topics.BY_NAME[topic_name].stream, msg)
