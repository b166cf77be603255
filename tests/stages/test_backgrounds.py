"""A lit background: no garment masks are invented, and the geometry runs without them."""

from __future__ import annotations

import json

from pipeline.cli import main
from pipeline.registry import default_registry
from tests.stages.conftest import stage_dir


def test_without_masks_sfm_uses_the_full_frame_and_mesh_the_sparse_box(tiny_capture, tmp_path, capfd):
    """tiny with ingest told the background is lit. Measured (with the refinement sweep, not run
    here): Chamfer 0.77 % and F-score 0.74 against 0.25 % and 0.98 with its estimated masks."""
    work = tmp_path / "work"
    code = main(["run", str(tiny_capture), "--work", str(work), "--only", "calibrate,ingest,sfm,mesh",
                 "--set", "ingest.background=lit", "--set", "mesh.refine_scale=0"], registry=default_registry())
    assert code == 0
    err = capfd.readouterr().err
    assert "a lit background (set: ingest.background = lit)" in err
    assert "depths searched inside the sparse points' box" in err
    assert "skipped hull fill: without garment masks" in err
    index = json.loads((stage_dir(work, "ingest") / "index.json").read_text())
    assert all(e["mask_source"].startswith("full frame") for e in index["cameras"].values())
    sfm = json.loads((stage_dir(work, "sfm") / "_record.json").read_text())["metrics"]
    assert sfm["sfm.registered"] >= 12
    mesh = json.loads((stage_dir(work, "mesh") / "_record.json").read_text())["metrics"]
    assert mesh["mesh.faces"] > 1000 and mesh["mesh.chamfer_rel"] < 0.02
