"""The Mahalanobis bearing gate (``bearing_gate``): gross outlier bearings of a known landmark
(a misread marker) are left out and reported, good bearings pass, and with the gate off the
outliers pull the map and the pose."""
import dataclasses

import numpy as np

from bcmhe_ros.eval.evaluation import settings_for_scenario
from bcmhe_ros.eval.feed import feed_ticks
from sim_ros import Simulator, load_scenario

BAD = range(150, 160)
"""Ticks at which one landmark's bearing is misread (0.5 rad off: 16 sigma)."""


def run(gate):
    cfg = load_scenario("circle", overrides={"duration": 20.0})
    sim = Simulator(cfg, seed=1)
    ticks = sim.run()
    truth = dict(zip(sim.landmark_ids.tolist(), sim.landmarks))
    bad_id = int(ticks[BAD[0]].bearings.ids[0])
    c, s = np.cos(0.5), np.sin(0.5)
    for k in BAD:
        t = ticks[k]
        i = np.flatnonzero(t.bearings.ids == bad_id)
        Y = t.bearings.bearings.copy()
        Y[i] = Y[i] @ np.array([[c, s], [-s, c]])       # rotated by +0.5 rad
        ticks[k] = dataclasses.replace(t, bearings=dataclasses.replace(t.bearings, bearings=Y))
    est = {tick.k: (e, np.hypot(*(e.pose[:2] - tick.truth.pose[:2])))
           for tick, e in feed_ticks(ticks, settings_for_scenario(cfg, bearing_gate=gate))}
    last = est[BAD[-1]][0]
    lm_err = np.linalg.norm(last.landmarks[list(last.landmark_ids).index(bad_id)] - truth[bad_id])
    return est, bad_id, lm_err


def test_outliers_are_gated_and_reported_and_good_bearings_pass():
    gated, bad_id, lm_gated = run(25.0)
    seen_bad = [k for k in BAD if bad_id in gated[k][0].gated_ids]
    assert len(seen_bad) >= 5 and all(list(gated[k][0].gated_ids) == [bad_id] for k in seen_bad)
    assert all(bad_id not in gated[k][0].seen_ids for k in seen_bad)
    n_good = sum(e.seen_ids.size for e, _ in gated.values())
    assert sum(e.gated_ids.size for e, _ in gated.values()) == len(seen_bad) and n_good > 5000
    plain, _, lm_plain = run(0.0)
    assert all(e.gated_ids.size == 0 for e, _ in plain.values())
    # measured: landmark 0.016 m (gated) against 0.083 m (not gated); pose 3.3 vs 4.0 cm
    assert lm_gated < 0.04 and lm_plain > 2 * lm_gated, (lm_gated, lm_plain)
