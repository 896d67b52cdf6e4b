"""Hostile bearings and estimator faults: rejected by norm, capped per frame, and a tick that
fails is undone exactly (core.guard), so the estimator is never left poisoned."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from bcmhe_ros.core.estimator import BcdMhe
from bcmhe_ros.core.guard import EstimatorFault, estimate_is_sound
from bcmhe_ros.core.measurements import BearingFrame
from bcmhe_ros.eval.evaluation import settings_for_scenario
from sim_ros import Simulator, load_scenario
from support import stream_records
from test_tick_assembler import assert_identical, direct, feed, replace_at

BAD_TICK = 10


@pytest.fixture(scope='module', params=['anchored', 'paper'])
def scenario(request):
    cfg = load_scenario('circle', {'duration': 3.0})
    return settings_for_scenario(cfg, request.param), Simulator(cfg).run()


def _empty_at(k_bad):
    def change(k, W, u, ids, Y, est, prev):
        if k == k_bad:
            return W, u, ids[:0], Y[:0]
    return change


@pytest.mark.parametrize('magnitude', [1e155, 1e120, 3.0])
def test_implausible_bearings_straight_into_the_estimator_leave_the_frame_out(scenario,
                                                                               magnitude):
    """Bypassing the TickAssembler: a frame with a bearing of norm 1e155 (which overflowed the
    landmark initialisation) is run without its bearings, bit for bit the run in which that
    frame was empty, and the fault is recorded."""
    settings, ticks = scenario
    faults = []

    def poison(k, W, u, ids, Y, est, prev):
        faults[:] = [est.faults]
        if k == BAD_TICK:
            Y = Y.copy()
            Y[0] = magnitude
            return W, u, ids, Y

    poisoned = direct(settings, ticks, poison)
    assert_identical(poisoned, direct(settings, ticks, _empty_at(BAD_TICK)))
    assert all(estimate_is_sound(e) for e in poisoned)
    assert [(f[0], f[2]) for f in faults[0]] == [(ticks[BAD_TICK].bearings.stamp_ns, 'restored')]


def test_a_tick_gone_non_finite_is_restored_exactly(scenario, monkeypatch):
    """The engine's tick poisons its state (the window's newest pose, the map rows of the
    frame) and returns a NaN estimate: the guard restores what the tick changed and reruns it
    without bearings, which equals the run with that frame empty, bit for bit."""
    settings, ticks = scenario
    real = BcdMhe.step

    def step(self, stamp_ns, W, u, ids, Y):
        engine_step = self.engine.step

        def poisoned(*args):
            est = engine_step(*args)
            if stamp_ns == ticks[BAD_TICK].bearings.stamp_ns and args[3].size:
                self.engine.map.means[:len(self.engine.map)][-5:] = np.nan
                return dataclasses.replace(est, pose=np.full(3, np.nan))
            return est

        self.engine.step = poisoned
        try:
            return real(self, stamp_ns, W, u, ids, Y)
        finally:
            del self.engine.step

    monkeypatch.setattr(BcdMhe, 'step', step)
    out = direct(settings, ticks)
    monkeypatch.undo()
    assert_identical(out, direct(settings, ticks, _empty_at(BAD_TICK)))


def test_a_tick_that_fails_twice_is_skipped_and_the_state_kept(scenario, monkeypatch):
    settings, ticks = scenario
    with BcdMhe(settings) as est:
        y = ticks[0].bearings
        est.start(y.stamp_ns, y.ids, y.bearings)
        for t in ticks[1:BAD_TICK]:
            W = np.stack([w.omega for w in t.odometry])
            before = est.step(t.bearings.stamp_ns, W, t.inertial.delta, t.bearings.ids,
                              t.bearings.bearings)
        engine_step = est.engine.step
        calls = []

        def failing(*args):
            calls.append(args)
            engine_step(*args)                     # changes the state, then fails
            raise np.linalg.LinAlgError('Singular matrix')

        monkeypatch.setattr(est.engine, 'step', failing)
        t = ticks[BAD_TICK]
        W = np.stack([w.omega for w in t.odometry])
        with pytest.raises(EstimatorFault, match='Singular matrix'):
            est.step(t.bearings.stamp_ns, W, t.inertial.delta, t.bearings.ids,
                     t.bearings.bearings)
        assert len(calls) == 2 and calls[1][3].size == 0     # second try without bearings
        after = est.estimate()
        assert after.k == before.k and after.pose.tobytes() == before.pose.tobytes()
        assert est.k == before.k and est.n_landmarks == before.landmark_ids.size
        assert est.faults[-1][2] == 'skipped'


def test_assembler_rejects_implausible_norms_and_keeps_publishing(scenario):
    """Bearing points of norm 1e155, 1e-3 or 3 are dropped (points_bad_norm); the frame and
    every later tick go on, finite and SPD."""
    settings, ticks = scenario
    y = ticks[BAD_TICK].bearings
    Y = y.bearings.copy()
    Y[0], Y[1], Y[2] = (1e155, 1e155), (1e-3, 0.0), (3.0, 0.0)
    seq = replace_at(stream_records(ticks), 'bearings', y.stamp_ns,
                     BearingFrame(y.stamp_ns, y.ids, Y))
    out, counters, logs, a = feed(settings, seq)
    assert len(out) == len(ticks) and all(estimate_is_sound(e) for e in out)
    assert counters['points_bad_norm'] == 3 and counters['points_dropped'] == 3
    assert counters['estimator_restored'] == counters['estimator_failed'] == 0
    assert sum(line.startswith('points_bad_norm:') for line in logs) == 1
    assert set(out[BAD_TICK].seen_ids.tolist()) == set(y.ids[3:].tolist())


def test_burst_frame_is_capped(scenario):
    settings, ticks = scenario
    settings = settings.replace(max_frame_points=50)
    y = ticks[BAD_TICK].bearings
    rng = np.random.default_rng(0)
    extra = 20_000
    angles = rng.uniform(-np.pi, np.pi, extra)
    ids = np.concatenate([y.ids, 10_000 + np.arange(extra)])
    Y = np.concatenate([y.bearings, np.stack([np.cos(angles), np.sin(angles)], axis=1)])
    seq = replace_at(stream_records(ticks), 'bearings', y.stamp_ns, BearingFrame(y.stamp_ns, ids, Y))
    out, counters, logs, a = feed(settings, seq)
    assert len(out) == len(ticks) and all(estimate_is_sound(e) for e in out)
    assert counters['points_over_cap'] == y.ids.size + extra - 50
    assert out[BAD_TICK].seen_ids.size == 50
    assert np.array_equal(out[BAD_TICK].seen_ids[:y.ids.size], y.ids)   # the first ones kept


def test_the_guard_saves_only_the_rows_algorithm1_can_change():
    """``paper``: the snapshot before a tick holds the map rows of the window and the frame
    (Algorithm1.changed_rows), not the whole map, and the scratch index is not copied; a
    restore after poisoning those rows gives them back exactly."""
    from bcmhe_ros.core.guard import restore, snapshot
    cfg = load_scenario('circle', {'duration': 3.0})
    settings = settings_for_scenario(cfg, 'paper')
    ticks = Simulator(cfg).run()
    with BcdMhe(settings) as est:
        y = ticks[0].bearings
        extra = 10 ** 6 + np.arange(2000)             # a big map: landmarks never seen again
        ang = np.linspace(-np.pi, np.pi, extra.size, endpoint=False)
        est.start(y.stamp_ns, np.concatenate([y.ids, extra]),
                  np.concatenate([y.bearings, np.stack([np.cos(ang), np.sin(ang)], 1)]))
        for t in ticks[1:25]:
            est.step(t.bearings.stamp_ns, np.stack([w.omega for w in t.odometry]),
                     t.inertial.delta, t.bearings.ids, t.bearings.bearings)
        engine, t = est.engine, ticks[25]
        snap = snapshot(engine, t.bearings.ids)
        _kind, state = snap
        saved_rows = state['map'][1][1]
        window_rows = np.unique(np.concatenate([r.seen for r in engine.window]))
        assert len(engine.map) > 2000 and saved_rows.size < 200
        assert np.array_equal(saved_rows, np.union1d(
            window_rows, engine.map.known_rows(t.bearings.ids)))
        assert '_where' not in state
        before = engine.map.means[saved_rows].copy()
        engine.map.means[saved_rows] = np.nan
        restore(engine, snap)
        assert np.array_equal(engine.map.means[saved_rows], before)
