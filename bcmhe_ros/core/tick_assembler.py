"""Turn three independently arriving measurement streams into the estimator's visual ticks.

``TickAssembler`` buffers wheel-speed samples, inertial increments and bearing frames by
stamp and calls ``BcdMhe`` once a tick is complete. A tick's data and the decision that it is
complete depend only on the order of messages WITHIN each stream, never on how the three
streams interleave, so live DDS, bag replay and offline runs give bit-identical estimates.

Clock grid. Tick 0 is the first bearing frame to arrive (its stamp is t_0); t_k = t_0 +
k dt_vis, and the odometry stamps of period k are t_{k-1,i} = t_{k-1} + i dt_odo, i < m.

Completeness. Each stream is a ``StreamBuffer`` that keeps ``last``, the newest stamp it
delivered (inertial: the end stamp). Since a stream never goes back in time, once ``last``
has reached a stamp, nothing at or before it can still come. Tick k >= 1 runs when

* bearings: ``last >= t_k`` (y_k is there, or proven missing),
* inertial: ``last >= t_k`` (u_{k-1}, ending at t_k, is there, or proven missing),
* wheels: ``last >= t_k - dt_odo`` (each of the m samples is there, or proven missing).

Imperfect input (each case counted under its key in ``counters`` and reported once through
``log``; every later occurrence is counted only):

* stamp older than ``last``: the message is rejected (``<s>_backwards``, and the total
  ``stamp_backwards``); stamp equal to ``last``: rejected (``<s>_duplicate``).
* time jumps (``time_jump``): a stamp more than that ahead of ``last`` is held as suspect;
  the stream's next message decides: the old timeline goes on -> the suspect is dropped
  (``time_glitches``); the new one goes on -> the clock jumped: a fresh estimator, every
  stream emptied (``time_jumps``), and messages older than the jump less ``time_jump``
  rejected as backwards from then on. A jump back by more than ``time_jump`` restarts likewise
  with ``reset_on_backward_jump``, else it is rejected as backwards.
* non-finite wheel speeds or inertial increment: rejected (``<s>_nonfinite``); its stamp still
  counts as delivered, so the sample is then treated as missing.
* wheel speeds or an inertial increment faster than ``max_speed`` or ``max_turn_rate``
  (finite but implausible, e.g. 1e155): rejected (``<s>_implausible``), treated as missing
  likewise.
* inertial increment whose interval is not [t_k - dt_vis, t_k]: rejected
  (``inertial_bad_interval``).
* stamps off the grid: rejected (``<s>_off_grid``); data older than t_0 when tick 0 starts is
  dropped (``<s>_before_start``, informational: an estimator that joins late sees it).
* bearing points that are non-finite (``points_nonfinite``) or shorter than 1e-9
  (``points_zero``) are dropped, the frame is kept; every point of an id that appears more
  than once in a frame is dropped (``points_duplicate_id``); all count in ``points_dropped``.
* a missing wheel sample is filled by holding the previous sample (the last one of the
  previous period for i = 0; the first available one, or zero speed, if there is none)
  (``odometry_gaps``, one per filled sample).
* a missing inertial increment is replaced by the odometry-predicted increment
  f_dis(z_hat_{k-1}, omega_{k-1,0..m-1}) - z_hat_{k-1} (``inertial_missing``).
* bearing points more than ``bearing_max_angle`` from the body x axis (outside the camera's
  field of view) are dropped (``points_outside_fov``, in ``points_dropped``); the frame is kept.
  The points kept are then rotated by ``bearing_offset`` (the camera's yaw in the body frame).
* bearing points whose norm is outside [``bearing_norm_min``, ``bearing_norm_max``] (a bearing
  is a unit vector plus noise; 1e155 or a byte-swapped value is garbage) are dropped
  (``points_bad_norm``); beyond ``max_frame_points`` kept points per frame, the last ones are
  dropped (``points_over_cap``); both count in ``points_dropped``.
* a tick the estimator cannot compute (it raised, or its estimate is not finite or not
  positive definite) is undone and run again without its bearings (``estimator_restored``);
  if that fails too, the tick is skipped with the state of the tick before
  (``estimator_failed``; ``core.guard``). No exception of the estimator leaves ``add_*``.

Odometry only. With ``motion_links: wheels`` the estimator links its states by the wheel
odometry alone: the inertial stream is not waited for (tick k runs once the bearings and the
wheels have reached it) and increments that do arrive are counted (``inertial_unused``,
informational) and set aside, so a robot without an inertial source (no ``inertial_delta``
topic) runs tick by tick.
* a missing bearing frame becomes an empty frame: the tick runs on odometry and inertial
  data alone (``bearings_missing``).
* after ``flush()`` forced ticks through, data for a period already processed is dropped
  (``<s>_late``).

``flush()`` runs every tick up to the newest bearing frame with whatever has arrived (for a
stream that died or at the end of the data); it is the only call whose result depends on
timing, and the node uses it only after a stream has been silent for a while.

Nothing non-finite ever reaches the estimator. This module never imports rclpy.
"""
from __future__ import annotations

from typing import Callable, Optional

import numpy as np

from .angles import rotate_bearings
from .estimate import TickEstimate
from .estimator import BcdMhe
from .guard import EstimatorFault
from .measurements import BearingFrame, InertialDelta, WheelSpeeds, has_duplicates
from .settings import EstimatorSettings

STREAMS = ('wheel_speeds', 'inertial', 'bearings')
ZERO_BEARING_NORM = 1e-9
"""Bearing points shorter than this are dropped (the estimator's own rejection threshold)."""
INFORMATIONAL = frozenset({'wheel_speeds_before_start', 'inertial_before_start', 'ticks',
                           'forced_ticks', 'wheel_speeds_received', 'inertial_received',
                           'bearings_received', 'inertial_unused'})
"""Counters that do not mean something was wrong with the input."""


def _counter_keys() -> list[str]:
    keys = ['ticks', 'forced_ticks']
    for s in STREAMS:
        keys += [f'{s}_received', f'{s}_rejected', f'{s}_backwards', f'{s}_duplicate',
                 f'{s}_off_grid', f'{s}_late', f'{s}_malformed', f'{s}_time_glitch']
    keys += ['wheel_speeds_nonfinite', 'wheel_speeds_implausible', 'wheel_speeds_before_start',
             'inertial_nonfinite', 'inertial_implausible',
             'inertial_bad_interval', 'inertial_before_start', 'stamp_backwards',
             'points_dropped', 'points_nonfinite', 'points_zero', 'points_duplicate_id',
             'points_outside_fov', 'points_bad_norm', 'points_over_cap', 'inertial_unused',
             'odometry_gaps', 'inertial_missing', 'bearings_missing', 'estimator_restored',
             'estimator_failed', 'time_glitches', 'time_jumps']
    return keys


class StreamBuffer:
    """One measurement stream: the newest stamp it delivered and the data waiting by stamp."""

    def __init__(self, name: str):
        self.name = name
        self.last: Optional[int] = None      # newest stamp delivered (inertial: end stamp)
        self.pending: dict = {}              # stamp -> data
        self.suspect: Optional[tuple] = None  # (stamp, add_* record) of a forward jump

    def __len__(self) -> int:
        return len(self.pending)

    def reached(self, stamp: int) -> bool:
        """Nothing at or before ``stamp`` can still come (the stream never goes back)."""
        return self.last is not None and self.last >= stamp

    def pop(self, stamp: int):
        return self.pending.pop(stamp, None)


class TickAssembler:
    """Buffers measurement records and runs ``BcdMhe`` on complete ticks (rules: module doc).

    ``add_*`` and ``flush`` return the TickEstimates they produced, oldest first.
    ``log(reason)`` receives one line the first time each kind of problem occurs.
    """

    def __init__(self, settings: EstimatorSettings, estimator: Optional[BcdMhe] = None,
                 log: Optional[Callable[[str], None]] = None):
        self.settings = settings
        self.m = settings.m
        self.dt_odo_ns = int(round(settings.dt_odo * 1e9))
        self.dt_vis_ns = self.m * self.dt_odo_ns
        self.uses_inertial = 'inertial' in settings.motion_links
        """False with ``motion_links: wheels``: the inertial stream is neither needed nor awaited."""
        self.estimator = estimator if estimator is not None else BcdMhe(settings)
        self._log = log
        self.counters = {k: 0 for k in _counter_keys()}
        self._logged: set = set()
        # wheel_speeds: stamp -> (2,) omega; inertial: end stamp -> (3,) delta;
        # bearings: stamp -> (ids (M,), bearings (M, 2), ranges (M,) or None)
        self.streams = {s: StreamBuffer(s) for s in STREAMS}
        self._floor: Optional[int] = None     # after a forward clock jump: older is old time
        self._t0: Optional[int] = None
        self._t_prev: Optional[int] = None           # stamp of the last tick run
        self._last_omega: Optional[np.ndarray] = None
        self.last_estimate: Optional[TickEstimate] = None

    # -- public -------------------------------------------------------------------------
    @property
    def started(self) -> bool:
        return self._t_prev is not None

    @property
    def next_stamp_ns(self) -> Optional[int]:
        """Stamp of the tick the assembler waits for (None before tick 0)."""
        return None if self._t_prev is None else self._t_prev + self.dt_vis_ns

    def pending(self) -> dict:
        """Buffered records per stream (for diagnostics)."""
        return {s: len(b) for s, b in self.streams.items()}

    def blocking_streams(self) -> list[str]:
        """The streams the next tick still waits for (empty before tick 0)."""
        t_k = self.next_stamp_ns
        if t_k is None:
            return []
        st = self.streams
        need = {'bearings': t_k, 'wheel_speeds': t_k - self.dt_odo_ns}
        if self.uses_inertial:
            need['inertial'] = t_k
        return [s for s, t in need.items() if not st[s].reached(t)]

    def backlog_ticks(self) -> int:
        """Ticks between the last one run and the newest bearing frame received."""
        last = self.streams['bearings'].last
        if last is None or self._t_prev is None or last <= self._t_prev:
            return 0
        return (last - self._t_prev) // self.dt_vis_ns

    def problems(self) -> dict:
        """The non-zero counters that mean some input was rejected, repaired or replaced."""
        return {k: v for k, v in self.counters.items() if v and k not in INFORMATIONAL}

    def add_wheel_speeds(self, rec: WheelSpeeds) -> list[TickEstimate]:
        return self._screen('wheel_speeds', int(rec.stamp_ns), rec, self._add_wheel_speeds)

    def add_inertial(self, rec: InertialDelta) -> list[TickEstimate]:
        if not self.uses_inertial:
            return self._add_inertial(rec)
        return self._screen('inertial', int(rec.end_ns), rec, self._add_inertial)

    def add_bearings(self, rec: BearingFrame) -> list[TickEstimate]:
        return self._screen('bearings', int(rec.stamp_ns), rec, self._add_bearings)

    def _screen(self, stream: str, stamp: int, rec, add) -> list[TickEstimate]:
        """Time jumps (``time_jump``, ``reset_on_backward_jump``) before the usual checks."""
        jump = int(round(self.settings.time_jump * 1e9))
        buffer = self.streams[stream]
        if self._floor is not None and stamp < self._floor:   # from before a forward jump
            if self.settings.reset_on_backward_jump:
                return self._restart(f'{stream} jumped {(stamp - self._floor) / 1e9:+.3f} s '
                                     f'back') + add(rec)
            self.counters[stream + '_received'] += 1
            self.counters['stamp_backwards'] += 1
            return self._reject(stream, 'backwards', f'stamp {stamp} ns is from before the '
                                f'clock jumped to {self._floor + jump} ns; message rejected')
        if jump <= 0 or buffer.last is None:
            return add(rec)
        out = []
        if buffer.suspect is not None:
            s_stamp, s_rec = buffer.suspect
            buffer.suspect = None
            if buffer.last < stamp <= buffer.last + jump:       # the old timeline goes on
                self._drop_suspect(stream, f'{stream}: a stamp {s_stamp - buffer.last} ns '
                                   f'ahead of the stream was a glitch (the next continues the '
                                   f'old timeline); dropped')
            elif s_stamp < stamp <= s_stamp + jump:             # the new timeline goes on
                out += self._restart(f'{stream} jumped {(s_stamp - buffer.last) / 1e9:+.3f} s',
                                     floor=s_stamp - jump)
                self.counters[stream + '_received'] -= 1        # add() counts it now
                out += add(s_rec)
                return out + add(rec)
            else:                                               # neither: drop the suspect
                self._drop_suspect(stream, f'{stream}: a stamp {s_stamp - buffer.last} ns ahead '
                                   f'of the stream was followed by neither timeline; dropped')
        if stamp > buffer.last + jump:
            buffer.suspect = (stamp, rec)                       # wait for the next message
            self.counters[stream + '_received'] += 1
            return out
        if stamp < buffer.last - jump and self.settings.reset_on_backward_jump:
            out += self._restart(f'{stream} jumped {(stamp - buffer.last) / 1e9:+.3f} s back')
        return out + add(rec)

    def _drop_suspect(self, stream: str, reason: str):
        """The held message was a glitch (counted as received when it was held)."""
        self.counters['time_glitches'] += 1
        self._reject(stream, 'time_glitch', reason)

    def _restart(self, why: str, floor: Optional[int] = None) -> list[TickEstimate]:
        """The clock jumped: a fresh estimator (map and window), every stream emptied. After a
        forward jump (``floor``: its new stamp less ``time_jump``) a message of any stream
        older than ``floor`` is of the old timeline and rejected as backwards (it must not
        start the fresh estimator in the past)."""
        self.counters['time_jumps'] += 1
        if self._log is not None:
            self._log(f'WARN: {why}: the estimator restarts (map and window cleared, '
                      f'time_jumps={self.counters["time_jumps"]})')
        self.estimator.close()
        self.estimator = BcdMhe(self.settings)
        self.streams = {s: StreamBuffer(s) for s in STREAMS}
        self._floor = floor
        self._t0 = self._t_prev = None
        self._last_omega = None
        return []

    def _add_wheel_speeds(self, rec: WheelSpeeds) -> list[TickEstimate]:
        s = 'wheel_speeds'
        self.counters[s + '_received'] += 1
        omega = np.asarray(rec.omega, dtype=np.float64)
        if omega.shape != (2,):
            return self._reject(s, 'malformed', f'omega must have shape (2,), got {omega.shape}')
        stamp = int(rec.stamp_ns)
        if not self._in_order(s, stamp):
            return []
        if not np.all(np.isfinite(omega)):
            return self._reject(s, 'nonfinite', f'non-finite wheel speeds {omega.tolist()} at '
                                f'{stamp} ns; the sample counts as missing')
        why = self._implausible_wheels(omega)
        if why:
            return self._reject(s, 'implausible', f'wheel speeds {omega.tolist()} at {stamp} ns: '
                                f'{why}; the sample counts as missing')
        if self.started and not self._admit_wheel(stamp):
            return []
        self.streams[s].pending[stamp] = omega.copy()
        return self._advance()

    def _implausible_wheels(self, omega: np.ndarray) -> Optional[str]:
        """Why finite wheel speeds cannot be a robot's (``max_speed``, ``max_turn_rate``)."""
        s = self.settings
        rim = np.array([s.wheel_radius_right, s.wheel_radius_left]) * omega
        if s.max_speed > 0 and np.max(np.abs(rim)) > s.max_speed:
            return f'a rim speed above max_speed = {s.max_speed:g} m/s'
        if s.max_turn_rate > 0 and abs(rim[0] - rim[1]) / s.wheel_separation > s.max_turn_rate:
            return f'a turn rate above max_turn_rate = {s.max_turn_rate:g} rad/s'
        return None

    def _implausible_increment(self, delta: np.ndarray) -> Optional[str]:
        """Why a finite inertial increment cannot be a robot's (``max_speed``,
        ``max_turn_rate``, over one visual period)."""
        s = self.settings
        dt_vis = self.dt_vis_ns * 1e-9
        if s.max_speed > 0 and np.hypot(delta[0], delta[1]) > s.max_speed * dt_vis:
            return f'faster than max_speed = {s.max_speed:g} m/s'
        if s.max_turn_rate > 0 and abs(delta[2]) > s.max_turn_rate * dt_vis:
            return f'turning faster than max_turn_rate = {s.max_turn_rate:g} rad/s'
        return None

    def _add_inertial(self, rec: InertialDelta) -> list[TickEstimate]:
        s = 'inertial'
        self.counters[s + '_received'] += 1
        if not self.uses_inertial:
            self._report('inertial_unused', 'motion_links is wheels: inertial increments are '
                         'not used')
            return []
        delta = np.asarray(rec.delta, dtype=np.float64)
        if delta.shape != (3,):
            return self._reject(s, 'malformed', f'delta must have shape (3,), got {delta.shape}')
        end = int(rec.end_ns)
        if not self._in_order(s, end):
            return []
        if not np.all(np.isfinite(delta)):
            return self._reject(s, 'nonfinite', f'non-finite increment {delta.tolist()} ending '
                                f'at {end} ns; it counts as missing')
        why = self._implausible_increment(delta)
        if why:
            return self._reject(s, 'implausible', f'increment {delta.tolist()} ending at {end} '
                                f'ns: {why}; it counts as missing')
        if int(rec.start_ns) != end - self.dt_vis_ns:
            return self._reject(s, 'bad_interval', f'increment over [{rec.start_ns}, {end}] ns is '
                                f'not one visual period of {self.dt_vis_ns} ns')
        if self.started and not self._admit_inertial(end):
            return []
        self.streams[s].pending[end] = delta.copy()
        return self._advance()

    def _add_bearings(self, rec: BearingFrame) -> list[TickEstimate]:
        s = 'bearings'
        self.counters[s + '_received'] += 1
        ids = np.asarray(rec.ids)
        Y = np.asarray(rec.bearings, dtype=np.float64)
        if ids.ndim != 1 or not (ids.size == 0 or np.issubdtype(ids.dtype, np.integer)) or \
                Y.shape != (ids.size, 2):
            return self._reject(s, 'malformed', f'ids (M,) integers and bearings (M, 2) expected, '
                                f'got {ids.shape} {ids.dtype} and {Y.shape}')
        R = getattr(rec, 'ranges', None)
        if R is not None:
            R = np.asarray(R, dtype=np.float64)
            if R.shape != (ids.size,):
                return self._reject(s, 'malformed', f'ranges (M,) = ({ids.size},) expected, got '
                                    f'{R.shape}')
        ids = ids.astype(np.int64)
        stamp = int(rec.stamp_ns)
        if not self._in_order(s, stamp):
            return []
        if self.started and (stamp - self._t0) % self.dt_vis_ns:
            return self._reject(s, 'off_grid', f'frame at {stamp} ns is not on the visual grid '
                                f't_0 + k {self.dt_vis_ns} ns (t_0 = {self._t0} ns)')
        self.streams[s].pending[stamp] = self._clean_points(stamp, ids, Y, R)
        return self._advance()

    def note_malformed(self, stream: str, reason: str):
        """Count a message that could not even be converted (called by the node)."""
        if stream not in STREAMS:
            raise ValueError(f'unknown stream {stream!r}')
        self.counters[stream + '_received'] += 1
        self._reject(stream, 'malformed', reason)

    def flush(self) -> list[TickEstimate]:
        """Run every tick up to the newest bearing frame, treating absent data as missing."""
        return self._advance(force_until=self.streams['bearings'].last)

    def close(self):
        self.estimator.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- input checks -------------------------------------------------------------------
    def _report(self, kind: str, reason: str):
        self.counters[kind] += 1
        if kind not in self._logged:
            self._logged.add(kind)
            if self._log is not None:
                self._log(f'{kind}: {reason} (counted as {kind!r}; not logged again)')

    def _reject(self, stream: str, kind: str, reason: str) -> list:
        self.counters[stream + '_rejected'] += 1
        self._report(f'{stream}_{kind}', reason)
        return []

    def _in_order(self, stream: str, stamp: int) -> bool:
        buffer = self.streams[stream]
        last = buffer.last
        if last is not None and stamp < last:
            self.counters['stamp_backwards'] += 1
            self._reject(stream, 'backwards', f'stamp {stamp} ns is older than the previous '
                         f'{last} ns; message rejected')
            return False
        if last is not None and stamp == last:
            self._reject(stream, 'duplicate', f'second message stamped {stamp} ns; rejected')
            return False
        buffer.last = stamp
        return True

    def _admit_wheel(self, stamp: int) -> bool:
        """Grid and lateness checks once t_0 is known."""
        if stamp < self._t0:
            self._report('wheel_speeds_before_start', f'sample at {stamp} ns precedes tick 0 '
                         f'({self._t0} ns); dropped')
            return False
        if (stamp - self._t0) % self.dt_odo_ns:
            self._reject('wheel_speeds', 'off_grid', f'sample at {stamp} ns is not on the '
                         f'odometry grid t_0 + i {self.dt_odo_ns} ns (t_0 = {self._t0} ns)')
            return False
        if stamp < self._t_prev:
            self._reject('wheel_speeds', 'late', f'sample at {stamp} ns belongs to a period '
                         f'already processed')
            return False
        return True

    def _admit_inertial(self, end: int) -> bool:
        if end <= self._t0:
            self._report('inertial_before_start', f'increment ending at {end} ns does not end '
                         f'after tick 0 ({self._t0} ns); dropped')
            return False
        if (end - self._t0) % self.dt_vis_ns:
            self._reject('inertial', 'off_grid', f'increment ending at {end} ns is not on the '
                         f'visual grid (t_0 = {self._t0} ns)')
            return False
        if end <= self._t_prev:
            self._reject('inertial', 'late', f'increment ending at {end} ns belongs to a tick '
                         f'already processed')
            return False
        return True

    def _clean_points(self, stamp: int, ids: np.ndarray, Y: np.ndarray,
                      R: Optional[np.ndarray] = None):
        """(ids, Y, R) of the points kept (R, the ranges, None if the frame has none)."""
        keep = np.ones(ids.size, dtype=bool)
        if ids.size:
            if has_duplicates(ids):
                uniq, counts = np.unique(ids, return_counts=True)
                dup = np.isin(ids, uniq[counts > 1])
            else:
                dup = np.zeros(ids.size, dtype=bool)
            finite = np.all(np.isfinite(Y), axis=1)
            with np.errstate(invalid='ignore', over='ignore'):
                zero = finite & (np.linalg.norm(np.where(finite[:, None], Y, 1.0), axis=1)
                                 < ZERO_BEARING_NORM)
            for mask, kind, what in ((dup, 'points_duplicate_id', 'with an id that appears '
                                      'more than once'),
                                     (~finite & ~dup, 'points_nonfinite', 'non-finite'),
                                     (zero & ~dup, 'points_zero', 'of (near) zero length')):
                n = int(np.count_nonzero(mask))
                if n:
                    self.counters[kind] += n - 1
                    self._report(kind, f'frame at {stamp} ns: dropped {n} point(s) {what}; '
                                 f'the frame is kept')
                    self.counters['points_dropped'] += n
            keep = ~dup & finite & ~zero
            with np.errstate(invalid='ignore', over='ignore'):
                norm = np.hypot(np.where(finite, Y[:, 0], 1.0), np.where(finite, Y[:, 1], 1.0))
            s = self.settings
            bad_norm = keep & ((norm < s.bearing_norm_min) | (norm > s.bearing_norm_max))
            n = int(np.count_nonzero(bad_norm))
            if n:
                self.counters['points_bad_norm'] += n - 1
                self._report('points_bad_norm', f'frame at {stamp} ns: dropped {n} point(s) '
                             f'whose norm is outside [bearing_norm_min, bearing_norm_max] = '
                             f'[{s.bearing_norm_min:g}, {s.bearing_norm_max:g}] (e.g. '
                             f'{float(norm[bad_norm][0]):.3g}); the frame is kept')
                self.counters['points_dropped'] += n
            keep &= ~bad_norm
            fov = self.settings.bearing_max_angle
            if fov < np.pi:
                with np.errstate(invalid='ignore'):
                    outside = keep & (np.abs(np.arctan2(Y[:, 1], Y[:, 0])) > fov)
                n = int(np.count_nonzero(outside))
                if n:
                    self.counters['points_outside_fov'] += n - 1
                    self._report('points_outside_fov', f'frame at {stamp} ns: dropped {n} '
                                 f'point(s) more than bearing_max_angle = {fov:g} rad off the '
                                 f'body x axis; the frame is kept')
                    self.counters['points_dropped'] += n
                keep &= ~outside
            cap = self.settings.max_frame_points
            if np.count_nonzero(keep) > cap:
                over = keep & (np.cumsum(keep) > cap)
                n = int(np.count_nonzero(over))
                self.counters['points_over_cap'] += n - 1
                self._report('points_over_cap', f'frame at {stamp} ns: {n + cap} points, only '
                             f'max_frame_points = {cap} used; dropped the last {n}')
                self.counters['points_dropped'] += n
                keep &= ~over
        Y = rotate_bearings(Y, self.settings.bearing_offset)
        if np.all(keep):
            return ids, Y.copy(), None if R is None else R.copy()
        return ids[keep], Y[keep], None if R is None else R[keep]

    # -- tick assembly ------------------------------------------------------------------
    def _advance(self, force_until: Optional[int] = None) -> list[TickEstimate]:
        out = []
        st = self.streams
        if not self.started:
            if not st['bearings'].pending:
                return out
            est = self._start(min(st['bearings'].pending))
            if est is None:
                return out
            out.append(est)
        while True:
            t_k = self._t_prev + self.dt_vis_ns
            forced = force_until is not None and t_k <= force_until
            ready = (st['bearings'].reached(t_k)
                     and (not self.uses_inertial or st['inertial'].reached(t_k))
                     and st['wheel_speeds'].reached(t_k - self.dt_odo_ns))
            if not (ready or forced):
                return out
            if forced and not ready:
                self.counters['forced_ticks'] += 1
            est = self._step(t_k)
            if est is not None:
                out.append(est)

    def _start(self, t0: int) -> TickEstimate:
        self._t0 = t0
        st = self.streams
        ids, Y, R = st['bearings'].pop(t0)
        self._t_prev = t0
        for stream, admit in (('wheel_speeds', self._admit_wheel),
                              ('inertial', self._admit_inertial)):
            pending = st[stream].pending
            for stamp in sorted(pending):
                if not admit(stamp):
                    del pending[stamp]
        return self._guarded(self.estimator.start, t0, ids, Y, R)

    def _step(self, t_k: int) -> TickEstimate:
        t_prev, m = self._t_prev, self.m
        slots = [t_prev + i * self.dt_odo_ns for i in range(m)]
        W = np.empty((m, 2))
        st = self.streams
        have = [st['wheel_speeds'].pop(t) for t in slots]
        missing = [i for i, w in enumerate(have) if w is None]
        if missing:
            hold = self._last_omega
            if hold is None:
                hold = next((w for w in have if w is not None), np.zeros(2))
            self._report_n('odometry_gaps', len(missing),
                           f'{len(missing)} of the {m} wheel samples of [{t_prev}, {t_k}) ns '
                           f'missing; filled by holding the previous sample')
        for i, w in enumerate(have):
            if w is None:
                w = hold
            W[i] = w
            hold = w
        self._last_omega = W[-1].copy()

        u = st['inertial'].pop(t_k) if self.uses_inertial else None
        if u is None and self.uses_inertial:
            try:
                with np.errstate(all='ignore'):
                    u = self.estimator.odometry_increment(W)
            except Exception:  # noqa: BLE001 - no state to predict from (tick 0 was skipped)
                u = np.zeros(3)
            if not np.all(np.isfinite(u)):
                u = np.zeros(3)
            self._report_n('inertial_missing', 1, f'no inertial increment ending at {t_k} ns; '
                           f'used the odometry-predicted increment instead')

        frame = st['bearings'].pop(t_k)
        if frame is None:
            frame = (np.zeros(0, dtype=np.int64), np.zeros((0, 2)), None)
            self._report_n('bearings_missing', 1, f'no bearing frame at {t_k} ns; the tick '
                           f'runs without bearings')
        ids, Y, R = frame
        self._t_prev = t_k
        return self._guarded(self.estimator.step, t_k, W, u, ids, Y, R)

    def _guarded(self, call, stamp: int, *args) -> Optional[TickEstimate]:
        """The estimator's tick, its faults counted (``core.guard``); None if skipped."""
        faults = getattr(self.estimator, 'faults', None)
        n_faults = len(faults) if faults is not None else 0
        try:
            est = call(stamp, *args)
        except EstimatorFault as e:
            self._report('estimator_failed', str(e))
            return None
        except Exception as e:  # noqa: BLE001 - an estimator without the guard
            self._report('estimator_failed', f'tick at {stamp} ns failed '
                         f'({type(e).__name__}: {e}); skipped')
            return None
        if faults is not None and len(faults) > n_faults:
            _, reason, _ = faults[-1]
            self._report('estimator_restored', f'tick at {stamp} ns: {reason}; the state was '
                         f'restored and the tick run again without its bearings')
        return self._done(est)

    def _report_n(self, kind: str, n: int, reason: str):
        self.counters[kind] += n - 1
        self._report(kind, reason)

    def _done(self, est: TickEstimate) -> TickEstimate:
        self.counters['ticks'] += 1
        self.last_estimate = est
        return est
