"""The normal bake (`stages.radiance.normal_bake`) with hand-computed values, and the field reading
its base shading normal from it."""

from __future__ import annotations

import numpy as np
import torch

from stages.radiance import normal_bake as nb
from stages.radiance.field import FieldSpec, GarmentField
from stages.radiance.model_io import load_model, save_model


def _t(x):
    return torch.tensor(x, dtype=torch.float32)


def test_pack_orders_cells_like_their_indices_also_below_zero():
    ijk = np.array([[-3, 5, 0], [-3, 5, 1], [-2, -7, 0], [0, 0, 0], [4, -1, -1]])
    keys = nb.pack(ijk)
    assert list(np.argsort(keys)) == [0, 1, 2, 3, 4]
    assert torch.equal(nb.pack(torch.from_numpy(ijk)), torch.from_numpy(keys))


def test_bake_means_per_cell_with_weights_and_turns_back_sides_to_the_face():
    pts = np.array([[0.1, 0.1, 0.1], [0.2, 0.3, 0.4], [0.9, 0.1, 0.1], [1.5, 0.5, 0.5]])
    n = np.array([[0, 0, 1.0], [0.6, 0, 0.8], [0, 1.0, 0], [0, 0, 1.0]])
    w = np.array([1.0, 3.0, 2.0, 0.0])  # the last sample has no weight: no cell
    side = np.array([0, 0, 1, 0])
    keys, vec = nb.bake(pts, n, w, side, cell=1.0, origin=np.zeros(3))
    assert len(keys) == 1 and keys[0] == nb.pack(np.zeros(3, np.int64))
    # (1·(0, 0, 1) + 3·(0.6, 0, 0.8) + 2·(0, −1, 0)) / 6
    np.testing.assert_allclose(vec[0], [1.8 / 6, -2.0 / 6, 3.4 / 6], atol=1e-6)


def test_lookup_at_a_cell_centre_mixes_in_the_fallback_by_the_missing_length():
    keys, vec = nb.bake(np.array([[0.5, 0.5, 0.5], [0.5, 0.5, 0.5]]), np.array([[0, 0, 1.0], [0.6, 0, 0.8]]),
                        np.ones(2), np.zeros(2), 1.0, np.zeros(3))
    out = nb.lookup(torch.from_numpy(keys), torch.from_numpy(vec), 1.0, torch.zeros(3), _t([[0.5, 0.5, 0.5]]),
                    _t([[0, 0, 1.0]]))
    m = np.array([0.3, 0.0, 0.9])
    expect = m + (1 - np.linalg.norm(m)) * np.array([0, 0, 1.0])
    np.testing.assert_allclose(out[0].numpy(), expect / np.linalg.norm(expect), atol=1e-6)


def test_lookup_blends_neighbours_turns_to_the_viewer_and_falls_back_where_empty():
    keys, vec = nb.bake(np.array([[0.5, 0.5, 0.5], [1.5, 0.5, 0.5]]), np.array([[1.0, 0, 0], [0, 1.0, 0]]),
                        np.ones(2), np.zeros(2), 1.0, np.zeros(3))
    k, v = torch.from_numpy(keys), torch.from_numpy(vec)
    fb = _t([[0, 0, 1.0]] * 3)
    pts = _t([[1.0, 0.5, 0.5], [0.75, 0.5, 0.5], [5.5, 5.5, 5.5]])
    out = nb.lookup(k, v, 1.0, torch.zeros(3), pts, fb).numpy()
    # halfway: m = (0.5, 0.5, 0), |m| = 0.707, plus 0.293·fallback
    e = np.array([0.5, 0.5, 1 - np.sqrt(0.5)])
    np.testing.assert_allclose(out[0], e / np.linalg.norm(e), atol=1e-6)
    e = np.array([0.75, 0.25, 1 - np.hypot(0.75, 0.25)])
    np.testing.assert_allclose(out[1], e / np.linalg.norm(e), atol=1e-6)
    np.testing.assert_allclose(out[2], [0, 0, 1.0], atol=1e-7)  # no cell near: the mesh normal
    # seen from the other side, the baked normal turns to the viewer's side
    back = nb.lookup(k, v, 1.0, torch.zeros(3), _t([[0.5, 0.5, 0.5]]), _t([[-1.0, 0, 0]])).numpy()
    np.testing.assert_allclose(back[0], [-1.0, 0, 0], atol=1e-6)


def test_lookup_stays_finite_and_unit_for_opposed_and_empty_bakes():
    keys, vec = nb.bake(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0), 1.0, np.zeros(3))
    fb = torch.nn.functional.normalize(torch.randn(64, 3), dim=-1)
    pts = torch.randn(64, 3) * 10
    assert torch.equal(nb.lookup(torch.from_numpy(keys), torch.from_numpy(vec), 1.0, torch.zeros(3), pts, fb), fb)
    # two opposed samples in one cell: mean 0, so the fallback
    keys, vec = nb.bake(np.array([[0.5, 0.5, 0.5]] * 2), np.array([[1.0, 0, 0], [-1.0, 0, 0]]), np.ones(2),
                        np.zeros(2), 1.0, np.zeros(3))
    out = nb.lookup(torch.from_numpy(keys), torch.from_numpy(vec), 1.0, torch.zeros(3), _t([[0.5, 0.5, 0.5]]),
                    _t([[0, 1.0, 0]]))
    np.testing.assert_allclose(out[0].numpy(), [0, 1.0, 0], atol=1e-6)
    rng = np.random.default_rng(0)
    n = rng.normal(size=(500, 3))
    keys, vec = nb.bake(rng.uniform(0, 3, (500, 3)), n / np.linalg.norm(n, axis=1, keepdims=True), rng.uniform(0, 1, 500),
                        rng.integers(0, 2, 500), 0.5, np.zeros(3))
    out = nb.lookup(torch.from_numpy(keys), torch.from_numpy(vec), 0.5, torch.zeros(3), torch.rand(256, 3) * 3,
                    fb[:1].expand(256, 3))
    assert torch.isfinite(out).all() and torch.allclose(out.norm(dim=-1), torch.ones(256), atol=1e-5)
    # seen from the other side the base normal is the negative (the student bakes the back so)
    pts, fb2 = torch.rand(256, 3) * 3, torch.nn.functional.normalize(torch.randn(256, 3), dim=-1)
    args = (torch.from_numpy(keys), torch.from_numpy(vec), 0.5, torch.zeros(3), pts)
    assert torch.allclose(nb.lookup(*args, -fb2), -nb.lookup(*args, fb2), atol=1e-6)


def test_the_field_shades_from_its_bake_and_keeps_it_through_save_and_load(tmp_path):
    spec = FieldSpec(bbox_min=[0.0, 0.0, 0.0], bbox_max=[1.0, 1.0, 1.0], shading_cell=0.25)
    pts = np.array([[0.5, 0.5, 0.5]])
    keys, vec = nb.bake(pts, np.array([[0.0, 1.0, 0.0]]), np.ones(1), np.zeros(1), 0.25, np.zeros(3))
    spec.shading_cells = len(keys)
    model = GarmentField(spec)
    mesh_n = _t([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    far = _t([[0.9, 0.9, 0.1], [0.625, 0.625, 0.625]])
    assert torch.equal(model.base_normals(far, mesh_n), mesh_n)  # nothing baked yet: the mesh normals
    model.set_normal_bake(torch.from_numpy(keys), torch.from_numpy(vec))
    at_cell = model.base_normals(far, mesh_n)
    np.testing.assert_allclose(at_cell[0].numpy(), [0, 0, 1.0], atol=1e-7)  # no cell there
    np.testing.assert_allclose(at_cell[1].numpy(), [0, 1.0, 0], atol=1e-6)  # the cell's centre
    save_model(tmp_path / "model.pt", model, {})
    loaded, _ = load_model(tmp_path / "model.pt")
    assert loaded.spec.shading_cells == 1
    assert torch.equal(loaded.base_normals(far, mesh_n), at_cell)
    rays = {"origins": _t([[0.625, 0.625, 2.0]]), "dirs": _t([[0.0, 0.0, -1.0]]), "t_hit": _t([1.375]),
            "normals": _t([[0.0, 0.0, 1.0]])}
    march = loaded.march({**rays, "near": _t([0.0]), "far": _t([3.0])}, 4, 0.01, False)
    surf = loaded.surface(rays, march)
    # the shading normal is the baked (0, 1, 0) tilted, not the mesh's (0, 0, 1) tilted
    base = loaded.base_normals(rays["origins"] + rays["t_hit"][:, None] * rays["dirs"], rays["normals"])
    np.testing.assert_allclose(base[0].numpy(), [0, 1.0, 0], atol=1e-6)
    assert torch.allclose(surf["normal"], loaded.shading_frame(base, surf)["normal"])
    assert not torch.allclose(surf["normal"], loaded.shading_frame(rays["normals"], surf)["normal"])
