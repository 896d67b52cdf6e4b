"""The causal MAP (``eval.causal_map``) is the optimum of exactly our information up to each
checkpoint: LM converged, the same mode from a causal start and from the truth, no worse a
cost than iSAM2's estimate of the same problem, and the same estimate to millimetres."""
import functools

import numpy as np
import pytest

from bcmhe_ros.eval import causal_map as cm
from bcmhe_ros.eval import gtsam_peers as gp
from bcmhe_ros.eval.evaluation import settings_for_scenario
from bcmhe_ros.eval.suite import resolve_scenario
from sim_ros import Simulator, load_scenario


@functools.lru_cache(maxsize=None)
def run(seed=0, duration=20.0):
    cfg = load_scenario(resolve_scenario("corridor_snake"), overrides={"duration": duration})
    sim = Simulator(cfg, seed=seed)
    ticks = sim.run()
    truth = np.array([t.truth.pose for t in ticks])
    tl = {int(j): sim.landmarks[i] for i, j in enumerate(sim.landmark_ids)}
    return cfg, ticks, truth, tl


def test_checkpoints_every_n_ticks_and_the_last():
    assert cm.checkpoints(10, 4).tolist() == [3, 7, 9]
    assert cm.checkpoints(8, 4).tolist() == [3, 7]
    assert cm.checkpoints(3, 1).tolist() == [0, 1, 2]
    with pytest.raises(ValueError, match="every"):
        cm.checkpoints(10, 0)


def test_the_causal_map_is_the_mode_of_our_information():
    cfg, ticks, truth, tl = run()
    st = settings_for_scenario(cfg)
    warm = cm.run_causal_map(ticks, cfg, st, every=50)
    from_truth = cm.run_causal_map(ticks, cfg, st, every=50, start="truth", truth_poses=truth,
                                   truth_landmarks=tl)
    assert warm["ticks"].tolist() == [49, 99, 149, 199, 200]
    assert warm["converged"].all() and from_truth["converged"].all()
    # one mode: from the previous solution and from the truth LM ends at the same point
    # (measured: 1.2e-7)
    np.testing.assert_allclose(warm["poses"], from_truth["poses"], rtol=0, atol=1e-6)
    # it is the minimum of its cost: iSAM2 on the same factors (its estimate after the last
    # update is of the same problem) costs at least as much (measured: 6747.78 against
    # 6747.73), and lands within a millimetre (0.15 mm); its causal estimates, one
    # relinearisation step per tick, are within 0.4 mm of the checkpoints' solutions
    isam = gp.run_isam2(ticks, cfg, use_wheels=True, z0=cm.Z0,
                        entry_prior=lambda z, y: tuple(
                            a[0] for a in cm.initialise_landmarks(st, z, y[None])))
    values = warm["values"]
    other = type(values)()
    for k in range(len(ticks)):
        other.insert(gp.X(k), isam["smoothed_poses"][k])
    for j, l in isam["landmarks"].items():
        other.insert(gp.L(j), l)
    graph = warm["graph"]
    assert graph.error(values) <= graph.error(other) + 1e-9
    assert warm["final_error"][-1] == pytest.approx(graph.error(values), rel=1e-12)
    assert np.abs(isam["smoothed_poses"][-1] - warm["poses"][-1]).max() < 1e-3
    assert np.abs(isam["poses"][warm["ticks"]] - warm["poses"]).max() < 1e-3
    # and it is accurate: the last checkpoint's position error is 2 cm
    assert np.linalg.norm(warm["poses"][-1, :2] - truth[-1, :2]) < 0.05


def test_run_one_scores_ours_dead_reckoning_and_the_causal_map_at_the_same_ticks():
    rec = cm.run_one("corridor_snake", 0, every=50, duration=20.0)
    assert rec["checkpoints"] == 5 and rec["all_converged"]
    for key in ("dr", "ours", "causal_map"):
        assert 0.0 < rec[key] < 0.2, (key, rec[key])
    assert rec["ours_over_dr"] == pytest.approx(rec["ours"] / rec["dr"])
    pc = rec["per_checkpoint"]
    assert pc["ticks"] == [49, 99, 149, 199, 200]
    for key in ("dr", "ours", "causal_map"):       # the RMSE is that of the errors listed
        assert rec[key] == pytest.approx(float(np.sqrt(np.mean(np.square(pc[key])))), rel=1e-12)
    md = cm.summary_markdown([rec])
    assert "| corridor_snake | 0 |" in md and "| corridor_snake | 1 |" in md


def test_a_failed_run_is_a_row_marked_failed_and_the_others_stand():
    bad = cm._run_one(("corridor_snake", 1, 50, "warm", -1.0))   # a negative duration
    assert bad["ok"] is False and "duration" in bad["error"]
    good = {"scenario": "corridor_snake", "seed": 0, "ok": True, "dr": 0.1, "ours": 0.05,
            "causal_map": 0.04, "ours_over_dr": 0.5, "causal_map_over_dr": 0.4,
            "ours_over_causal_map": 1.25, "causal_map_s": 3.0}
    md = cm.summary_markdown([good, bad])
    assert "| corridor_snake | 1 | failed: " in md
    assert "| corridor_snake | 1 (1 failed) | 0.1000 | 0.0500 | 0.0400 | 0 | 0 |" in md
    assert "FAILED" in cm._progress_line(bad) and "0.50x" in cm._progress_line(good)


def test_bad_arguments_exit_2(capsys):
    with pytest.raises(SystemExit) as e:
        cm.main(["--scenarios", "no_such_scenario"])
    assert e.value.code == 2 and "no_such_scenario" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        cm.main(["--every", "0"])
    assert e.value.code == 2
    with pytest.raises(ValueError, match="start"):
        cm.run_causal_map([], None, None, start="oracle")
