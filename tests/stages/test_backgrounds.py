"""A lit background: no garment masks are invented, and the geometry runs without them."""

from __future__ import annotations

import json

import numpy as np

from pipeline.cli import main
from pipeline.registry import default_registry
from tests.stages.conftest import stage_dir


def _run_lit(capture, work, capfd) -> str:
    """The geometry chain with ingest told the background is lit (no refinement sweep); stderr."""
    code = main(["run", str(capture), "--work", str(work), "--only", "calibrate,ingest,sfm,mesh",
                 "--set", "ingest.background=lit", "--set", "mesh.refine_scale=0"], registry=default_registry())
    assert code == 0
    return capfd.readouterr().err


def test_without_masks_sfm_uses_the_full_frame_and_mesh_the_sparse_box(tiny_capture, tmp_path, capfd):
    """tiny with ingest told the background is lit. Measured (with the refinement sweep, not run
    here): Chamfer 0.77 % and F-score 0.74 against 0.25 % and 0.98 with its estimated masks."""
    work = tmp_path / "work"
    err = _run_lit(tiny_capture, work, capfd)
    assert "a lit background (set: ingest.background = lit)" in err
    assert "depths searched inside the sparse points' box" in err
    assert "skipped hull fill: without garment masks" in err
    index = json.loads((stage_dir(work, "ingest") / "index.json").read_text())
    assert all(e["mask_source"].startswith("full frame") for e in index["cameras"].values())
    sfm = json.loads((stage_dir(work, "sfm") / "_record.json").read_text())["metrics"]
    assert sfm["sfm.registered"] >= 12
    mesh = json.loads((stage_dir(work, "mesh") / "_record.json").read_text())["metrics"]
    assert mesh["mesh.faces"] > 1000 and mesh["mesh.chamfer_rel"] < 0.02


def test_the_manifests_region_bounds_the_search_without_masks(tiny_capture, tmp_path, capfd):
    """The same, with `region` in the manifest: the ground-truth mesh's box grown by 5 cm."""
    import open3d as o3d

    from tests.stages.conftest import posed_capture

    mesh = o3d.io.read_triangle_mesh(str(tiny_capture / "ground_truth" / "mesh.ply"))
    lo, hi = np.asarray(mesh.get_min_bound()) - 0.05, np.asarray(mesh.get_max_bound()) + 0.05

    def edit(manifest, _):
        manifest["region"] = {"lo": lo.tolist(), "hi": hi.tolist()}

    capture = posed_capture(tiny_capture, tmp_path / "cap", pose_ids=[], edit=edit)
    work = tmp_path / "work"
    err = _run_lit(capture, work, capfd)
    assert "depths searched inside the manifest's region" in err
    info = json.loads((stage_dir(work, "mesh") / "mesh.json").read_text())
    np.testing.assert_allclose(info["hull"]["lo"], lo, atol=1e-9)
    mesh_metrics = json.loads((stage_dir(work, "mesh") / "_record.json").read_text())["metrics"]
    assert mesh_metrics["mesh.faces"] > 1000 and mesh_metrics["mesh.chamfer_rel"] < 0.02
