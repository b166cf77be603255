"""Stage nerf on the tiny capture after the real chain (ingest → calibrate → sfm → mesh →
normals): training, evaluation metrics, the checkpoint loader, material swapping, determinism,
resumable training and the frame rule."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest
import torch
import yaml

from pipeline.config import RunConfig
from pipeline.errors import StageInputError
from pipeline.manifest import load_manifest
from pipeline.stage import StageContext, UpstreamView
from stages.nerf import Nerf, NerfConfig
from stages.radiance.model_io import load_model, swap_material
from tests.stages.conftest import CHAIN, run_stages, stage_dir

# Small and short: 8-level hash grid, 1024-ray batches, 60 steps (~70 s training on 2 cores under
# load 12; much less on an idle machine).
FAST = ["nerf.steps=60", "nerf.batch_rays=1024", "nerf.levels=8", "nerf.log2_table=14", "nerf.max_resolution=512",
        "nerf.checkpoint_every=40", "nerf.render_previews=2", "nerf.curve_points=1"]


@pytest.fixture(scope="module")
def tiny_nerf(tiny_capture, tiny_chain):
    args = [a for item in FAST for a in ("--set", item)]
    metrics = run_stages(tiny_capture, tiny_chain, CHAIN + ",nerf", *args)
    return tiny_chain, stage_dir(tiny_chain, "nerf"), metrics


def test_tiny_nerf_trains_and_reports_every_metric(tiny_nerf, tiny_capture):
    work, folder, m = tiny_nerf
    for key in ("nerf.psnr", "nerf.ssim", "nerf.relight_psnr", "nerf.flicker", "nerf.train_seconds"):
        assert m[key] is not None and np.isfinite(m[key]), key
    assert "nerf.lpips" in m  # None unless an offline-weights LPIPS is installed (skipped with the reason)
    assert any(k.startswith("nerf.psnr.") for k in m)  # per material
    # Measured with these settings on tiny after the real chain (seed 0, 60 steps): PSNR 18.4 dB,
    # relight 18.5 dB, SSIM 0.43 on sRGB-encoded images (linear: 22.6 and 23.2 dB); sequins 14.1 dB,
    # the other fabrics 19.7-21.5 dB. The bounds keep about 2 dB of margin.
    assert m["nerf.psnr"] > 16.0
    assert m["nerf.relight_psnr"] > 16.0
    assert m["nerf.ssim"] > 0.3
    assert m["nerf.psnr_linear"] > m["nerf.psnr"]  # linear light flatters the dark garment
    log = json.loads((folder / "train_log.json").read_text())
    assert log["history"][-1]["step"] == 60
    # the time-to-quality curve (one probe, after the last step: each probe costs an evaluation;
    # the spacing is tested in the determinism test), its seconds without the probe's
    curve = log["curve"]
    assert [c["step"] for c in curve] == [60]
    assert 0 < curve[0]["seconds"] <= m["nerf.train_seconds"]
    # rendered as the final evaluation renders: tiny has one test camera, so the last probe is the figure
    assert curve[-1]["test_psnr"] == pytest.approx(m["nerf.psnr"], abs=0.01)
    assert all(np.isfinite(h["recon"]) for h in log["history"])  # (batch PSNR itself is too noisy to compare)
    usage = log["material_usage"]  # how the learned assignment splits the garment over the codes
    assert list(usage) == [mat.id for mat in load_manifest(tiny_capture).manifest.materials]
    assert sum(usage.values()) == pytest.approx(1.0) and min(usage.values()) >= 0.0
    # the region labels from the swatches name the true material (the 60 steps are too few for
    # the assignment to follow them: test_material_regions_and_a_swap_that_stays_in_its_region)
    assert m["nerf.region_label_accuracy"] > 0.95
    assert list((folder / "renders").glob("*.png"))
    assert not (work / "resume").exists() or not any((work / "resume").iterdir())  # cleaned after success
    record = json.loads((folder / "_record.json").read_text())
    skipped = {n["skipped"] for n in record["notes"]}
    assert "normal agreement" not in skipped  # the normals stage's maps are used
    assert "normal bake" not in skipped  # and baked onto the surface as the base shading normal
    assert "surface grid" not in skipped  # the collision-free surface features, kept in the checkpoint
    assert load_model(folder / "model.pt")[0].spec.surface_cells > 1000


def _quarter_cam08(work, capture_dir, extra, pattern):
    """cam08 at a quarter of its resolution, and render_view's other arguments for `pattern`."""
    from stages.radiance.data import LightTable, pattern_lights, pattern_matrix
    from stages.radiance.train import TrainSettings
    from stages.raycast import MeshCaster

    capture = load_manifest(capture_dir)
    c = json.loads((stage_dir(work, "sfm") / "cameras.json").read_text())["cameras"]["cam08"]
    cam = dict(c, width=120, height=90, fx=c["fx"] / 4, fy=c["fy"] / 4, cx=c["cx"] / 4, cy=c["cy"] / 4)
    ids = pattern_lights(capture, [pattern])
    caster = MeshCaster.from_ply(stage_dir(work, "mesh") / "mesh.ply", extra["normal_smoothing"])
    return cam, (caster, LightTable.from_capture(capture, ids), pattern_matrix(capture, [pattern], ids),
                 TrainSettings(samples=extra["samples"]), extra["half_width"], extra["shadow_offset"],
                 extra["bbox_margin"])


def test_checkpoint_loads_renders_and_swaps_materials(tiny_nerf, tiny_capture):
    from stages.radiance.train import render_view
    from stages.raycast import view_rays

    work, folder, _ = tiny_nerf
    model, extra = load_model(folder / "model.pt")
    assert model.spec.material_names == [m["id"] for m in yaml.safe_load((tiny_capture / "capture.yaml").read_text())["materials"]]
    cam, args = _quarter_cam08(work, tiny_capture, extra, "dyn_t000")
    caster = args[0]
    # the normal bake came with the checkpoint: the base shading normal is the normals stage's
    # where the training views saw the surface, a unit vector, not the mesh normal
    assert model.spec.shading_cells > 1000 and model.shade_keys.numel() == model.spec.shading_cells
    hits = view_rays(cam, caster)
    pts = torch.from_numpy(hits["origins"] + hits["t"][:, None] * hits["dirs"]).float()
    mesh_n = torch.from_numpy(hits["normal"]).float()
    base = model.base_normals(pts, mesh_n)
    assert torch.allclose(base.norm(dim=-1), torch.ones(len(base)), atol=1e-5)
    assert float((1 - (base * mesh_n).sum(-1)).mean()) > 1e-4
    image = render_view(model, cam, *args)
    assert image.shape == (1, 90, 120, 3) and np.isfinite(image).all() and image.max() > 0
    # Anti-aliased silhouette: off it the pixels are unchanged; on it a pixel whose centre ray
    # hits is the same ray's colour scaled by its coverage, and some pixels the centre ray
    # missed now show part of the garment.
    edged = render_view(model, cam, *args, edge_supersample=4)
    rays = view_rays(cam, caster, 4)
    full = np.zeros(90 * 120, np.float32)
    full[rays["pix"]] = rays["coverage"]
    full = full.reshape(90, 120)
    centre_hit = np.zeros(90 * 120, bool)
    centre_hit[view_rays(cam, caster, 0)["pix"]] = True
    centre_hit = centre_hit.reshape(90, 120)
    inside = full == 1
    assert np.allclose(edged[0][inside & centre_hit], image[0][inside & centre_hit], atol=1e-5)
    part = (full > 0) & (full < 1) & centre_hit
    assert part.sum() > 20
    assert np.allclose(edged[0][part], image[0][part] * full[part][:, None], atol=1e-5)
    assert ((full > 0) & ~centre_hit).sum() > 0 and np.isfinite(edged).all()
    # Pixel supersampling: the mean of the rays through a 2 × 2 grid of sub-pixel centres, the
    # same rays as those of the pixel centres of cameras whose principal point moved ∓¼ px.
    pinhole = dict(cam, distortion=[0.0] * 5)
    sub = render_view(model, pinhole, *args, pixel_supersample=2)
    shifted = [render_view(model, dict(pinhole, cx=pinhole["cx"] - dx, cy=pinhole["cy"] - dy), *args)
               for dx in (-0.25, 0.25) for dy in (-0.25, 0.25)]
    assert np.isfinite(sub).all() and np.allclose(sub, np.mean(shifted, axis=0), atol=1e-5)
    assert not np.allclose(sub, render_view(model, pinhole, *args), atol=1e-3)
    assert np.isfinite(render_view(model, cam, *args, edge_supersample=4, pixel_supersample=2)).all()
    codes = swap_material(model, 0, 1)
    assert torch.equal(codes[0], model.codes[1].detach())
    swapped = render_view(model, cam, *args, code_override=codes)
    assert np.isfinite(swapped).all()


def test_material_regions_and_a_swap_that_stays_in_its_region(tiny_chain, tiny_capture, tmp_path):
    """300 steps: the learned assignment follows the region labels, and swapping one region's code
    re-dresses that region: the pixels it changes are that material's in the ground truth. (In
    its own work dir, the shared chain's stage folders hard-linked in: they are served cached.)"""
    import os
    import shutil

    import cv2
    from stages.radiance.train import render_view

    work = tmp_path / "work"
    for stage in CHAIN.split(","):
        shutil.copytree(tiny_chain / "stages" / stage, work / "stages" / stage, copy_function=os.link)
    sets = [a for item in FAST + ["nerf.steps=300", "nerf.checkpoint_every=300"] for a in ("--set", item)]
    m = run_stages(tiny_capture, work, CHAIN + ",nerf", *sets)
    # measured on tiny seed 0: labels 0.978, the field's strongest code 0.984 (0.35 after 60 steps)
    assert m["nerf.region_label_accuracy"] > 0.95 and m["nerf.region_accuracy"] > 0.9
    folder = stage_dir(work, "nerf")
    usage = json.loads((folder / "train_log.json").read_text())["material_usage"]
    assert max(usage.values()) < 0.6  # not one code for the whole garment
    model, extra = load_model(folder / "model.pt")
    cam, args = _quarter_cam08(work, tiny_capture, extra, "all_on")
    image = render_view(model, cam, *args)[0]
    scene = json.loads((tiny_capture / "ground_truth" / "scene.json").read_text())
    true_id = {v["name"]: int(k) for k, v in scene["materials"].items()}
    material = cv2.imread(str(tiny_capture / "ground_truth" / "views" / "cam08" / "material.png"),
                          cv2.IMREAD_UNCHANGED)[2::4, 2::4]
    names = model.spec.material_names
    # measured (300 steps): denim 0.94 inside, 0.96 of it changed; silk 0.87 inside, 0.45 of it
    # changed (0.94 / 0.91 and 0.90 / 0.56 with the mesh normals as the shading base)
    for region, other, cover in (("denim", "silk", 0.8), ("silk", "denim", 0.35)):
        swapped = render_view(model, cam, *args, code_override=swap_material(model, region, other))[0]
        changed = np.abs(swapped - image).max(-1) > 0.005  # linear; the image's maximum is about 0.37
        truth = material == true_id[region]
        inside, covered = np.mean(truth[changed]), np.mean(changed[truth])
        print(f"swap {region} → {other}: {changed.sum()} px changed, {inside:.2f} inside the region, "
              f"{covered:.2f} of the region")
        assert region in names and changed.sum() > 50 and inside > 0.8 and covered > cover


def _train_data(tiny_nerf, tiny_capture, cams=("cam00", "cam03")):
    from pipeline.manifest import load_manifest
    from stages.radiance.data import LightTable, pattern_lights, pattern_matrix
    from stages.radiance.train import build_training_set
    from stages.raycast import MeshCaster

    work, _, _ = tiny_nerf
    capture = load_manifest(tiny_capture)
    ingest = stage_dir(work, "ingest")
    index = json.loads((ingest / "index.json").read_text())
    posed = json.loads((stage_dir(work, "sfm") / "cameras.json").read_text())["cameras"]
    doc = {"cameras": {k: v for k, v in posed.items() if k in cams}}
    caster = MeshCaster.from_ply(stage_dir(work, "mesh") / "mesh.ply")
    patterns = ["olat_L00", "all_on"] if "olat_L00" in capture.patterns else list(capture.patterns)[:2]
    lights = LightTable.from_capture(capture, pattern_lights(capture, patterns))
    data = build_training_set(doc, index, ingest, caster, list(cams), patterns, lights, 0.003, 0.03,
                              weights=pattern_matrix(capture, patterns, lights.ids))
    return data, caster


def _model(caster, seed=0):
    from stages.radiance.field import FieldSpec, GarmentField

    torch.manual_seed(seed)
    spec = FieldSpec(bbox_min=caster.bbox_min.tolist(), bbox_max=caster.bbox_max.tolist(), n_materials=2, levels=4,
                     log2_table=12, max_resolution=64, hidden=16, density_bias=5.0)
    return GarmentField(spec)


def test_training_is_deterministic_and_resumes_after_an_interruption(tiny_nerf, tiny_capture, tmp_path):
    from stages.radiance.train import TrainSettings, train

    data, caster = _train_data(tiny_nerf, tiny_capture)
    s = TrainSettings(steps=12, batch_rays=256, checkpoint_every=4)
    a, b = _model(caster), _model(caster)
    train(a, data, s, 0.006)
    probed = train(b, data, s, 0.006, probe=lambda m: (m.eval(), {"exposure": float(m.log_exposure.detach())})[1], probe_every=5)
    assert [c["step"] for c in probed["curve"]] == [5, 10, 12]  # probing changes nothing in training
    for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(x, y), name
    c = _model(caster)
    resume = tmp_path / "resume"
    with pytest.raises(KeyboardInterrupt):
        train(c, data, s, 0.006, resume=resume, stop_after=6, meta={"k": 1})
    assert (resume / "train_state.pt").is_file()
    c = _model(caster, seed=123)  # a fresh process would start from other weights: the checkpoint wins
    out = train(c, data, s, 0.006, resume=resume, meta={"k": 1})
    assert out["resumed_from"] == 6
    for (name, x), (_, y) in zip(a.state_dict().items(), c.state_dict().items()):
        assert torch.equal(x, y), name


def test_normalised_frame_is_refused_with_a_reason(tiny_nerf, tiny_capture, tmp_path):
    work, _, _ = tiny_nerf
    sfm = tmp_path / "sfm"
    sfm.mkdir()
    doc = json.loads((stage_dir(work, "sfm") / "cameras.json").read_text())
    doc["frame"]["kind"] = "normalised"
    (sfm / "cameras.json").write_text(json.dumps(doc))
    upstream = {"sfm": UpstreamView("sfm", "cached", "", sfm, {"cameras": "cameras.json"}, {})}
    for name in ("ingest", "mesh", "normals"):
        folder = stage_dir(work, name)
        upstream[name] = UpstreamView(name, "cached", "", folder,
                                      json.loads((folder / "_record.json").read_text())["artifacts"], {})
    (tmp_path / "out").mkdir()
    ctx = StageContext(name="nerf", capture=load_manifest(tiny_capture), config=NerfConfig(steps=1),
                       run_config=RunConfig(threads=1), out_dir=tmp_path / "out", upstream=upstream,
                       log=logging.getLogger("test_nerf"), log_path=tmp_path / "log", declared_inputs=frozenset())
    with pytest.raises(StageInputError, match="stage frame.*lights cannot be placed"):
        Nerf().run(ctx)
