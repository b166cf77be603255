"""`pipeline export` and `pipeline view`: the UV atlas and the texel baking (hand-made inputs),
the glTF file (Khronos validator, read back with pygltflib), OBJ, the read-only server, and the
viewer page in headless Chromium (no console errors, a light control changes only where that
light falls, the page's image against the Python render of the same textures)."""

from __future__ import annotations

import http.client
import json
import os
import shutil
import socket
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from pipeline.cli import main
from pipeline.errors import UsageError
from pipeline.manifest import load_manifest
from pipeline.registry import default_registry
from pipeline.serve import SiteServer
from stages.imaging import linear_to_srgb, srgb_to_linear
from stages.render import export as ex
from tests.stages.conftest import CHAIN, run_stages, stage_dir
from tests.stages.test_nerf_stage import FAST

JS_TOOLS = Path(__file__).resolve().parents[1] / "js"


def _sets(items):
    return [a for item in items for a in ("--set", item)]


# -- the atlas and the maps, on hand-made inputs ----------------------------------------------------


def test_texture_sizes():
    assert ex.texture_size("1k") == 1024 and ex.texture_size("2K") == 2048 and ex.texture_size("4k") == 4096
    assert ex.texture_size("256") == 256
    for bad in ("300", "3k", "32", "16384", "big"):
        with pytest.raises(ValueError):
            ex.texture_size(bad)


def test_vertex_tangents_follow_u_and_carry_the_handedness():
    pos = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    n = np.tile([0.0, 0.0, 1.0], (4, 1))
    t = ex.vertex_tangents(pos, n, pos[:, :2].copy(), faces)  # u = x, v = y
    assert np.allclose(t[:, :3], [1, 0, 0]) and np.all(t[:, 3] == 1.0)  # cross(n, t) = +y = +v
    mirrored = np.stack([1.0 - pos[:, 0], pos[:, 1]], axis=1)  # u = 1 − x
    t = ex.vertex_tangents(pos, n, mirrored, faces)
    assert np.allclose(t[:, :3], [-1, 0, 0]) and np.all(t[:, 3] == -1.0)  # cross(n, t) = −y, but v = +y


def test_rasterize_finds_each_texel_centre_on_its_triangle():
    size = 64
    uvm = ex.UVMesh(positions=np.array([[0, 0, 0], [2, 0, 0], [0, 2, 0]], float), normals=np.tile([0, 0, 1.0], (3, 1)),
                    uvs=np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), faces=np.array([[0, 1, 2]]),
                    source=np.arange(3), tangents=np.tile([1.0, 0, 0, 1], (3, 1)))
    tex = ex.rasterize(uvm, size)
    centres = np.stack([(tex.cols + 0.5) / size, (tex.rows + 0.5) / size], axis=1)
    assert np.all(centres.sum(axis=1) <= 1.0 + 1e-9)
    grid = (np.arange(size) + 0.5) / size
    inner = int(np.sum(grid[:, None] + grid[None, :] < 1.0))  # 2016; the 64 centres on the diagonal may go either way
    assert inner <= len(tex.rows) <= inner + size
    assert np.allclose(tex.bary.sum(axis=1), 1.0)
    frames = ex.texel_frames(uvm, tex)
    assert np.allclose(frames["point"][:, :2], 2.0 * centres, atol=1e-5)  # world = 2 · uv on this triangle
    assert np.allclose(frames["normal"], [0, 0, 1]) and np.allclose(frames["tangent"], [1, 0, 0])


def test_pbr_maps_by_hand():
    N = np.array([[0.0, 0.0, 1.0]] * 3)
    T = np.array([[1.0, 0.0, 0.0]] * 3)
    frames = {"normal": N, "tangent": T, "bitangent": np.cross(N, T)}
    tilted = np.array([1.0, 0.0, 2.0]) / np.sqrt(5.0)
    params = {"albedo": np.array([[0.5, 0.25, 0.1]] * 3), "f0": np.array([[0.04, 0.04, 0.04], [0.5, 0.4, 0.3], [0.04] * 3]),
              "alpha_t": np.array([0.5, 0.1, 0.3]), "alpha_b": np.array([0.1, 0.5, 0.3]),
              "sheen": np.array([[0.2, 0.2, 0.2], [1.4, 0.1, 0.0], [0.0] * 3]),
              "normal": np.array([[0, 0, 1.0], tilted, [0, 0, 1.0]]), "tangent": T.copy()}
    params["tangent"][1] = np.array([2.0, 0.0, -1.0]) / np.sqrt(5.0)  # orthogonal to the tilted normal
    m = ex.pbr_maps(params, frames)
    assert np.allclose(m["roughness"], np.sqrt([0.1, 0.1, 0.3]))
    assert np.allclose(m["anisotropy"][0], [1.0, 0.0, np.sqrt(0.4 / 0.9)])  # larger α along t = +u
    assert np.allclose(m["anisotropy"][1, :2], [0.0, 1.0]) and np.isclose(m["anisotropy"][1, 2], np.sqrt(0.4 / 0.9))
    assert np.isclose(m["anisotropy"][2, 2], 0.0)  # isotropic
    assert np.allclose(m["normal"][0], [0, 0, 1]) and np.allclose(m["normal"][1], tilted)
    assert np.allclose(m["specular_color"][0], 0.04 / (0.04 * ex.SPECULAR_FACTOR))
    assert np.allclose(m["specular_color"][1] * 0.04 * ex.SPECULAR_FACTOR, [0.5, 0.4, 0.3])
    assert np.allclose(m["sheen_color"][1], [1.0, 0.1, 0.0])  # glTF's sheen colour stops at 1
    assert np.allclose(srgb_to_linear(linear_to_srgb(np.linspace(0, 1, 11))), np.linspace(0, 1, 11), atol=1e-6)


def test_fill_gutter_spreads_the_charts_outwards():
    img = np.zeros((8, 8, 3), np.float32)
    mask = np.zeros((8, 8), bool)
    img[3, 3], mask[3, 3] = (0.2, 0.4, 0.6), True
    img[3, 4], mask[3, 4] = (0.4, 0.4, 0.6), True
    out = ex.fill_gutter(img, mask, passes=1)
    assert np.allclose(out[3, 3], (0.2, 0.4, 0.6)) and np.allclose(out[3, 4], (0.4, 0.4, 0.6))  # charts untouched
    assert np.allclose(out[2, 3], (0.3, 0.4, 0.6)) and np.allclose(out[3, 2], (0.2, 0.4, 0.6))
    assert np.allclose(out[0, 0], (0.3, 0.4, 0.6))  # beyond the rings: the charts' mean


# -- the read-only server ------------------------------------------------------------------------------


def _get(server, path, method="GET"):
    conn = http.client.HTTPConnection(server.host, server.port, timeout=10)
    conn.putrequest(method, path, skip_host=False, skip_accept_encoding=True)  # the raw path, unnormalised
    conn.endheaders()
    r = conn.getresponse()
    body = r.read()
    conn.close()
    return r.status, r.getheader("Content-Type"), body


def test_server_serves_its_own_files_only(tmp_path):
    site = tmp_path / "site"
    (site / "sub").mkdir(parents=True)
    (site / "index.html").write_text("<p>index</p>")
    (site / "a.js").write_text("export {};")
    (site / "sub" / "b.txt").write_text("b")
    (tmp_path / "secret.txt").write_text("secret")
    (tmp_path / "outside").mkdir()
    (tmp_path / "outside" / "x.txt").write_text("x")
    os.symlink(tmp_path / "secret.txt", site / "link.txt")
    os.symlink(tmp_path / "outside", site / "dirlink")
    with SiteServer(site, port=0) as server:
        assert server.host == "127.0.0.1"
        status, ctype, body = _get(server, "/")
        assert status == 200 and body == b"<p>index</p>" and ctype.startswith("text/html")
        status, ctype, _ = _get(server, "/a.js")
        assert status == 200 and ctype.startswith("text/javascript")
        assert _get(server, "/sub/b.txt")[0] == 200
        assert _get(server, "/a.js", "HEAD")[0] == 200
        for path in ("/sub/", "/sub", "/../secret.txt", "/sub/../../secret.txt", "/%2e%2e/secret.txt",
                     "/%2E%2E%2Fsecret.txt", "/%252e%252e/secret.txt", "/sub/..%2f..%2fsecret.txt", "/..%5csecret.txt",
                     "/..\\secret.txt", f"/{tmp_path}/secret.txt", f"//{tmp_path}/secret.txt",
                     "/%2f" + str(tmp_path)[1:] + "/secret.txt", "/C:/secret.txt", "/a.js%00", "/link.txt",
                     "/dirlink/x.txt", "/missing.js", "/.", "/%2e"):
            status, _, body = _get(server, path)
            assert status == 404 and b"secret" not in body, path
        for method in ("POST", "PUT", "DELETE"):
            assert _get(server, "/a.js", method)[0] == 405


def test_a_port_in_use_is_one_line(tmp_path, tiny_capture, capfd):
    with socket.socket() as held:
        held.bind(("127.0.0.1", 0))
        held.listen(1)
        port = held.getsockname()[1]
        with pytest.raises(UsageError, match=f"port {port}"):
            SiteServer(tmp_path, port=port)
        code = main(["view", str(tiny_capture), "--work", str(tmp_path / "work"), "--port", str(port), "--no-open"],
                    registry=default_registry())
    err = capfd.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and f"port {port}" in err[0] and "--port" in err[0], err


def test_export_without_a_trained_field_names_the_stage(tiny_capture, tmp_path, capfd):
    code = main(["export", str(tiny_capture), "--work", str(tmp_path / "work"), "--out", str(tmp_path / "g.glb")],
                registry=default_registry())
    err = capfd.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1, err
    assert "nerf" in err[0] and "pipeline run" in err[0], err
    assert not (tmp_path / "g.glb").exists()


# -- exports of the trained tiny field --------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_field(tiny_capture, tiny_chain):
    run_stages(tiny_capture, tiny_chain, CHAIN + ",nerf", *_sets(FAST))
    return tiny_chain


@pytest.fixture(scope="module")
def tiny_glb(tiny_capture, tiny_field, tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "tiny.glb"
    code = main(["export", str(tiny_capture), "--work", str(tiny_field), "--texture-size", "256", "--variants",
                 "--out", str(out), *_sets(FAST)], registry=default_registry())
    assert code == 0
    return out


def _validate(path: Path) -> dict:
    if shutil.which("node") is None or not (JS_TOOLS / "node_modules" / "gltf-validator").is_dir():
        pytest.fail(f"the glTF validator is not installed: run `npm ci --prefix {JS_TOOLS}` (needs Node.js)")
    out = subprocess.run(["node", str(JS_TOOLS / "validate_gltf.mjs"), str(path)], capture_output=True, text=True,
                         timeout=300, check=True)
    return json.loads(out.stdout)


def test_glb_passes_the_khronos_validator(tiny_glb):
    report = _validate(tiny_glb)
    issues = report["issues"]
    assert issues["numErrors"] == 0, [m for m in issues["messages"] if m["severity"] == 0][:10]
    assert issues["numWarnings"] == 0, [m for m in issues["messages"] if m["severity"] == 1][:10]
    used = set(report["info"]["extensionsUsed"])
    assert {"KHR_materials_specular", "KHR_materials_sheen", "KHR_materials_anisotropy", "KHR_lights_punctual",
            "KHR_materials_variants"} <= used


def test_glb_reads_back_with_everything_in_it(tiny_glb, tiny_capture, tiny_field):
    import open3d as o3d
    import pygltflib

    capture = load_manifest(tiny_capture)
    gltf = pygltflib.GLTF2().load(str(tiny_glb))
    mesh = o3d.io.read_triangle_mesh(str(stage_dir(tiny_field, "mesh") / "mesh.ply"))
    cams = json.loads((stage_dir(tiny_field, "sfm") / "cameras.json").read_text())["cameras"]
    asset = ex.read_glb(tiny_glb)
    assert len(asset.mesh.faces) == len(mesh.triangles)
    # every exported vertex is a mesh vertex (split along the UV seams), every mesh vertex is exported
    verts = np.asarray(mesh.vertices)
    from scipy.spatial import cKDTree

    d, idx = cKDTree(verts).query(asset.mesh.positions)
    assert d.max() < 1e-5 and len(np.unique(idx)) == len(verts)
    assert np.allclose(np.linalg.norm(asset.mesh.normals, axis=1), 1.0, atol=1e-4)
    assert np.allclose(np.linalg.norm(asset.mesh.tangents[:, :3], axis=1), 1.0, atol=1e-4)
    assert set(np.unique(asset.mesh.tangents[:, 3])) <= {-1.0, 1.0}
    assert asset.mesh.uvs.min() >= 0.0 and asset.mesh.uvs.max() <= 1.0
    materials = [m.id for m in capture.manifest.materials]
    assert [n for n, _ in asset.variants] == materials  # one look per material code
    assert {n for n, _ in asset.regions} <= set(materials)
    assert sum(len(f) for _, f in asset.regions) == len(mesh.triangles)
    for look in [asset.textures] + [v for _, v in asset.variants]:
        assert set(look) == set(ex.TEXTURE_KINDS)
        for data in look.values():
            assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR).shape == (256, 256, 3)
    assert [l["id"] for l in asset.lights] == list(capture.lights)
    for light in asset.lights:
        src = capture.lights[light["id"]]
        if src.position is not None:
            assert np.allclose(light["position"], src.position)
    assert len(gltf.cameras) == sum(1 for c in cams.values() if c.get("registered", True))
    summary = json.loads(Path(str(tiny_glb) + ".export.json").read_text())
    assert summary["bytes"] == tiny_glb.stat().st_size and summary["texture_size"] == 256


def test_export_obj(tiny_capture, tiny_field, tmp_path):
    import open3d as o3d

    out = tmp_path / "obj" / "garment.obj"
    code = main(["export", str(tiny_capture), "--work", str(tiny_field), "--format", "obj", "--texture-size", "64",
                 "--out", str(out), *_sets(FAST)], registry=default_registry())
    assert code == 0
    mtl = (out.parent / "garment.mtl").read_text()
    for line in mtl.splitlines():
        if line.startswith(("map_", "norm")):
            assert (out.parent / line.split()[1]).is_file(), line
    mesh = o3d.io.read_triangle_mesh(str(out))
    ply = o3d.io.read_triangle_mesh(str(stage_dir(tiny_field, "mesh") / "mesh.ply"))
    assert len(mesh.triangles) == len(ply.triangles) and mesh.has_triangle_uvs()


# -- the viewer in Chromium --------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_site(tiny_capture, tiny_field, tmp_path_factory):
    site = tmp_path_factory.mktemp("viewer") / "site"
    code = main(["view", str(tiny_capture), "--work", str(tiny_field), "--static", str(site), "--texture-size", "256",
                 *_sets(FAST)], registry=default_registry())
    assert code == 0 and (site / "index.html").is_file() and (site / "garment.glb").is_file()
    return site


@pytest.fixture(scope="module")
def page(tiny_site):
    from stages.render.browser import BrowserPage

    with BrowserPage(tiny_site, 320, 240) as p:
        yield p


def _lit(img, level=2.0 / 255.0):
    return img.max(axis=2) > level


def test_the_page_loads_offline_and_draws_the_garment(page, tiny_site):
    assert page.errors == []
    img = page.screenshot()
    assert img.shape == (240, 320, 3)
    assert (img.max(axis=2) > 10).mean() > 0.05 and img.std() > 5  # not blank
    html = (tiny_site / "index.html").read_text() + (tiny_site / "viewer.js").read_text()
    assert "http://" not in html and "https://" not in html  # nothing from a CDN


def test_a_light_control_changes_the_image_only_where_that_light_falls(page, tiny_capture):
    capture = load_manifest(tiny_capture)
    point = [lid for lid, light in capture.lights.items() if light.position is not None]
    a, b = point[0], point[3]
    cam = capture.manifest.split.test_cameras[0]
    page.call("([cam]) => window.viewer.setCamera(cam)", [cam])
    page.call("([a, b]) => window.viewer.setPattern({[a]: [1, 1, 1], [b]: [1, 1, 1]})", [a, b])
    both = page.screenshot().astype(np.float32) / 255.0
    page.call("([a]) => window.viewer.setPattern({[a]: [1, 1, 1]})", [a])
    only_a = page.screenshot().astype(np.float32) / 255.0
    page.call("([a, b]) => window.viewer.setPattern({[a]: [1, 1, 1], [b]: [1, 1, 1]})", [a, b])
    # the page's own control: light a's intensity slider, moved from 1 to 2
    page.call("""([a]) => { const s = document.querySelector(`input[type=range][data-light="${a}"]`);
                            s.value = "2"; s.dispatchEvent(new Event("input", {bubbles: true})); }""", [a])
    brighter = page.screenshot().astype(np.float32) / 255.0
    changed = np.abs(brighter - both).max(axis=2) > 3.0 / 255.0
    where_a = cv2.dilate(_lit(only_a).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert changed.sum() > 0.3 * _lit(only_a).sum() > 0
    assert (changed & ~where_a).sum() <= 0.002 * changed.size, (changed & ~where_a).sum()
    assert np.all(brighter[changed] >= both[changed] - 1.0 / 255.0)  # only brighter


def test_the_page_matches_the_python_render_of_its_textures(page, tiny_site, tiny_capture, tiny_field):
    from stages.radiance.data import pattern_matrix
    from stages.radiance.metrics import psnr, to_display

    capture = load_manifest(tiny_capture)
    cams = json.loads((stage_dir(tiny_field, "sfm") / "cameras.json").read_text())["cameras"]
    cam_id = capture.manifest.split.test_cameras[0]
    cam = cams[cam_id]
    asset = ex.read_glb(tiny_site / "garment.glb")
    ids = [l["id"] for l in asset.lights]
    pattern = capture.manifest.split.test_patterns[0]
    W = pattern_matrix(capture, [pattern], ids)[0]
    ref = ex.render_asset(asset, cam, W, 0.002 * 2.0)
    weights = {lid: W[k].tolist() for k, lid in enumerate(ids) if W[k].max() > 0}
    img = page.render(cam_id, weights, cam["width"], cam["height"])
    mask = ref.max(axis=2) > 0
    mask = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0  # the silhouette's pixels differ by AA
    score = psnr(to_display(img), to_display(ref), mask)
    # three.js's BRDF approximations and shadow maps against ray-traced shadows: measured 30.9 dB
    # at 1k textures on the fast preset's field (docs/rendering.md)
    assert score > 26.0, score
    page.resize(320, 240)


def test_material_swap_and_the_spot(page, tiny_site):
    config = page.call("window.viewer.config")
    page.call("window.viewer.setCamera('orbit'); window.viewer.setPattern({})")
    dark = page.screenshot()
    assert dark.max() <= 1  # every light off: black
    first = page.call("window.viewer.lightIds()[0]")
    page.call("([a]) => window.viewer.setPattern({[a]: [1, 1, 1]})", [first])
    before = page.screenshot().astype(np.float32)
    asset = ex.read_glb(tiny_site / "garment.glb")
    region = max(asset.regions, key=lambda r: len(r[1]))[0]  # the largest region
    assert region in [r["name"] for r in config["regions"]]
    changed = {}
    for variant in config["variants"]:  # the region re-dressed in each material code
        page.call("([r, v]) => window.viewer.setVariant(r, v)", [region, variant["name"]])
        swapped = page.screenshot().astype(np.float32)
        changed[variant["name"]] = int((np.abs(swapped - before).max(axis=2) > 2.0).sum())
    lit = int((before.max(axis=2) > 10).sum())
    # The short test training leaves some codes close to the trained mixture; the look whose
    # baked textures differ most must show (measured: 4 % of the lit pixels at 60 steps).
    base = cv2.imdecode(np.frombuffer(asset.textures["base_color"], np.uint8), cv2.IMREAD_COLOR).astype(np.float32)
    far = max(asset.variants, key=lambda v: np.abs(cv2.imdecode(np.frombuffer(v[1]["base_color"], np.uint8),
                                                                cv2.IMREAD_COLOR).astype(np.float32) - base).mean())[0]
    assert changed[far] > 0.02 * lit, (changed, lit, far)
    page.call("([r]) => window.viewer.setVariant(r, null)", [region])
    assert np.abs(page.screenshot().astype(np.float32) - before).max() <= 1.0  # back as captured
    # the spot, dragged with the mouse: it moves, and stays on its sphere around the garment
    # from the first capture camera, which the spot starts in front of (earlier tests left the
    # view at a test camera, from which the spot lights the far side)
    page.call("window.viewer.setCamera(window.viewer.cameraIds()[0]); window.viewer.setCamera('orbit'); "
              "window.viewer.setPattern({}); window.viewer.setSpot({on: true})")
    lit = page.screenshot()
    assert (lit.max(axis=2) > 2).mean() > 0.01  # the short test training's field is dark: any light counts
    p0 = np.array(page.call("window.viewer.spot()"))
    x, y = page.call("([p]) => window.viewer.project(p)", [p0.tolist()])
    if 0 <= x < 320 and 0 <= y < 240:
        page.page.mouse.move(x, y)
        page.page.mouse.down()
        page.page.mouse.move(x - 40, y + 20, steps=4)
        page.page.mouse.up()
        p1 = np.array(page.call("window.viewer.spot()"))
        c = np.array(config["centre"])
        assert np.linalg.norm(p1 - p0) > 1e-3
        assert np.isclose(np.linalg.norm(p1 - c), np.linalg.norm(p0 - c), rtol=1e-3)
    page.call("window.viewer.setSpot({on: false})")
    assert page.frame_rate(1.0) > 0
    assert page.errors == []


def test_the_page_opens_in_firefox(tiny_site, tmp_path):
    """Firefox ESR (the system's, driven over WebDriver BiDi by puppeteer-core) under Xvfb with
    Mesa's software GL: the page loads with no console errors and draws the garment."""
    missing = [n for n in ("node", "firefox-esr", "xvfb-run") if shutil.which(n) is None]
    if missing or not (JS_TOOLS / "node_modules" / "puppeteer-core").is_dir():
        pytest.fail(f"missing {', '.join(missing) or 'puppeteer-core'}: apt-get install firefox-esr xvfb xauth "
                    f"libgl1-mesa-dri and `npm ci --prefix {JS_TOOLS}`")
    shot = tmp_path / "firefox.png"
    with SiteServer(tiny_site, port=0) as server:
        out = subprocess.run(["xvfb-run", "-a", "-s", "-screen 0 1024x768x24", "node", str(JS_TOOLS / "firefox_page.mjs"),
                              server.url, str(shot)], capture_output=True, text=True, timeout=240)
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout)
    assert result["ok"] == "ok" and result["errors"] == [], result
    assert result["version"].startswith("firefox")
    img = cv2.imread(str(shot), cv2.IMREAD_COLOR)
    w = result["stats"]["width"]
    garment = img[:, : int(w * 0.6)]  # left of the control panel
    assert (garment.max(axis=2) > 10).mean() > 0.05 and garment.std() > 5
