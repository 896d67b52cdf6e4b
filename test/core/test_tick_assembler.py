"""TickAssembler: interleaving independence, bit-identity with BcdMhe, imperfect-input rules."""
from __future__ import annotations

import dataclasses
import random

import numpy as np
import pytest

from bcmhe_ros.core.estimator import BcdMhe
from bcmhe_ros.eval.evaluation import settings_for_scenario
from bcmhe_ros.core.measurements import BearingFrame, WheelSpeeds
from bcmhe_ros.core.tick_assembler import TickAssembler
from sim_ros import Simulator, load_scenario
from support import stream_records

FIELDS = ('k', 'stamp_ns', 'pose', 'pose_covariance', 'landmark_ids', 'landmarks',
          'landmark_covariances', 'seen_ids', 'new_ids')


@pytest.fixture(scope='module')
def scenario():
    cfg = load_scenario('circle', {'duration': 3.0})
    return settings_for_scenario(cfg), Simulator(cfg).run()


def feed(settings, seq):
    logs = []
    with TickAssembler(settings, log=logs.append) as a:
        out = []
        for stream, rec in seq:
            out += getattr(a, 'add_' + stream)(rec)
        return out, dict(a.counters), logs, a


def direct(settings, ticks, change=None):
    """BcdMhe called directly; change(k, W, u, ids, Y, est) may return replaced inputs."""
    out = []
    with BcdMhe(settings) as est:
        for t in ticks:
            y = t.bearings
            if t.k == 0:
                out.append(est.start(y.stamp_ns, y.ids, y.bearings))
                continue
            W = np.stack([w.omega for w in t.odometry])
            args = (W, t.inertial.delta, y.ids, y.bearings)
            if change is not None:
                args = change(t.k, *args, est=est, prev=out[-1]) or args
            out.append(est.step(y.stamp_ns, *args))
    return out


def assert_identical(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b):
        for f in FIELDS:
            u, v = getattr(x, f), getattr(y, f)
            if isinstance(u, np.ndarray):
                assert u.dtype == v.dtype and u.shape == v.shape and u.tobytes() == v.tobytes(), \
                    f'tick {x.k}: {f} differs'
            else:
                assert u == v, f'tick {x.k}: {f} differs'


def assert_finite(estimates):
    for e in estimates:
        for f in ('pose', 'pose_covariance', 'landmarks', 'landmark_covariances'):
            assert np.all(np.isfinite(getattr(e, f))), f'tick {e.k}: {f} not finite'


def assert_reported_once(logs, kind):
    assert sum(line.startswith(kind + ':') for line in logs) == 1, logs


def shuffle_streams(seq, seed):
    """A random interleaving of the three streams that keeps the order within each."""
    streams = {}
    for stream, rec in seq:
        streams.setdefault(stream, []).append((stream, rec))
    rng = random.Random(seed)
    pos = {s: 0 for s in streams}
    out = []
    while len(out) < len(seq):
        s = rng.choice([s for s in streams if pos[s] < len(streams[s])])
        out.append(streams[s][pos[s]])
        pos[s] += 1
    return out


def replace_at(seq, stream, k_stamp, new):
    """seq with the record of `stream` stamped k_stamp replaced by new (None: removed)."""
    out = []
    for s, rec in seq:
        stamp = rec.end_ns if s == 'inertial' else rec.stamp_ns
        if s == stream and stamp == k_stamp:
            if new is not None:
                out.append((s, new))
        else:
            out.append((s, rec))
    return out


# --- clean input --------------------------------------------------------------------------
def test_clean_input_equals_direct_calls(scenario):
    settings, ticks = scenario
    out, counters, logs, a = feed(settings, stream_records(ticks))
    assert_identical(out, direct(settings, ticks))
    assert counters['ticks'] == len(ticks) and not a.problems() and not logs


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_result_does_not_depend_on_interleaving(scenario, seed):
    settings, ticks = scenario
    seq = stream_records(ticks)
    ordered, _, _, _ = feed(settings, seq)
    shuffled, counters, logs, _ = feed(settings, shuffle_streams(seq, seed))
    assert_identical(shuffled, ordered)
    assert not logs


def test_streams_one_after_the_other(scenario):
    """Extreme interleaving: all bearings first, then inertial, then wheels."""
    settings, ticks = scenario
    seq = stream_records(ticks)
    order = {'bearings': 0, 'inertial': 1, 'wheel_speeds': 2}
    out, _, _, _ = feed(settings, sorted(seq, key=lambda r: order[r[0]]))
    assert_identical(out, direct(settings, ticks))


# --- imperfect input ----------------------------------------------------------------------
def test_backwards_and_duplicate_stamps_are_rejected(scenario):
    settings, ticks = scenario
    seq = stream_records(ticks)
    i = seq.index(('bearings', ticks[8].bearings))
    old_wheel = ticks[3].odometry[2]
    bad = [('wheel_speeds', old_wheel), ('wheel_speeds', old_wheel),
           ('bearings', ticks[8].bearings), ('inertial', ticks[2].inertial)]
    out, counters, logs, _ = feed(settings, seq[:i + 1] + bad + seq[i + 1:])
    assert_identical(out, direct(settings, ticks))
    assert counters['wheel_speeds_backwards'] == 2 and counters['inertial_backwards'] == 1
    assert counters['stamp_backwards'] == 3 and counters['bearings_duplicate'] == 1
    assert counters['wheel_speeds_rejected'] == 2 and counters['bearings_rejected'] == 1
    assert_reported_once(logs, 'wheel_speeds_backwards')
    assert_reported_once(logs, 'bearings_duplicate')


@pytest.mark.parametrize('bad_point, kind', [((np.nan, 0.5), 'points_nonfinite'),
                                             ((np.inf, 0.0), 'points_nonfinite'),
                                             ((0.0, 0.0), 'points_zero')])
def test_bad_bearing_points_are_dropped(scenario, bad_point, kind):
    settings, ticks = scenario
    seq = stream_records(ticks)
    for k in (5, 9):
        y = ticks[k].bearings
        Y = y.bearings.copy()
        Y[1] = bad_point
        seq = replace_at(seq, 'bearings', y.stamp_ns, BearingFrame(y.stamp_ns, y.ids, Y))
    out, counters, logs, _ = feed(settings, seq)

    def drop_second(k, W, u, ids, Y, est, prev):
        if k in (5, 9):
            keep = np.arange(ids.size) != 1
            return W, u, ids[keep], Y[keep]

    assert_identical(out, direct(settings, ticks, drop_second))
    assert counters[kind] == 2 and counters['points_dropped'] == 2
    assert_reported_once(logs, kind)
    assert_finite(out)


def test_duplicate_ids_drop_every_point_of_that_id(scenario):
    settings, ticks = scenario
    y = ticks[6].bearings
    ids = y.ids.copy()
    ids[2] = ids[0]
    out, counters, logs, _ = feed(settings, replace_at(stream_records(ticks), 'bearings',
                                                       y.stamp_ns,
                                                       BearingFrame(y.stamp_ns, ids, y.bearings)))

    def drop(k, W, u, ids_, Y, est, prev):
        if k == 6:
            keep = ~np.isin(np.arange(ids_.size), [0, 2])
            return W, u, ids_[keep], Y[keep]

    assert_identical(out, direct(settings, ticks, drop))
    assert counters['points_duplicate_id'] == 2 and counters['points_dropped'] == 2
    assert_reported_once(logs, 'points_duplicate_id')


WHEEL_FAULTS = {'nan': [np.nan, 1.0], 'huge': [1e155, 1e155],     # 1e155: max_speed
                'spin': [301.0, -301.0]}     # rims 30.1 m/s: max_speed; w 1,400 rad/s too
"""Wheel speeds [rad/s] the TickAssembler rejects, for R = 0.1 m, D = 0.043 m."""


def test_a_fast_turn_alone_is_implausible(scenario):
    settings, _ = scenario          # rims 5 m/s, within max_speed; turn 232 rad/s is not
    assert (settings.dt_vis, settings.wheel_separation) == (0.1, 0.043)
    with TickAssembler(settings) as a:
        assert a._implausible_wheels(np.array([50.0, -50.0])).startswith('a turn rate above')
        assert a._implausible_wheels(np.array([50.0, 49.0])) is None          # 2.3 rad/s
        assert a._implausible_increment(np.array([1.5, 1.5, 0.0])) is not None  # 21 m/s
        assert a._implausible_increment(np.array([1.0, 1.0, 0.0])) is None      # 14 m/s
        assert a._implausible_increment(np.array([0.0, 0.0, -6.5])) is not None  # 65 rad/s
    off = dataclasses.replace(settings, max_speed=0.0, max_turn_rate=0.0)
    with TickAssembler(off) as a:
        assert a._implausible_wheels(np.array([1e155, -1e155])) is None
        assert a._implausible_increment(np.array([1e155, 0.0, 1e155])) is None


@pytest.mark.parametrize('slot', [0, 4, 9])
@pytest.mark.parametrize('fault', ['nan', 'huge', 'spin', 'missing'])
def test_wheel_gap_is_held(scenario, slot, fault):
    settings, ticks = scenario
    k = 7
    w = ticks[k].odometry[slot]
    new = WheelSpeeds(w.stamp_ns, np.array(WHEEL_FAULTS[fault])) if fault in WHEEL_FAULTS \
        else None
    out, counters, logs, _ = feed(settings, replace_at(stream_records(ticks), 'wheel_speeds',
                                                       w.stamp_ns, new))

    def hold(kk, W, u, ids, Y, est, prev):
        if kk == k:
            W = W.copy()
            W[slot] = W[slot - 1] if slot else ticks[k - 1].odometry[-1].omega
            return W, u, ids, Y

    assert_identical(out, direct(settings, ticks, hold))
    assert counters['odometry_gaps'] == 1
    assert_reported_once(logs, 'odometry_gaps')
    kind = {'nan': 'wheel_speeds_nonfinite', 'huge': 'wheel_speeds_implausible',
            'spin': 'wheel_speeds_implausible'}.get(fault)
    if kind:
        assert counters[kind] == 1 and counters['wheel_speeds_rejected'] == 1
        assert_reported_once(logs, kind)
    assert_finite(out)


INERTIAL_FAULTS = {'nan': [0.0, np.nan, 0.0], 'huge': [1e155, 0.0, 0.0],
                   'fast': [2.5, 0.0, 0.0], 'turn': [0.0, 0.0, 6.5]}
"""Inertial increments over dt_vis = 0.1 s that are rejected: 25 m/s, 65 rad/s."""


@pytest.mark.parametrize('fault', ['nan', 'huge', 'fast', 'turn', 'missing'])
def test_missing_inertial_is_replaced_by_odometry(scenario, fault):
    settings, ticks = scenario
    k = 12
    u = ticks[k].inertial
    new = dataclasses.replace(u, delta=np.array(INERTIAL_FAULTS[fault])) \
        if fault in INERTIAL_FAULTS else None
    out, counters, logs, _ = feed(settings, replace_at(stream_records(ticks), 'inertial',
                                                       u.end_ns, new))

    def substitute(kk, W, u_, ids, Y, est, prev):
        if kk == k:
            return W, est.models.f_dis_np(prev.pose, W) - prev.pose, ids, Y

    assert_identical(out, direct(settings, ticks, substitute))
    assert counters['inertial_missing'] == 1
    assert_reported_once(logs, 'inertial_missing')
    if fault in INERTIAL_FAULTS:
        kind = 'inertial_nonfinite' if fault == 'nan' else 'inertial_implausible'
        assert counters[kind] == 1 and counters['inertial_rejected'] == 1
        assert_reported_once(logs, kind)
    assert_finite(out)


def test_off_grid_bearing_frame_is_rejected(scenario):
    settings, ticks = scenario
    seq = stream_records(ticks)
    y = ticks[10].bearings
    i = seq.index(('bearings', y))
    shifted = BearingFrame(y.stamp_ns + 1_000, y.ids, y.bearings)
    out, counters, logs, _ = feed(settings, seq[:i + 1] + [('bearings', shifted)] * 2 + seq[i + 1:])
    assert_identical(out, direct(settings, ticks))
    assert counters['bearings_off_grid'] == 1 and counters['bearings_duplicate'] == 1
    assert_reported_once(logs, 'bearings_off_grid')


def test_missing_bearing_frame_runs_an_empty_tick(scenario):
    settings, ticks = scenario
    y = ticks[15].bearings
    out, counters, logs, _ = feed(settings, replace_at(stream_records(ticks), 'bearings',
                                                       y.stamp_ns, None))

    def empty(k, W, u, ids, Y, est, prev):
        if k == 15:
            return W, u, ids[:0], Y[:0]

    assert_identical(out, direct(settings, ticks, empty))
    assert counters['bearings_missing'] == 1 and out[15].seen_ids.size == 0


def test_dead_stream_waits_then_flush_forces(scenario):
    settings, ticks = scenario
    seq = [(s, r) for s, r in stream_records(ticks)
           if not (s == 'inertial' and r.end_ns > ticks[20].bearings.stamp_ns)]
    out, counters, logs, a = feed(settings, seq)
    assert len(out) == 21                     # ticks 0..20; 21.. wait for inertial data
    forced = a.flush()
    assert len(forced) == len(ticks) - 21 and a.counters['forced_ticks'] == len(forced)
    assert a.counters['inertial_missing'] == len(forced)
    assert_finite(out + forced)
    late = a.add_inertial(ticks[25].inertial)
    assert late == [] and a.counters['inertial_late'] == 1


def test_nothing_before_the_first_bearing_frame_is_used(scenario):
    settings, ticks = scenario
    seq = stream_records(ticks)
    # Join late: the estimator's first frame is y_3; earlier data is dropped as stale.
    start = ticks[3].bearings.stamp_ns
    late = [(s, r) for s, r in seq if not (s == 'bearings' and r.stamp_ns < start)]
    out, counters, logs, a = feed(settings, late)
    assert out[0].stamp_ns == start and len(out) == len(ticks) - 3
    assert counters['wheel_speeds_before_start'] == 30
    assert counters['inertial_before_start'] == 3
    assert not a.problems()


# --- late data, one tick after its tick ran, on every stream -------------------------------
def _forced_through(settings, ticks, k, withheld):
    """Feed ticks 0..k with the records ``withheld`` (a list of (stream, record)) held back
    (a stream stalls), flush so tick k runs without them, then deliver them late, in order,
    and feed the remaining ticks."""
    seq = stream_records(ticks)
    cut = seq.index(('bearings', ticks[k].bearings)) + 1
    before = [r for r in seq[:cut] if r not in withheld]
    logs = []
    with TickAssembler(settings, log=logs.append) as a:
        out = []
        for s, r in before:
            out += getattr(a, 'add_' + s)(r)
        out += a.flush()                     # the stall timeout gives up on the missing records
        assert out[-1].k == k
        for s, r in withheld:
            assert getattr(a, 'add_' + s)(r) == []
        for s, r in seq[cut:]:
            out += getattr(a, 'add_' + s)(r)
        return out, dict(a.counters)


def test_wheel_samples_one_tick_late_are_dropped_not_used(scenario):
    settings, ticks = scenario
    k, first = 9, 3
    withheld = [('wheel_speeds', w) for w in ticks[k].odometry[first:]]
    out, counters = _forced_through(settings, ticks, k, withheld)

    def hold(kk, W, u, ids, Y, est, prev):
        if kk == k:
            W = W.copy()
            W[first:] = W[first - 1]
            return W, u, ids, Y

    assert_identical(out, direct(settings, ticks, hold))
    n = len(withheld)
    assert counters['wheel_speeds_late'] == n and counters['odometry_gaps'] == n


def test_an_inertial_increment_one_tick_late_is_dropped_not_used(scenario):
    settings, ticks = scenario
    k = 11
    out, counters = _forced_through(settings, ticks, k, [('inertial', ticks[k].inertial)])

    def substitute(kk, W, u_, ids, Y, est, prev):
        if kk == k:
            return W, est.models.f_dis_np(prev.pose, W) - prev.pose, ids, Y

    assert_identical(out, direct(settings, ticks, substitute))
    assert counters['inertial_late'] == 1 and counters['inertial_missing'] == 1


def test_a_bearing_frame_after_the_next_one_is_rejected_not_used(scenario):
    """A frame can only be late by arriving after a newer one: it is then out of order."""
    settings, ticks = scenario
    k = 13
    seq = stream_records(ticks)
    frame = ('bearings', ticks[k].bearings)
    seq.remove(frame)
    seq.insert(seq.index(('bearings', ticks[k + 1].bearings)) + 1, frame)
    out, counters, _, _ = feed(settings, seq)

    def empty(kk, W, u, ids, Y, est, prev):
        if kk == k:
            return W, u, ids[:0], Y[:0]

    assert_identical(out, direct(settings, ticks, empty))
    assert counters['bearings_backwards'] == 1 and counters['bearings_missing'] == 1


def test_the_first_sample_of_the_next_period_is_not_used_early(scenario):
    """The wheel sample stamped exactly t_k belongs to period k+1 (slots are [t_{k-1}, t_k)):
    delivered before y_k, it must wait for tick k+1."""
    settings, ticks = scenario
    seq = stream_records(ticks)
    k = 6
    nxt = ticks[k + 1].odometry[0]
    assert nxt.stamp_ns == ticks[k].bearings.stamp_ns
    i = seq.index(('bearings', ticks[k].bearings))
    seq.remove(('wheel_speeds', nxt))
    seq.insert(i, ('wheel_speeds', nxt))
    out, _, _, _ = feed(settings, seq)
    assert_identical(out, direct(settings, ticks))


def test_ranges_stay_with_their_points_when_points_are_dropped():
    """A frame's ranges reach the estimator aligned with the bearings kept: a duplicate id and
    a non-finite bearing are dropped with their ranges."""
    got = []

    class Spy:
        faults = None

        def start(self, stamp, ids, Y, R):
            got.append((ids.tolist(), None if R is None else R.tolist()))
            raise RuntimeError('stop here')

        def close(self):
            pass

    a = TickAssembler(settings_for_scenario(load_scenario('circle')), estimator=Spy())
    ids = np.array([5, 2, 2, 9, 4])
    Y = np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 1.0], [np.nan, 1.0], [0.6, 0.8]])
    a.add_bearings(BearingFrame(0, ids, Y, np.array([1.5, 2.5, 3.5, 4.5, 5.5])))
    assert got == [([5, 4], [1.5, 5.5])]
    assert a.counters['points_duplicate_id'] == 2 and a.counters['points_nonfinite'] == 1
    assert a.add_bearings(BearingFrame(10 ** 8, ids, Y, np.ones(4))) == []
    assert a.counters['bearings_malformed'] == 1
