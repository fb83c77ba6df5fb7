"""experiments/compare.py and experiments/sqp_iterations.py end to end (short runs)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments import compare, sqp_iterations


def test_compare_quick_writes_every_file(tmp_path):
    args = compare.parse_args([])  # the original's solver only with --solver both (issue 24)
    assert compare.expand_specs(args.policies, args.solver) == ["nldmpf", "olfati-saber"]
    out = compare.main(["--quick", "--solver", "both", "--out", str(tmp_path / "cmp"), "--no-progress"])
    rows = json.loads((out / "summary.json").read_text())
    assert [r["policy"] for r in rows] == ["nldmpf", "nldmpf-original", "olfati-saber"]
    for row in rows:
        assert set(row) == {"policy", *compare.TABLE_KEYS}
        assert row["d_a_final"] > 0 and row["rms_input"] > 0
    assert (out / "table.csv").read_text().splitlines()[0].split(",")[0] == "policy"
    for name in ("fig3_distances.png", "fig4_trajectories.png"):
        assert (out / name).stat().st_size > 10_000
    for policy, dt in (("nldmpf", 0.3), ("nldmpf-original", 0.3), ("olfati-saber", 0.02)):
        data = np.load(out / f"trajectory_{policy}.npz")
        T = len(data["t"])
        assert T == round(compare.QUICK_DURATION / dt)
        assert data["states"].shape == (T, 20, 5) and data["actions"].shape == (T, 20, 2)
        assert data["obstacles"].shape == (6, 3) and np.allclose(data["target"], (85, 85))
        assert np.all(np.abs(data["actions"]) <= 1.0)
    # a second run never overwrites the first
    again = compare.main(["--quick", "--policies", "olfati-saber", "--out", str(tmp_path / "cmp"),
                          "--no-progress"])
    assert again != out and (out / "summary.json").exists()


def test_compare_monte_carlo_resumes(tmp_path):
    args = ["--policies", "olfati-saber", "--seeds", "2", "--duration", "2", "--out", str(tmp_path / "mc"),
            "--no-progress"]
    out = compare.main(args)
    rows = json.loads((out / "montecarlo.json").read_text())
    d_a = next(r for r in rows if r["metric"] == "d_a_final")
    assert d_a["n"] == 2 and d_a["ci95_low"] <= d_a["mean"] <= d_a["ci95_high"]
    seed_files = sorted((out / "seeds").glob("*.json"))
    assert len(seed_files) == 2
    stamp = seed_files[0].stat().st_mtime_ns
    assert compare.main(args + ["--resume"]) == out  # finished seeds are not run again
    assert seed_files[0].stat().st_mtime_ns == stamp
    assert compare.main(args + ["--force"]) == out  # starts over: every seed runs again
    assert seed_files[0].stat().st_mtime_ns != stamp


def test_compare_perturbed_starts_report_the_spread(tmp_path):
    out = compare.main(["--policies", "olfati-saber", "--perturb", "1e-3", "--perturb-seeds", "2", "--duration", "2",
                        "--out", str(tmp_path / "pert"), "--no-progress"])
    rows = json.loads((out / "perturbed.json").read_text())
    d_o = next(r for r in rows if r["metric"] == "d_a_final")
    assert d_o["n"] == 2 and d_o["min"] <= d_o["mean"] <= d_o["max"]
    runs = [json.loads(p.read_text())["result"] for p in sorted((out / "perturbed").glob("*.json"))]
    assert [r["perturb_m"] for r in runs] == [1e-3, 1e-3] and runs[0]["d_a_final"] != runs[1]["d_a_final"]
    start = compare.perturbed_initial_states
    a, b, paper = start("obstacles", 1e-3, 0), start("obstacles", 1e-3, 0), start("obstacles", 1e-12, 0)
    assert np.array_equal(a, b) and 1e-4 < np.abs(a - paper)[:, :2].max() < 5e-3
    assert np.array_equal(a[:, 2:], paper[:, 2:])
    for bad in (["--perturb", "0"], ["--perturb", "nan"], ["--perturb", "1e-3", "--seeds", "2"]):
        with pytest.raises(SystemExit):
            compare.main(bad + ["--out", str(tmp_path / "bad"), "--no-progress"])


def test_compare_shield_puts_every_policy_inside_the_shield(tmp_path):
    out = compare.main(["--policies", "zero", "bc=distilled", "--shield", "--duration", "3", "--out",
                        str(tmp_path / "sh"), "--no-progress"])
    rows = json.loads((out / "summary.json").read_text())
    assert [r["policy"] for r in rows] == ["shielded:zero", "shielded:bc"]
    stats = json.loads((out / "diagnostics.json").read_text())["shielded:zero"]["policy_stats"]
    assert stats["shield_agent_steps"] == 10 * 20 and stats["shield_infeasible"] == 0
    assert (out / "trajectory_shielded_zero.npz").exists() and (out / "trajectory_shielded_bc.npz").exists()
    assert compare.expand_specs(["shielded:nldmpf"], "both") == ["shielded:nldmpf", "shielded:nldmpf-original"]
    assert compare.model_files_sha256("shielded:distilled") is None


def test_expand_specs_by_solver():
    assert compare.expand_specs(["nldmpf", "olfati-saber"], "both") == ["nldmpf", "nldmpf-original", "olfati-saber"]
    assert compare.expand_specs(["nldmpf"], "original") == ["nldmpf-original"]
    assert compare.expand_specs(["nldmpf", "nldmpf-original"], "exact") == ["nldmpf", "nldmpf-original"]
    assert compare.make_policy("nldmpf-original", "obstacles").config.sqp.hessian == "bfgs"
    with pytest.raises(ValueError, match="solver"):
        compare.expand_specs(["nldmpf"], "fmincon")


def test_confidence_interval_matches_hand_computation():
    mean, std, low, high = compare.confidence_interval(np.array([1.0, 2.0, 3.0]))
    assert mean == 2.0 and std == 1.0
    # t_{0.975, 2} = 4.302652729911275; half width = 4.3027 * 1 / sqrt(3)
    assert np.isclose(high - mean, 4.302652729911275 / np.sqrt(3))


def test_unknown_policy_is_reported():
    with pytest.raises(ValueError, match="unknown policy"):
        compare.make_policy("nonsense", "obstacles")


def test_sqp_iterations_short_run(tmp_path):
    out = sqp_iterations.main(["--n-sqp", "1", "3", "--duration", "3", "--out", str(tmp_path / "fig2"),
                               "--no-progress"])
    summary = json.loads((out / "summary.json").read_text())
    assert [(r["solver"], r["n_sqp"]) for r in summary["runs"]] == [("exact", 1), ("exact", 3), ("original", 1),
                                                                     ("original", 3)]
    for r in summary["runs"]:
        assert {"J_q_final", "J_q_5s", "J_q_10s", "J_q_15s", "ms_per_agent_step"} <= set(r)
        assert r["qp_failures"] == 0
    assert (out / "fig2_sqp_iterations.png").exists()
    assert (out / "jq_series.csv").read_text().startswith(
        "t,J_q_exact_nsqp_1,J_q_exact_nsqp_3,J_q_original_nsqp_1,J_q_original_nsqp_3")
    with pytest.raises(SystemExit):
        sqp_iterations.main(["--n-sqp", "0", "--out", str(tmp_path / "bad"), "--no-progress"])
