"""The scenario suite and its study runner: the YAMLs say what they hold, the study is
deterministic whatever --jobs, a failing run is recorded and the study goes on, bad input exits
2 with one line. Tiny studies only (short durations); the full study is a command."""
import json
import re
import subprocess
import sys
from pathlib import Path

import gtsam
import numpy as np
import pytest

from bcmhe_ros.core.settings import PROFILES
from bcmhe_ros.eval import gtsam_peers, suite
from sim_ros import Simulator, load_scenario

BANDS = {"circle3": (10, 30), "corridor_straight": (20, 45), "corridor_snake": (20, 45),
         "sparse": (2, 8), "dense": (100, np.inf), "double_noise": (10, 30)}
"""Mean landmarks seen per tick (lower bound exclusive except dense's, upper inclusive), as
documented at the top of each YAML."""


def test_the_suite_is_the_six_documented_scenarios():
    assert set(suite.SUITE) == set(BANDS)
    assert sorted(p.stem for p in suite.suite_file("circle3").parent.glob("*.yaml")) == \
        sorted(suite.SUITE)


@pytest.mark.parametrize("name", suite.SUITE)
def test_suite_yaml_loads_and_sees_what_it_documents(name):
    path = suite.resolve_scenario(name)
    text = path.read_text()
    cfg = load_scenario(path)
    assert cfg.name == name
    for line in text.splitlines():        # every key with a value is commented
        if line.strip() and not line.lstrip().startswith("#") and not line.rstrip().endswith(":"):
            assert "#" in line, line
    a, b = Simulator(cfg, seed=0), Simulator(cfg, seed=1)
    seen = np.array([t.bearings.ids.size for t in a.ticks()])
    lo, hi = BANDS[name]
    assert (seen.mean() >= lo if name == "dense" else seen.mean() > lo) and seen.mean() <= hi
    assert f"mean {seen.mean():.1f}, {seen.min()}..{seen.max()}" in text
    # the layout is fixed by landmarks.seed; the seed varies the noise only
    np.testing.assert_array_equal(a.landmarks, b.landmarks)
    ta, tb = next(iter(a.ticks())), next(iter(b.ticks()))
    assert not np.array_equal(ta.bearings.bearings, tb.bearings.bearings)


def test_paper_scenarios_resolve_and_unknown_names_do_not():
    for name in suite.PAPER:
        assert suite.resolve_scenario(name).name == f"{name}.yaml"
    with pytest.raises(FileNotFoundError, match="unknown scenario 'nowhere'"):
        suite.resolve_scenario("nowhere")


def test_default_profiles_are_the_package_default_and_paper():
    default = suite.default_profile()
    assert default in PROFILES
    from bcmhe_ros.core import settings
    assert default == getattr(settings, "DEFAULT_PROFILE", default)
    assert suite.default_profiles()[0] == default and "paper" in suite.default_profiles()


def numbers(v):
    """The study's outputs without wall times (and the command line, which names --jobs)."""
    if isinstance(v, dict):
        return {k: numbers(x) for k, x in v.items()
                if k not in suite.TIMING_KEYS and k not in ("command", "traceback")}
    if isinstance(v, list):
        return [numbers(x) for x in v]
    return v


TINY = ["--scenarios", "circle3", "corridor_snake", "--seeds", "2", "--duration", "3"]


def read(out):
    runs = [json.loads(line) for line in (out / "runs.jsonl").read_text().splitlines()]
    return runs, json.loads((out / "summary.json").read_text())


def test_study_numbers_do_not_depend_on_jobs(tmp_path, capsys):
    for jobs in ("1", "2"):
        assert suite.main(TINY + ["--jobs", jobs, "--out", str(tmp_path / jobs)]) == 0
    runs1, summary1 = read(tmp_path / "1")
    runs2, summary2 = read(tmp_path / "2")
    methods = [m for m in suite.DEFAULT_METHODS if m != "bcmhe"] + \
        [f"bcmhe:{p}" for p in suite.default_profiles()]
    assert [(r["scenario"], r["seed"], r["method"]) for r in runs1] == \
        [(s, seed, m) for s in ("circle3", "corridor_snake") for seed in (0, 1) for m in methods]
    assert all(r["ok"] for r in runs1), [r["error"] for r in runs1 if not r["ok"]]
    assert numbers(runs1) == numbers(runs2)
    assert numbers(summary1) == numbers(summary2)
    # real numbers, not placeholders: every method has a position error, iSAM2 and ours NEES
    for r in runs1:
        assert 0 < r["pos_rmse_m"] < 0.5 and r["ticks"] == 31
    isam = [r for r in runs1 if r["method"] == "isam2"]
    assert all(r["n_pose_nees"] == 6 and r["pose_nees_mean"] > 0 for r in isam)
    ours = summary1["ours"]
    assert ours == f"bcmhe:{suite.default_profile()}"
    assert summary1["ratios"]["circle3"]["vs_isam2"] == pytest.approx(
        summary1["methods"]["circle3"][ours]["pos_rmse_mean"]
        / summary1["methods"]["circle3"]["isam2"]["pos_rmse_mean"])
    assert sorted(p.name for p in (tmp_path / "1").iterdir()) == \
        ["runs.jsonl", "summary.json", "summary.md"]             # temporary names renamed
    md = (tmp_path / "1" / "summary.md").read_text()
    assert "| circle3 | iSAM2 | 2 / 2 |" in md


def test_the_fixed_lag_peers_take_our_horizon_and_a_long_one_is_isam2(tmp_path, capsys):
    """fls_wheels / fls_wheels_init keep our ``horizon`` N of poses: with N past the run's 31
    ticks (``--set horizon=40``) they give iSAM2's numbers exactly, with the default N = 20 they
    marginalise and differ; *_init maps every landmark it saw at once (no gate)."""
    methods = ["isam2_wheels", "isam2_wheels_init", "fls_wheels", "fls_wheels_init"]
    argv = ["--scenarios", "corridor_snake", "--seeds", "1", "--duration", "3", "--jobs", "1",
            "--cov-every", "10", "--methods"] + methods
    assert suite.main(argv + ["--out", str(tmp_path / "n20")]) == 0
    assert suite.main(argv + ["--set", "horizon=40", "--out", str(tmp_path / "n40")]) == 0
    n20 = {r["method"]: r for r in read(tmp_path / "n20")[0]}
    n40 = {r["method"]: r for r in read(tmp_path / "n40")[0]}
    assert all(r["ok"] for r in list(n20.values()) + list(n40.values()))
    keys = ("pos_rmse_m", "heading_rmse_rad", "landmark_err_m", "pose_nees_quarters")
    for lag, full in (("fls_wheels", "isam2_wheels"), ("fls_wheels_init", "isam2_wheels_init")):
        assert [n40[lag][k] for k in keys] == [n40[full][k] for k in keys]
        assert n20[lag]["pos_rmse_m"] != n20[full]["pos_rmse_m"]
        assert n20[full]["pos_rmse_m"] == n40[full]["pos_rmse_m"]
    assert n20["isam2_wheels_init"]["extra"]["held_ticks_max"] == 0
    assert n20["isam2_wheels"]["extra"]["held_ticks_max"] > 0
    assert n20["isam2_wheels_init"]["n_landmarks"] > n20["isam2_wheels"]["n_landmarks"]


def test_a_failing_run_is_recorded_and_the_study_goes_on(tmp_path, monkeypatch, capsys):
    def indeterminate(ticks, cfg, job):     # a genuine GTSAM IndeterminantLinearSystem
        graph = gtsam.NonlinearFactorGraph()     # two poses linked, none anchored
        graph.add(gtsam_peers.inertial_factor(gtsam_peers.X(0), gtsam_peers.X(1), np.ones(3),
                                              cfg.Q_in))
        values = gtsam.Values()
        values.insert(gtsam_peers.X(0), np.zeros(3))
        values.insert(gtsam_peers.X(1), np.zeros(3))
        gtsam.ISAM2().update(graph, values)

    monkeypatch.setitem(suite.METHODS, "isam2", suite.Method("iSAM2", indeterminate))
    out = tmp_path / "out"
    argv = ["--scenarios", "sparse", "--seeds", "2", "--duration", "2", "--jobs", "1",
            "--methods", "dr_inertial", "isam2", "lm", "--out", str(out)]
    assert suite.main(argv) == 0
    runs, summary = read(out)
    assert [(r["seed"], r["method"], r["ok"]) for r in runs] == [
        (0, "dr_inertial", True), (0, "isam2", False), (0, "lm", True),
        (1, "dr_inertial", True), (1, "isam2", False), (1, "lm", True)]
    for r in runs:
        if not r["ok"]:
            assert re.search(r"Indetermina", r["error"]) and "pos_rmse_m" not in r
    row = summary["methods"]["sparse"]["isam2"]
    assert row["failures"] == 2 and row["ok"] == 0 and row["pos_rmse_mean"] is None
    assert [f["seed"] for f in row["failed"]] == [0, 1]
    assert summary["methods"]["sparse"]["lm"]["ok"] == 2
    assert "sparse seed 1 iSAM2: RuntimeError" in (out / "summary.md").read_text()


@pytest.mark.parametrize("argv, names", [
    (["--scenarios", "nowhere"], "nowhere"),
    (["--methods", "ekf"], "ekf"),
    (["--profiles", "nope"], "nope"),
    (["--seeds", "0"], "--seeds"),
    (["--seeds", "-3"], "--seeds"),
    (["--seeds", "two"], "--seeds"),
    (["--duration", "-1"], "duration"),
    (["--jobs", "0"], "--jobs"),
    (["--first-seed", "-1"], "--first-seed"),
    (["--set", "nope=1"], "nope"),
    (["--set", "inflation_landmarks=abc"], "inflation_landmarks"),
    (["--set", "arrival_frame=sideways"], "arrival_frame"),
    (["--set", "conditional_inflation=0.5"], "conditional_inflation"),
])
def test_bad_input_exits_2_with_one_line(argv, names, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        suite.main(argv + ["--out", str(tmp_path / "out")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and names in err, err
    assert not (tmp_path / "out").exists()


def test_first_seed_extends_a_study_and_pairs_with_dead_reckoning(tmp_path, capsys):
    """--first-seed runs seeds first..first+n-1, the same runs as those seeds of a study from 0;
    the summary pairs each method with inertial dead reckoning seed by seed."""
    argv = ["--scenarios", "corridor_snake", "--duration", "3", "--methods", "dr_inertial",
            "bcmhe", "--profiles", "anchored", "--jobs", "1"]
    assert suite.main(argv + ["--seeds", "3", "--out", str(tmp_path / "all")]) == 0
    assert suite.main(argv + ["--seeds", "2", "--first-seed", "1",
                              "--out", str(tmp_path / "late")]) == 0
    runs_all, _ = read(tmp_path / "all")
    runs_late, summary = read(tmp_path / "late")
    assert [r["seed"] for r in runs_late] == [1, 1, 2, 2]
    assert numbers(runs_late) == numbers(runs_all[2:])
    ours = {r["seed"]: r["pos_rmse_m"] for r in runs_late if r["method"] == "bcmhe:anchored"}
    dr = {r["seed"]: r["pos_rmse_m"] for r in runs_late if r["method"] == "dr_inertial"}
    v = summary["methods"]["corridor_snake"]["bcmhe:anchored"]["vs_dr"]
    assert v["paired"] == 2 and v["above"] == [s for s in (1, 2) if ours[s] > dr[s]]
    assert v["worst_ratio"] == max(ours[s] / dr[s] for s in (1, 2))
    assert ours[v["worst_seed"]] / dr[v["worst_seed"]] == v["worst_ratio"]
    assert "vs_dr" not in summary["methods"]["corridor_snake"]["dr_inertial"]
    assert summary["config"]["first_seed"] == 1
    md = (tmp_path / "late" / "summary.md").read_text()
    assert md.startswith("# Scenario suite: 2 seeds (1..2)")
    assert f"| corridor_snake | {suite.label('bcmhe:anchored')} | {len(v['above'])} / 2" in md


def test_unwritable_out_exits_2_with_one_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(SystemExit) as e:
        suite.main(["--seeds", "1", "--out", str(blocker / "out")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--out" in err, err


def test_peers_command_dispatches_to_the_suite():
    p = subprocess.run([sys.executable, "-m", "bcmhe_ros.eval.peers", "--suite", "--seeds", "0"],
                       capture_output=True, text=True, timeout=60,
                       cwd=Path(__file__).resolve().parents[2])
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.count("\n") == 1 and "--seeds must be > 0" in p.stderr, p.stderr


def test_set_changes_the_settings_of_our_runs_only(tmp_path, capsys):
    """--set: the bcmhe runs use the changed settings (equal to a direct run with them), the
    other methods are untouched, and the summary records the change."""
    from bcmhe_ros.eval.evaluation import settings_for_scenario
    from bcmhe_ros.eval.feed import feed_ticks
    argv = ["--scenarios", "corridor_straight", "--seeds", "1", "--duration", "4",
            "--methods", "dr_inertial", "bcmhe", "--profiles", "anchored", "--jobs", "1"]
    assert suite.main(argv + ["--out", str(tmp_path / "a")]) == 0
    assert suite.main(argv + ["--set", "arrival_frame=map", "--set", "inflation_landmarks=0",
                              "--out", str(tmp_path / "b")]) == 0
    (dr_a, ours_a), _ = read(tmp_path / "a")
    (dr_b, ours_b), summary = read(tmp_path / "b")
    assert summary["config"]["settings"] == {"arrival_frame": "map", "inflation_landmarks": 0.0}
    assert dr_a["pos_rmse_m"] == dr_b["pos_rmse_m"]
    assert ours_a["pos_rmse_m"] != ours_b["pos_rmse_m"]
    cfg = load_scenario(suite.resolve_scenario("corridor_straight"), {"duration": 4.0})
    ticks = Simulator(cfg, seed=0).run()
    truth = np.array([t.truth.pose for t in ticks])
    poses = np.array([e.pose for _, e in feed_ticks(ticks, settings_for_scenario(
        cfg, "anchored", workers=1, arrival_frame="map", inflation_landmarks=0.0))])
    rmse = float(np.sqrt(np.mean(np.sum((poses[:, :2] - truth[:, :2]) ** 2, axis=1))))
    assert ours_b["pos_rmse_m"] == pytest.approx(rmse, rel=1e-12)


def test_trajectories_hold_each_runs_poses_truth_covariances_and_map(tmp_path, capsys):
    """--trajectories: one .npz per run; its errors are those of its poses against its truth,
    and agree with the run's RMSE in runs.jsonl."""
    out = tmp_path / "t"
    assert suite.main(["--scenarios", "corridor_snake", "--seeds", "1", "--duration", "3",
                       "--methods", "dr_inertial", "isam2", "bcmhe", "--profiles", "anchored",
                       "--jobs", "1", "--trajectories", "--out", str(out)]) == 0
    runs, _ = read(out)
    assert len(runs) == 3 and all("series" not in r for r in runs)
    for r in runs:
        z = np.load(out / "trajectories" / f"corridor_snake_seed0_{r['method'].replace(':', '_')}.npz")
        assert z["poses"].shape == z["truth_poses"].shape == (31, 3)
        err = np.linalg.norm(z["poses"][:, :2] - z["truth_poses"][:, :2], axis=1)
        np.testing.assert_allclose(z["pos"], err, rtol=1e-6, atol=1e-7)
        assert np.sqrt(np.mean(err ** 2)) == pytest.approx(r["pos_rmse_m"], rel=1e-9)
        if r["method"] != "dr_inertial":
            C = z["pose_covariances"]
            assert C.shape[1:] == (3, 3) and len(C) == len(z["pose_covariance_ticks"]) > 0
            assert np.all(np.linalg.eigvalsh(C) > 0)
            assert len(z["landmark_ids"]) == len(z["landmarks"]) > 0
