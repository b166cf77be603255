"""Real photometric stereo: the DiLiGenT `cat` subset of the corpus (tests/data/real/diligent_cat),
imported with `pipeline init` as a one-camera capture and scored by the normals and evaluate stages
against its ground-truth normals."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml

from pipeline.cli import main
from pipeline.registry import default_registry
from tests.stages.conftest import stage_dir

DATA = Path(__file__).resolve().parents[1] / "data" / "real" / "diligent_cat"


@pytest.fixture(scope="module")
def cat(tmp_path_factory):
    capture = tmp_path_factory.mktemp("diligent") / "cat"
    code = main(["init", str(DATA / "images"), "--out", str(capture), "--lights", str(DATA / "light_directions.txt"),
                 "--light-intensities", str(DATA / "light_intensities.txt"), "--light-axes", "opengl",
                 "--mask", str(DATA / "mask.png"), "--ground-truth", str(DATA / "ground_truth")],
                registry=default_registry())
    assert code == 0
    work = capture.parent / "work"
    assert main(["run", str(capture), "--work", str(work)], registry=default_registry()) == 0
    return capture, work


def test_robust_photometric_stereo_beats_least_squares_on_the_real_cat(cat):
    """Least squares on this subset is 8.24° by the corpus's own check (tools/check_diligent.py, an
    independent numpy script); the published figure on the full object is 8.41°. Robust: 6.26°
    (published robust methods 6.1-7.2° on the full object). With the specular and sheen lobes
    fitted where the Lambertian fit is unsure (16 % of the pixels): 6.08°."""
    _, work = cat
    metrics = json.loads((stage_dir(work, "normals") / "_record.json").read_text())["metrics"]
    assert metrics["normals.coverage"] == 1.0 and metrics["normals.ps_pixels.fraction"] > 0.99
    assert metrics["normals.ls.mae_deg"] == pytest.approx(8.24, abs=0.15)
    assert metrics["normals.robust.mae_deg"] < metrics["normals.ls.mae_deg"] - 1.5
    assert metrics["normals.robust.mae_deg"] < 6.6
    assert 0.05 < metrics["normals.lobes.fraction"] < 0.5
    assert metrics["normals.fused.mae_deg"] == metrics["normals.lobes.mae_deg"] < metrics["normals.robust.mae_deg"] - 0.1


def test_the_report_puts_the_published_figures_beside_ours(cat):
    capture, work = cat
    published = yaml.safe_load((DATA / "ground_truth" / "reference.yaml").read_text())["published"]
    sections = json.loads((stage_dir(work, "evaluate") / "sections.json").read_text())["sections"]
    normals = next(s for s in sections if s["stage"] == "normals")
    assert len(normals["figures"]) == 3  # error map, per view, per material (one: "all")
    (table,) = [t for t in normals["tables"] if t["title"].startswith("Mean angular error against published")]
    rows = dict(table["rows"])
    assert rows["published: least squares"] == published["least_squares_mae_deg"]
    assert rows["ours: robust"] < rows["ours: least squares"]
    stages = json.loads((work / "last_run.json").read_text())["stages"]
    assert stages["mesh"]["reason"] == "one camera (cam0): a mesh needs two or more views"
