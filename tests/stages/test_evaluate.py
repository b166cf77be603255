"""The evaluate stage and the HTML report, on the real tiny chain (ingest → normals).

The radiance field is too slow to train in the unit tests, so these tests install a registry
without nerf and render: evaluate then runs on the stages present (as it does when those stages
are not installed) and says what it left out."""

from __future__ import annotations

import json
import logging
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from pipeline.cli import main
from pipeline.config import RunConfig, parse_set_overrides, resolve_config
from pipeline.manifest import load_manifest
from pipeline.registry import Registry, default_registry
from pipeline.report import judge, summary
from pipeline.stage import StageContext, UpstreamView
from stages.evaluate import Evaluate, EvaluateConfig, metric_targets

from .conftest import CHAIN, stage_dir

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


class EvaluateWithoutField(Evaluate):
    """The evaluate stage in a registry where nerf and render are not installed."""

    upstream = ("ingest", "calibrate", "sfm", "mesh", "normals")


def registry_without_field() -> Registry:
    full = default_registry()
    stages = [s for n, s in full.stages.items() if n not in ("nerf", "render", "evaluate")]
    # no presets: configs/*.yaml name the render section, which this registry lacks; the chain ran
    # with the defaults, so the keys are the same
    return Registry.of(stages + [EvaluateWithoutField()])


@pytest.fixture(scope="module")
def evaluated(tiny_capture, tiny_chain) -> Path:
    code = main(["run", str(tiny_capture), "--work", str(tiny_chain), "--only", CHAIN + ",evaluate"],
                registry=registry_without_field())
    assert code == 0, f"pipeline run failed; see {tiny_chain}/logs"
    return tiny_chain


def test_evaluate_writes_every_available_section_with_figures(evaluated):
    folder = stage_dir(evaluated, "evaluate")
    doc = json.loads((folder / "sections.json").read_text())
    assert doc["ground_truth"] is True
    sections = {s["stage"]: s for s in doc["sections"]}
    assert list(sections) == ["calibrate", "sfm", "mesh", "normals", "nerf", "render", "cost"]
    titles = {s: {f["title"] for f in sections[s]["figures"]} for s in sections}
    assert {"Reprojection per camera", "Focal error per camera"} <= titles["calibrate"]
    assert {"Reprojection per camera", "Pose error per camera"} <= titles["sfm"]
    assert titles["mesh"] == {"Mesh error heat-map"}
    assert {"Angular-error maps per view", "Error per view", "Error per material",
            "Agreement with the mesh normals"} <= titles["normals"]
    assert titles["cost"] == {"Stage timings and memory"}
    for name in ("nerf", "render"):
        assert sections[name]["status"] == "skipped" and "not installed" in sections[name]["reason"]
    for sec in doc["sections"]:
        for fig in sec["figures"]:
            assert (folder / fig["file"]).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", fig["file"]
    # With ground truth, nothing that needs it is missing.
    assert not [u for s in doc["sections"] for u in s["unavailable"] if u["needs_ground_truth"]]


def test_evaluate_numbers_agree_with_the_stages_own_metrics(evaluated):
    """The per-camera and per-material figures are computed independently from the artifacts;
    their aggregates must reproduce what sfm and normals reported."""
    numbers = json.loads((stage_dir(evaluated, "evaluate") / "evaluation.json").read_text())
    metrics = json.loads((evaluated / "report" / "metrics.json").read_text())["metrics"]
    rot = list(numbers["sfm"]["rot_err_deg"].values())
    assert len(rot) == metrics["sfm.registered"]
    assert np.median(rot) == pytest.approx(metrics["sfm.rot_err_deg_median"], rel=1e-6)
    centre = np.median(list(numbers["sfm"]["center_err_pct"].values())) / 100
    assert centre == pytest.approx(metrics["sfm.center_err_rel_median"], rel=1e-6)
    for material, mae in numbers["normals"]["mae_deg_per_material"].items():
        # the normals stage keeps float64 maps, the artifacts are float16: 0.01° apart at most
        assert mae == pytest.approx(metrics[f"normals.fused.{material}.mae_deg"], abs=0.01), material
    acc = numbers["mesh"]["accuracy_rel_percentiles"]
    assert 0 < acc["50"] < acc["90"] < acc["99"] < 0.05
    calib = numbers["calibrate"]["rms_px"]
    assert max(calib.values()) <= metrics["calibrate.reproj_rms_px"] + 1e-9


def test_report_html_has_every_section_and_the_summary(evaluated):
    html = (evaluated / "report" / "index.html").read_text()
    data = json.loads((evaluated / "report" / "metrics.json").read_text())
    assert set(data) >= {"metrics", "stages", "capture"}
    for heading in ("Summary", "Calibration", "Camera poses", "Mesh", "Normals", "Radiance field",
                    "Stage timings and memory", "What was skipped, and why", "All metrics", "Configuration"):
        assert f">{heading}</h2>" in html, heading
    figures = sum(len(s["figures"]) for s in json.loads(
        (stage_dir(evaluated, "evaluate") / "sections.json").read_text())["sections"])
    assert html.count('<img src="data:image/png;base64,') == figures
    rows = {r["metric"]: r for r in data["summary"]}
    assert rows["mesh.chamfer_rel"]["status"] in ("pass", "fail") and rows["mesh.chamfer_rel"]["target"] == 0.005
    assert rows["nerf.psnr"]["status"] == "missing" and "not installed" in rows["nerf.psnr"]["why"]
    assert rows["timings.mesh_s"]["value"] > 0
    expected = "pass" if data["metrics"]["mesh.fscore"] >= 0.9 else "fail"
    assert rows["mesh.fscore"]["status"] == expected


def test_targets_are_runtime_settings_and_rejudge_without_rerunning(evaluated, tiny_capture, capsys):
    key = stage_dir(evaluated, "evaluate").name
    code = main(["report", str(tiny_capture), "--work", str(evaluated), "--set", "evaluate.mesh_fscore_min=0.999"],
                registry=registry_without_field())
    assert code == 0
    data = json.loads((evaluated / "report" / "metrics.json").read_text())
    assert data["stages"]["evaluate"]["status"] == "cached" and data["stages"]["evaluate"]["key"].startswith(key)
    row = next(r for r in data["summary"] if r["metric"] == "mesh.fscore")
    assert row["target"] == 0.999 and row["status"] == "fail"
    html = (evaluated / "report" / "index.html").read_text()
    assert 'class="fail">fail</td>' in html and "shown for reference" not in html
    # the fast preset's way: the same targets as a reference, no red verdict
    code = main(["report", str(tiny_capture), "--work", str(evaluated), "--set", "evaluate.mesh_fscore_min=0.999",
                 "--set", "evaluate.targets_as_reference=true"], registry=registry_without_field())
    assert code == 0
    data = json.loads((evaluated / "report" / "metrics.json").read_text())
    row = next(r for r in data["summary"] if r["metric"] == "mesh.fscore")
    assert row["status"] == "fail" and row["reference"] is True  # the numbers say it; the page does not judge
    html = (evaluated / "report" / "index.html").read_text()
    assert "shown for reference" in html and 'class="fail"' not in html and ">not reached</td>" in html


def test_pass_fail_logic_on_hand_made_metrics():
    cfg = EvaluateConfig()
    metrics = {"calibrate.reproj_rms_px": 0.3,  # exactly at the target: passes (≤)
               "calibrate.focal_rel_err": 0.0021,
               "sfm.registered": 15, "sfm.images": 16,
               "sfm.rot_err_deg_median": 0.05, "sfm.center_err_rel_median": None,
               "mesh.chamfer_rel": 0.004, "mesh.fscore": 0.85,
               "normals.mae_deg": float("nan"), "normals.fused.cotton.mae_deg": 2.0,
               "nerf.psnr": 30.0, "nerf.ssim": 0.949, "nerf.relight_psnr": 28.5,
               "render.fps": 25.0}
    got = {r["metric"]: r["status"] for r in judge(metrics, metric_targets(cfg))}
    assert got == {"calibrate.reproj_rms_px": "pass", "calibrate.focal_rel_err": "fail",
                   "sfm.registered": "fail", "sfm.rot_err_deg_median": "pass",
                   "sfm.center_err_rel_median": "missing", "mesh.chamfer_rel": "pass", "mesh.fscore": "fail",
                   "normals.mae_deg": "missing", "normals.fused.cotton.mae_deg": "pass",
                   "normals.fused.denim.mae_deg": "missing", "nerf.psnr": "pass", "nerf.ssim": "fail",
                   "nerf.relight_psnr": "pass", "render.fps": "pass", "render.student_psnr_gap_db": "missing"}
    metrics["sfm.registered"] = 16
    assert next(r for r in judge(metrics, metric_targets(cfg)) if r["metric"] == "sfm.registered")["status"] == "pass"
    # overrides go through the typed config like any other setting
    sections = {"run": RunConfig, "evaluate": EvaluateConfig}
    strict = resolve_config(sections, [("--set", parse_set_overrides(["evaluate.nerf_psnr_min=31",
                                                                      "evaluate.normals_target_materials=[silk]"]))])
    rows = {r["metric"]: r for r in judge(metrics, metric_targets(strict["evaluate"]))}
    assert rows["nerf.psnr"]["status"] == "fail" and rows["nerf.psnr"]["target"] == 31
    assert "normals.fused.cotton.mae_deg" not in rows and rows["normals.fused.silk.mae_deg"]["status"] == "missing"
    # a missing value says why: the stage was skipped, or the capture has no ground truth
    stages = {"nerf": {"status": "skipped", "reason": "the manifest lists no lights"},
              "sfm": {"status": "cached", "reason": "up to date"}}
    why = {r["metric"]: r.get("why") for r in summary(metrics, stages, metric_targets(cfg), ground_truth=False)}
    assert why["nerf.lpips"] == "nerf skipped: the manifest lists no lights"
    assert why["sfm.center_err_rel_median"] == "not reported by sfm: the capture has no ground truth"
    assert why["render.latency_ms_p50"] == "stage render is not installed"


def test_without_ground_truth_only_self_consistency_figures(tiny_capture, tiny_chain, tmp_path):
    """The same artifacts, seen through a manifest without ground truth: evaluate draws the
    self-consistency figures and lists every ground-truth figure as needing it."""
    capture = tmp_path / "no_gt"
    capture.mkdir()
    doc = yaml.safe_load((tiny_capture / "capture.yaml").read_text())
    doc.pop("ground_truth")
    (capture / "capture.yaml").write_text(yaml.safe_dump(doc, sort_keys=False))
    for name in ("images", "calibration", "swatches"):
        if (tiny_capture / name).exists():
            shutil.copytree(tiny_capture / name, capture / name, copy_function=os.link)  # hard links: no copy
    cap = load_manifest(capture)
    stage = EvaluateWithoutField()
    cfg = EvaluateConfig()
    inputs = stage.inputs(cap, cfg)
    assert inputs.files == ()
    upstream = {}
    for name in stage.upstream:
        folder = stage_dir(tiny_chain, name)
        record = json.loads((folder / "_record.json").read_text())
        upstream[name] = UpstreamView(name, "cached", "", folder, record["artifacts"], record["metrics"])
    out = tmp_path / "out"
    out.mkdir()
    ctx = StageContext("evaluate", cap, cfg, RunConfig(threads=2), out, upstream, logging.getLogger("test"),
                       tmp_path / "log", frozenset(inputs.files))
    stage.run(ctx)
    doc = json.loads((out / "sections.json").read_text())
    assert doc["ground_truth"] is False
    drawn = {(s["stage"], f["title"]) for s in doc["sections"] for f in s["figures"]}
    needs = {(s["stage"], u["title"]) for s in doc["sections"] for u in s["unavailable"] if u["needs_ground_truth"]}
    assert {("calibrate", "Reprojection per camera"), ("sfm", "Reprojection per camera"),
            ("normals", "Agreement with the mesh normals")} <= drawn
    assert {("calibrate", "Focal error per camera"), ("sfm", "Pose error per camera"), ("mesh", "Mesh error heat-map"),
            ("normals", "Angular-error maps per view"), ("normals", "Error per material")} <= needs
    assert not any(f["needs_ground_truth"] for s in doc["sections"] for f in s["figures"])
    assert any(n["skipped"] == "ground-truth figures" for n in ctx.notes)
