"""The estimator's output messages, built in one place for the live node and offline runs.

``estimator_node`` (live or replayed topics) and ``run_bag`` (a bag read without DDS) both turn
``TickEstimate``s into messages through :class:`EstimateOutputs`, so their ``/bcmhe/pose``,
``/bcmhe/path``, ``/bcmhe/landmarks`` and ``/diagnostics`` cannot drift apart. The rules:

* ``add(estimates)`` takes the estimates one input produced (a batch, usually 0 or 1, more
  after a reordering or a flush). A non-finite estimate is counted (``estimates_nonfinite``)
  and not published; every finite one gives its ``/bcmhe/pose`` and joins the running path
  (``path_max_length`` newest poses, 0 = all).
* After a batch, the newest finite estimate of it is drawn: ``visualization(est)`` gives the
  ``/bcmhe/path`` of the poses so far, stamped at ``est``, and the ``/bcmhe/landmarks`` array,
  whose first message after start begins with one DELETEALL (``docs/design.md`` S8).
* ``diagnostics(...)`` is the status ``<node>: inputs and ticks`` with the assembler's
  counters (including ``estimator_restored`` / ``estimator_failed``: ticks the estimator's guard
  undid), the output counters, the backlog (``backlog_ticks``: bearing frames received but not
  yet run, ``pending_*``), the estimator's compute time per tick (``tick_latency_*``,
  ``est.timing['total']``) and, from the live node (``extra_values``), reception-to-publication
  latency, queueing delay and marker cost, all wall time.

Topics, types and QoS: ``ros.topics.ESTIMATOR_OUTPUTS``; messages: ``ros.conversions``.
"""
from __future__ import annotations

import collections
import math
from typing import Callable, Iterable, Optional

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.msg import Path
from visualization_msgs.msg import MarkerArray

from . import conversions as conv

LATENCY_WINDOW = 10000
"""Ticks kept for the latency percentiles of /diagnostics."""
STATUS_SUFFIX = ': inputs and ticks'
"""The estimator's DiagnosticStatus is named ``<node name>`` + this."""


def estimate_is_finite(est) -> bool:
    return all(np.all(np.isfinite(a)) for a in
               (est.pose, est.pose_covariance, est.landmarks, est.landmark_covariances))


class EstimateOutputs:
    """The output state of one estimator run (running path, DELETEALL sent, counters,
    latencies) and the messages derived from it."""

    def __init__(self, map_frame: str = 'map', path_max_length: int = 0,
                 ellipse_sigma: float = 2.0, record_latency: bool = True):
        self.map_frame = map_frame
        self.ellipse_sigma = ellipse_sigma
        self.record_latency = record_latency
        self.counters = {'estimates_published': 0, 'estimates_nonfinite': 0}
        self.latency_s = collections.deque(maxlen=LATENCY_WINDOW)
        self.path = collections.deque(maxlen=path_max_length or None)
        self._markers_reset = True            # DELETEALL in the first array after start
        self.extra_values: Optional[Callable[[], dict]] = None
        """More key/values for the status (the live node's end-to-end latencies)."""

    def add(self, estimates: Iterable, on_nonfinite: Optional[Callable] = None
            ) -> tuple[list[PoseWithCovarianceStamped], object]:
        """(the /bcmhe/pose messages of the batch's finite estimates, in order; the newest
        finite estimate, to draw with :meth:`visualization`, or None)."""
        poses, last = [], None
        for est in estimates:
            if self.record_latency:
                self.latency_s.append(float(est.timing.get('total', math.nan)))
            if not estimate_is_finite(est):
                self.counters['estimates_nonfinite'] += 1
                if on_nonfinite is not None:
                    on_nonfinite(est)
                continue
            poses.append(conv.estimate_to_pose_msg(est, self.map_frame))
            self.path.append(conv.estimate_to_pose_stamped(est, self.map_frame))
            self.counters['estimates_published'] += 1
            last = est
        return poses, last

    def visualization(self, est) -> tuple[Path, MarkerArray]:
        """/bcmhe/path (the poses so far) and /bcmhe/landmarks, both stamped at ``est``."""
        path = conv.path_msg(self.path, est.stamp_ns, self.map_frame)
        markers = conv.landmark_markers(est, self.ellipse_sigma, self.map_frame,
                                        delete_all=self._markers_reset)
        self._markers_reset = False
        return path, markers

    def status(self, assembler) -> tuple[str, str, dict]:
        """(level, message, key/values) of the estimator fed by ``assembler``."""
        a = assembler
        lat = np.array([x for x in self.latency_s if math.isfinite(x)]) * 1e3
        est = a.last_estimate
        values = {
            'ticks': a.counters['ticks'],
            'tick_latency_last_ms': f'{lat[-1]:.3f}' if lat.size else 'nan',
            'tick_latency_p50_ms': f'{np.percentile(lat, 50):.3f}' if lat.size else 'nan',
            'tick_latency_max_ms': f'{lat.max():.3f}' if lat.size else 'nan',
            'landmarks_seen': int(est.seen_ids.size) if est is not None else 0,
            'landmarks_known': int(est.landmark_ids.size) if est is not None else 0,
            'next_tick_stamp_ns': a.next_stamp_ns if a.next_stamp_ns is not None else 'none',
            'backlog_ticks': a.backlog_ticks(),
        }
        if self.extra_values is not None:
            values.update(self.extra_values())
        values.update({f'pending_{k}': v for k, v in a.pending().items()})
        values.update(a.counters)
        values.update(self.counters)
        problems = dict(a.problems())
        problems.update({k: v for k, v in self.counters.items()
                         if v and k not in ('estimates_published',)})
        if problems:
            return 'WARN', 'input problems: ' + ', '.join(f'{k}={v}' for k, v in
                                                         problems.items()), values
        return 'OK', 'ok', values

    def diagnostics(self, assembler, stamp_ns: int, node_name: str,
                    hardware_id: str = '') -> DiagnosticArray:
        level, message, values = self.status(assembler)
        return conv.diagnostics_msg(stamp_ns, node_name + STATUS_SUFFIX, level, message,
                                    values, hardware_id=hardware_id)
