"""Time jumps at the TickAssembler (``time_jump``, ``reset_on_backward_jump``): a single
glitched stamp (+1 h) is dropped and does not poison its stream; a real jump of every stream
restarts the estimator instead of running the hour of ticks in between; a backward jump
restarts only when asked."""
import dataclasses

import numpy as np

from bcmhe_ros.core.tick_assembler import TickAssembler
from bcmhe_ros.eval.evaluation import settings_for_scenario
from sim_ros import Simulator, load_scenario

HOUR = 3600 * 10 ** 9


def records(shift_from=None, shift=0):
    """The circle's records in arrival order, stamps from tick ``shift_from`` on moved by
    ``shift`` ns."""
    cfg = load_scenario('circle', overrides={'duration': 6.0})
    out = []
    for t in Simulator(cfg, seed=0).run():
        d = shift if shift_from is not None and t.k >= shift_from else 0
        for w in t.odometry:
            out.append(('w', dataclasses.replace(w, stamp_ns=w.stamp_ns + d)))
        if t.inertial is not None:
            out.append(('i', dataclasses.replace(t.inertial, start_ns=t.inertial.start_ns + d,
                                                 end_ns=t.inertial.end_ns + d)))
        out.append(('b', dataclasses.replace(t.bearings, stamp_ns=t.bearings.stamp_ns + d)))
    return cfg, out


def run(cfg, recs, **changes):
    a = TickAssembler(settings_for_scenario(cfg, **changes), log=lambda line: None)
    add = {'w': a.add_wheel_speeds, 'i': a.add_inertial, 'b': a.add_bearings}
    est = []
    for kind, r in recs:
        est += add[kind](r)
    return a, est


def test_a_single_glitched_stamp_is_dropped_and_the_stream_goes_on():
    cfg, recs = records()
    i = [n for n, (kind, _) in enumerate(recs) if kind == 'w'][200]
    recs[i] = ('w', dataclasses.replace(recs[i][1], stamp_ns=recs[i][1].stamp_ns + HOUR))
    a, est = run(cfg, recs)
    assert len(est) == cfg.n_ticks + 1                      # every tick, none skipped
    assert a.counters['time_glitches'] == 1 and a.counters['time_jumps'] == 0
    assert a.counters['stamp_backwards'] == 0               # the stream is not poisoned
    assert a.counters['odometry_gaps'] == 1                 # the glitched sample is missing
    assert all(np.all(np.isfinite(e.pose)) for e in est)


def test_a_real_jump_restarts_instead_of_running_the_hour_between():
    cfg, recs = records(shift_from=30, shift=HOUR)
    a, est = run(cfg, recs)
    assert a.counters['time_jumps'] == 1 and a.counters['time_glitches'] == 0
    stamps = [e.stamp_ns for e in est]
    assert len(est) <= cfg.n_ticks + 1                      # not 36,000 ticks of the gap
    after = [e for e in est if e.stamp_ns >= HOUR]
    assert after and after[0].k == 0 and after[-1].k == len(after) - 1   # a fresh estimator
    assert stamps == sorted(stamps) and all(np.all(np.isfinite(e.pose)) for e in est)
    assert len(after) >= cfg.n_ticks - 30 - 1


def test_a_backward_jump_restarts_only_when_asked():
    cfg, recs = records(shift_from=30, shift=-HOUR)
    a, est = run(cfg, recs)
    assert a.counters['time_jumps'] == 0 and a.counters['stamp_backwards'] > 0
    assert len(est) == 30                                   # the rest rejected as backwards
    a, est = run(cfg, recs, reset_on_backward_jump=True)
    assert a.counters['time_jumps'] == 1
    assert [e.k for e in est][30] == 0 and len(est) >= cfg.n_ticks - 1


def test_after_a_forward_jump_the_old_timeline_cannot_restart_the_estimator_in_the_past():
    """Found by the fuzz test: the first bearing frame glitched +1 h (nothing to compare it
    with, so it starts the estimator at 1 h), the rest of the run rejected as backwards, then
    two wheel samples +1 h confirm a jump and restart the estimator. A frame of the old
    timeline after that must not start it again at 1.5 s: estimates stay in time order."""
    cfg, recs = records()
    last = next(n for n, (kind, r) in enumerate(recs) if kind == 'b' and r.stamp_ns == 15 * 10 ** 8)
    recs = recs[:last + 1]                                  # up to the frame at 1.5 s
    first_b = next(n for n, (kind, _) in enumerate(recs) if kind == 'b')
    recs[first_b] = ('b', dataclasses.replace(recs[first_b][1],
                                              stamp_ns=recs[first_b][1].stamp_ns + HOUR))
    wheels = [n for n, (kind, _) in enumerate(recs) if kind == 'w']
    for n in wheels[-3:-1]:                                 # two samples confirm the jump
        recs[n] = ('w', dataclasses.replace(recs[n][1], stamp_ns=recs[n][1].stamp_ns + HOUR))
    a, est = run(cfg, recs)
    stamps = [e.stamp_ns for e in est]
    assert stamps == sorted(stamps) and stamps[0] == recs[first_b][1].stamp_ns
    assert a.counters['time_jumps'] == 1
    assert a.counters['bearings_backwards'] >= 1            # the 1.5 s frame, after the jump
    assert all(s >= HOUR for s in stamps)
