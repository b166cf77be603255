"""`pipeline bench`: the Pareto front and the scaling fit (pure functions, hand-computed cases),
and `--quick` end to end on the tiny capture through the real runner."""

from __future__ import annotations

import json
import math

import pytest

from pipeline.bench import QUICK_SETTINGS, Point, fit_power_law, pareto_front, peer_comparison, seed_figures
from pipeline.cli import main
from pipeline.registry import default_registry


def test_pareto_front_lower_is_better():
    pts = [(1.0, 5.0),   # 0: fastest → on the front
           (2.0, 3.0),   # 1: on the front
           (3.0, 4.0),   # 2: slower and worse than 1
           (4.0, 1.0),   # 3: most accurate → on the front
           (2.0, 3.0),   # 4: duplicate of 1: neither beats the other, both kept
           (5.0, 1.0),   # 5: as accurate as 3 but slower
           (0.5, None),  # 6: no value: never on the front
           (2.0, 3.5)]   # 7: as fast as 1 but worse
    assert pareto_front(pts) == [0, 1, 4, 3]


def test_pareto_front_higher_is_better_and_edge_cases():
    psnr = [(10.0, 26.0), (20.0, 27.5), (30.0, 27.0), (40.0, 29.0), (5.0, float("nan"))]
    assert pareto_front(psnr, higher_is_better=True) == [0, 1, 3]
    assert pareto_front(psnr, higher_is_better=False) == [0]  # as an error, 26 is the best and the fastest
    assert pareto_front([]) == []
    assert pareto_front([(1.0, 1.0)]) == [0]


def test_power_law_fit():
    xs = [1e5, 1e6, 1e7]
    alpha, c = fit_power_law(xs, [3.0 * x ** 1.5 for x in xs])
    assert alpha == pytest.approx(1.5, abs=1e-9) and c == pytest.approx(3.0, rel=1e-6)
    assert fit_power_law([1e5], [2.0]) is None  # one size: no exponent
    alpha, _ = fit_power_law([1.0, 2.0, 4.0], [1.0, 2.2, 3.9])
    assert 0.9 < alpha < 1.05


@pytest.fixture(scope="module")
def quick(tiny_capture, tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    code = main(["bench", "--quick", "--out", str(out), "--capture", f"tiny={tiny_capture}"],
                registry=default_registry())
    assert code == 0
    return out


def test_quick_bench_records_every_setting_through_the_runner(quick):
    result = json.loads((quick / "bench.json").read_text())
    assert result["quick"] is True and result["sizes"] == ["tiny"]
    assert result["captures"]["tiny"]["cameras"] == 16 and result["captures"]["tiny"]["N"] > 0
    points = [p for p in result["points"] if p["kind"] != "peer"]
    assert [(p["stage"], p["setting"]) for p in points] == [(s.stage, s.name) for s in QUICK_SETTINGS]
    for p in points:
        assert p["status"] == "ran", p
        assert p["seconds"] > 0 and p["cpu_seconds"] > 0 and p["peak_rss_mb"] > 50
        assert math.isfinite(p["value"]) and p["metric"].startswith(p["stage"] + ".")
    # the sfm settings shared one ingest and one calibrate run through the cache
    work = quick / "work" / "tiny" / "stages"
    n_sfm = sum(s.stage == "sfm" for s in QUICK_SETTINGS)
    assert [len(list((work / s).iterdir())) for s in ("ingest", "calibrate", "sfm")] == [1, 1, n_sfm]
    for name in result["figures"]:
        assert (quick / name).read_bytes()[:4] == b"\x89PNG"
    assert result["analysis"]["scaling"]["sfm"]["alpha"] is None  # one size: nothing to fit


def test_quick_bench_fronts_match_the_recorded_points(quick):
    result = json.loads((quick / "bench.json").read_text())
    for group, front in result["analysis"]["fronts"].items():
        size, stage, kind = group.split("/")
        pts = [p for p in result["points"] if (p["size"], p["stage"]) == (size, stage)
               and {"peer": "stage"}.get(p["kind"], p["kind"]) == kind and p["status"] != "failed" and not p["incomplete"]]
        assert [p["setting"] for p in pts] == front["points"]
        expect = pareto_front([(p["seconds"], p["value"]) for p in pts], front["higher_is_better"])
        assert front["front"] == [pts[i]["setting"] for i in expect]
        # nothing on the front is dominated by any recorded point
        sign = -1 if front["higher_is_better"] else 1
        for name in front["front"]:
            a = next(p for p in pts if p["setting"] == name)
            assert not any(b["seconds"] <= a["seconds"] and sign * b["value"] <= sign * a["value"]
                           and (b["seconds"], b["value"]) != (a["seconds"], a["value"]) for b in pts)


def test_quick_bench_runs_the_peers_beside_ours(quick):
    """COLMAP's defaults on the same photos and OpenCV's calibrateCamera on the same corners run in
    the same bench, scored with the stages' metrics, and the peers table sets them against ours."""
    result = json.loads((quick / "bench.json").read_text())
    peers = {(p["stage"], p["setting"]): p for p in result["points"] if p["kind"] == "peer"}
    assert set(peers) == {("sfm", "COLMAP defaults"), ("calibrate", "OpenCV calibrateCamera")}
    for p in peers.values():
        assert p["status"] == "ran", p
        assert p["seconds"] > 0 and p["peak_rss_mb"] > 50
    calib = peers[("calibrate", "OpenCV calibrateCamera")]
    assert calib["metrics"]["calibrate.cameras"] == 16 and math.isfinite(calib["value"])
    colmap = peers[("sfm", "COLMAP defaults")]
    assert colmap["metrics"]["sfm.images"] == 16
    # On tiny's plain renders COLMAP's defaults (contrast threshold, 30 inliers) register only a
    # few cameras (measured: 2 of 16, too few to score): the point is kept, marked incomplete.
    if colmap["metrics"]["sfm.registered"] < 16:
        assert colmap["incomplete"] == f"sfm.registered = {colmap['metrics']['sfm.registered']} but sfm.images = 16"
    else:
        assert math.isfinite(colmap["value"])
    rows = {r["stage"]: r for r in result["analysis"]["peers"]}
    assert set(rows) == {"sfm", "calibrate"}
    for stage, r in rows.items():
        assert r["ours"] == "default" and r["speedup"] == pytest.approx(r["peer_seconds"] / r["ours_seconds"])
    assert isinstance(rows["calibrate"]["ours_better"], bool)
    logs = list((quick / "peers").glob("*/peer.log"))
    assert logs and any("Feature extraction" in p.read_text() or "Extract" in p.read_text() for p in logs)


def test_peer_comparison_against_the_first_setting_by_hand():
    def pt(stage, setting, kind, seconds, value, **kw):
        return Point(size="tiny", stage=stage, setting=setting, overrides=[], preset="fast", status="ran",
                     seconds=seconds, value=value, kind=kind, **kw)

    points = [pt("sfm", "default", "stage", 2.0, 0.1), pt("sfm", "features_1024", "stage", 1.0, 0.3),
              pt("sfm", "COLMAP defaults", "peer", 5.0, 0.2),
              pt("nerf", "steps_100", "stage", 10.0, 25.0), pt("nerf", "no lighting", "peer", 8.0, 20.0),
              pt("normals", "default", "stage", 9.0, 5.0),
              pt("normals", "default: estimator ls", "substep", 0.5, 12.0),
              pt("normals", "default: estimator robust", "substep", 2.0, 6.0)]
    rows = {r["stage"]: r for r in peer_comparison(points)}
    assert rows["sfm"]["ours"] == "default" and rows["sfm"]["speedup"] == pytest.approx(2.5)
    assert rows["sfm"]["ours_better"] is True  # 0.1° against 0.2°
    assert rows["nerf"]["speedup"] == pytest.approx(0.8) and rows["nerf"]["ours_better"] is True  # PSNR: higher
    assert rows["normals"]["ours"] == "default: estimator robust" and rows["normals"]["peer"] == "default: estimator ls"
    assert rows["normals"]["speedup"] == pytest.approx(0.25) and rows["normals"]["ours_better"] is True
    failed = [pt("sfm", "default", "stage", 2.0, 0.1), Point(size="tiny", stage="sfm", setting="COLMAP defaults",
                                                              overrides=[], preset="", status="failed", kind="peer")]
    assert peer_comparison(failed) == []


def test_quick_bench_again_is_served_from_the_cache(quick, tiny_capture, capsys):
    code = main(["bench", "--quick", "--out", str(quick), "--capture", f"tiny={tiny_capture}", "--stages", "sfm"],
                registry=default_registry())
    assert code == 0
    result = json.loads((quick / "bench.json").read_text())
    assert {p["stage"] for p in result["points"]} == {"sfm"}
    assert {p["status"] for p in result["points"] if p["kind"] != "peer"} == {"cached"}
    assert [p["status"] for p in result["points"] if p["kind"] == "peer"] == ["ran"]  # a peer is timed anew
    assert "| tiny | sfm | default |" in capsys.readouterr().out


def test_bench_rejects_bad_options(tmp_path, capsys):
    assert main(["bench", "--sizes", "huge", "--out", str(tmp_path)], registry=default_registry()) == 2
    assert "--sizes: unknown size 'huge'" in capsys.readouterr().err
    assert main(["bench", "--capture", f"tiny={tmp_path}", "--out", str(tmp_path)], registry=default_registry()) == 2
    assert "capture.yaml not found" in capsys.readouterr().err


def test_seed_figures_mean_and_worst_by_hand():
    runs = [{"size": "small", "stage": "normals", "seed": 3,
             "metrics": {"normals.mae_deg": 5.0, "normals.fused.cotton.mae_deg": 1.5, "normals.fused.sequins.mae_deg": 9.0}},
            {"size": "small", "stage": "normals", "seed": 4,
             "metrics": {"normals.mae_deg": 4.0, "normals.fused.cotton.mae_deg": 2.5, "normals.fused.sequins.mae_deg": None}},
            {"size": "small", "stage": "normals", "seed": 5,
             "metrics": {"normals.mae_deg": 6.0, "normals.fused.cotton.mae_deg": 2.0, "normals.fused.sequins.mae_deg": 11.0}},
            {"size": "small", "stage": "nerf", "seed": 3, "metrics": {"nerf.psnr": 30.0, "nerf.psnr.silk": 31.0}},
            {"size": "small", "stage": "nerf", "seed": 4, "metrics": {"nerf.psnr": 28.0, "nerf.psnr.silk": 33.0}}]
    rows = {(r["stage"], r["metric"]): r for r in seed_figures(runs)}
    mae = rows[("normals", "normals.mae_deg")]
    assert mae["mean"] == pytest.approx(5.0) and mae["worst"] == 6.0 and mae["worst_seed"] == 5  # lower is better
    assert mae["seeds"] == [3, 4, 5] and mae["values"] == [5.0, 4.0, 6.0]
    cotton = rows[("normals", "normals.fused.cotton.mae_deg")]
    assert cotton["mean"] == pytest.approx(2.0) and cotton["worst"] == 2.5 and cotton["worst_seed"] == 4
    sequins = rows[("normals", "normals.fused.sequins.mae_deg")]  # missing on seed 4: left out there
    assert sequins["seeds"] == [3, 5] and sequins["mean"] == pytest.approx(10.0) and sequins["worst"] == 11.0
    psnr = rows[("nerf", "nerf.psnr")]  # higher is better: the worst is the lowest
    assert psnr["mean"] == pytest.approx(29.0) and psnr["worst"] == 28.0 and psnr["worst_seed"] == 4
    assert rows[("nerf", "nerf.psnr.silk")]["worst"] == 31.0
    assert ("nerf", "nerf.ssim") not in rows  # no seed has it


def test_bench_over_seeds_through_the_runner(tiny_capture, tmp_path, capsys):
    """`--seeds` generates a capture per seed unless one is there: the tiny capture (seed 0) stands
    in for seed 0's, so only the runner and the table are exercised here."""
    (tmp_path / "captures").mkdir()
    (tmp_path / "captures" / "tiny-seed0").symlink_to(tiny_capture, target_is_directory=True)
    code = main(["bench", "--seeds", "0", "--sizes", "tiny", "--stages", "ingest", "--out", str(tmp_path)],
                registry=default_registry())
    assert code == 0
    result = json.loads((tmp_path / "bench.json").read_text())
    assert result["mode"] == "seeds" and result["seeds"] == [0] and result["preset"] == "default"
    (row,) = result["seed_figures"]
    assert row["metric"] == "ingest.mask_iou_mean" and row["seeds"] == [0] and row["mean"] == row["worst"] > 0.9
    assert "| tiny | ingest | ingest.mask_iou_mean |" in capsys.readouterr().out
    assert main(["bench", "--seeds", "x", "--out", str(tmp_path)], registry=default_registry()) == 2
    assert "--seeds 'x': expected comma-separated integers" in capsys.readouterr().err
