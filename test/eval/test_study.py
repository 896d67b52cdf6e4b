"""The study command (``eval.study``, on ``eval.suite``'s runs): every output written, the
numbers independent of the number of processes and equal on a Dask cluster, failures recorded,
claims computed with a sign test, bad input exits 2 with one line and leaves nothing. Tiny
studies only (short durations); the full study is a command (README)."""
import json

import numpy as np
import pytest

from bcmhe_ros.eval import study, suite

TINY = ["--seeds", "2", "--duration", "2", "--profiles", "anchored", "batch"]


def numbers(v):
    """The study's outputs without wall times (and the command line, which names --jobs)."""
    if isinstance(v, dict):
        return {k: numbers(x) for k, x in v.items()
                if k not in suite.TIMING_KEYS and k not in ("command", "traceback")}
    if isinstance(v, list):
        return [numbers(x) for x in v]
    return v


def read(out):
    runs = json.loads((out / "runs.json").read_text())
    summary = json.loads((out / "summary.json").read_text())
    with np.load(out / "series.npz") as z:
        series = {k: z[k] for k in z.files}
    return runs, summary, series


def same(a, b):
    ra, sa, za = a
    rb, sb, zb = b
    assert numbers(ra) == numbers(rb)
    assert numbers(sa) == numbers(sb)
    assert sorted(za) == sorted(zb)
    for k in za:
        np.testing.assert_array_equal(za[k], zb[k], err_msg=k)


def test_defaults_are_the_papers_scenarios_and_estimators():
    assert study.default_estimators() == [suite.default_profile(), "paper", "batch"]
    args = study._parser("study").parse_args([])
    assert args.seeds == 50 and args.scenarios is None and args.baselines == ["dr_inertial"]


def test_outputs_and_determinism_across_process_counts(tmp_path, capsys):
    for jobs in ("1", "2"):
        argv = TINY + ["--jobs", jobs, "--out", str(tmp_path / jobs)]
        assert study.main(argv + (["--no-figures"] if jobs == "2" else [])) == 0
    one, two = read(tmp_path / "1"), read(tmp_path / "2")
    same(one, two)
    runs, summary, series = one
    methods = ["bcmhe:anchored", "bcmhe:batch", "dr_inertial"]
    assert [(r["scenario"], r["seed"], r["method"]) for r in runs["runs"]] == \
        [(s, seed, m) for s in suite.PAPER for seed in (0, 1) for m in methods]
    assert all(r["ok"] for r in runs["runs"])
    for r in runs["runs"]:
        assert r["ticks"] == 21 and 0 < r["pos_rmse_m"] < 0.2 and r["final_pos_m"] > 0
        assert (r["final_landmark_m"] is None) == (r["method"] == "dr_inertial")
    row = summary["summary"]["circle"]["bcmhe:batch"]
    assert row["ok"] == 2 and set(row["pos_rmse_m"]) >= {"mean", "median", "worst", "p10", "p90"}
    assert row["p50_ms_mean"] > 0 and row["p99_ms_mean"] >= row["p50_ms_mean"]
    assert series["circle/bcmhe:batch/pos"].shape == (2, 21)
    assert series["circle/bcmhe:anchored/poses"].shape == (21, 3)      # the sample run
    assert np.isnan(series["snake/dr_inertial/landmark"]).all()
    out = tmp_path / "1"
    assert sorted(p.name for p in out.iterdir()) == \
        ["figures", "runs.csv", "runs.json", "series.npz", "summary.json", "summary.md"]
    assert sorted(p.name for p in (out / "figures").iterdir()) == \
        sorted(f"{s}.{e}" for s in suite.PAPER for e in ("png", "svg"))
    assert all((out / "figures" / f"{s}.png").stat().st_size < 300_000 for s in suite.PAPER)
    csv = (out / "runs.csv").read_text().splitlines()
    assert len(csv) == 1 + 18 and csv[0].startswith("scenario,seed,method")
    md = (out / "summary.md").read_text()
    assert "| circle | batch MHE (P_k,ba) | 2 / 2 |" in md
    assert "snake vs straight, BCD-MHE (anchored): snake better in" in md and "sign test" in md


def test_dask_cluster_gives_the_process_pool_numbers_bit_for_bit(tmp_path, capsys):
    distributed = pytest.importorskip("dask.distributed")
    argv = ["--scenarios", "circle", "snake", "--seeds", "2", "--duration", "1.5",
            "--profiles", "anchored", "--no-figures"]
    assert study.main(argv + ["--jobs", "2", "--out", str(tmp_path / "pool")]) == 0
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster:
        assert study.main(argv + ["--scheduler", cluster.scheduler_address,
                                  "--out", str(tmp_path / "dask")]) == 0
    same(read(tmp_path / "pool"), read(tmp_path / "dask"))


def test_a_failing_run_is_recorded_with_its_seed_and_the_study_goes_on(tmp_path, monkeypatch,
                                                                        capsys):
    def broken(ticks, cfg, job):
        if job.seed == 1:
            raise FloatingPointError("diverged")
        return suite._dr_inertial(ticks, cfg, job)

    monkeypatch.setitem(suite.METHODS, "dr_inertial", suite.Method("inertial DR", broken))
    out = tmp_path / "out"
    assert study.main(["--scenarios", "circle", "--seeds", "3", "--duration", "1", "--jobs", "1",
                       "--profiles", "paper", "--no-figures", "--out", str(out)]) == 0
    runs, summary, series = read(out)
    failed = [r for r in runs["runs"] if not r["ok"]]
    assert [(r["seed"], r["method"]) for r in failed] == [(1, "dr_inertial")]
    assert "FloatingPointError: diverged" in failed[0]["error"]
    row = summary["summary"]["circle"]["dr_inertial"]
    assert row["ok"] == 2 and row["failed"] == [{"seed": 1, "error": failed[0]["error"]}]
    assert np.isnan(series["circle/dr_inertial/pos"][1]).all()
    assert not np.isnan(series["circle/dr_inertial/pos"][[0, 2]]).any()
    assert "circle seed 1 inertial DR: FloatingPointError" in (out / "summary.md").read_text()


def test_sign_test_and_convergence_claim():
    t = study.sign_test([1, 1, 1, 1, 1, 1, 1, 1, None, 3], [2] * 10)
    assert (t["pairs"], t["wins"], t["losses"]) == (9, 8, 1)
    assert t["p"] == pytest.approx(0.0390625)               # 2 * P(X <= 1), X ~ B(9, 1/2)
    poses = np.zeros((100, 3))
    poses[:, 2] = np.linspace(0, 4 * np.pi, 100)
    end = study.first_loop_end(poses)
    assert end == 50
    t_axis = np.arange(100)
    pos = np.tile(np.where(t_axis <= end, t_axis / 50, 0.5), (3, 1)).astype(np.float32)
    series = {("circle", "bcmhe:x"): {"pos": pos, "landmark": pos * 2, "truth_poses": poses}}
    claims = study.check_claims([], series, ["circle"], ["bcmhe:x"], [0, 1, 2])
    assert [c["verdict"] for c in claims] == ["holds", "holds"]
    series[("circle", "bcmhe:x")]["pos"] = np.tile(t_axis / 50, (3, 1)).astype(np.float32)
    claims = study.check_claims([], series, ["circle"], ["bcmhe:x"], [0, 1, 2])
    assert claims[0]["verdict"] == "does not hold" and "NOT bounded" in claims[0]["line"]


@pytest.mark.parametrize("argv, names", [
    (["--scenarios", "nowhere"], "nowhere"),
    (["--profiles", "ekf"], "ekf"),
    (["--baselines", "ekf"], "ekf"),
    (["--seeds", "0"], "--seeds"),
    (["--seeds", "-2"], "--seeds"),
    (["--seeds", "x"], "--seeds"),
    (["--duration", "-1"], "duration"),
    (["--jobs", "0"], "--jobs"),
])
def test_bad_input_exits_2_with_one_line(argv, names, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        study.main(argv + ["--out", str(tmp_path / "out")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and names in err, err
    assert not (tmp_path / "out").exists()


def test_unwritable_out_exits_2_with_one_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(SystemExit) as e:
        study.main(["--seeds", "1", "--out", str(blocker / "out")])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--out" in err, err
