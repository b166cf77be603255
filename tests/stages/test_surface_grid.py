"""The collision-free surface feature grid (`stages.radiance.surface_grid`) with hand-computed
values, and the field reading its features through save and load."""

from __future__ import annotations

import numpy as np
import torch

from stages.radiance.field import FieldSpec, GarmentField
from stages.radiance.model_io import load_model, save_model
from stages.radiance.normal_bake import pack
from stages.radiance.surface_grid import SurfaceGrid, occupied_cells
from stages.radiance.train import TrainSettings, make_optimizer


def _t(x):
    return torch.tensor(x, dtype=torch.float32)


def _grid(rows):
    keys = occupied_cells(np.array([[0.05, 0.05, 0.05], [0.15, 0.05, 0.05], [0.06, 0.04, 0.05]]), 0.1, np.zeros(3))
    g = SurfaceGrid(len(keys), 2, 0.1)
    g.set_keys(torch.from_numpy(keys))
    with torch.no_grad():
        g.table[:] = _t(rows)
    return g


def test_occupied_cells_are_the_sorted_unique_cells_of_the_points():
    pts = np.array([[0.15, 0.05, 0.05], [0.05, 0.05, 0.05], [0.06, 0.04, 0.05], [np.nan, 0, 0], [-0.05, 0, 0]])
    keys = occupied_cells(pts, 0.1, np.zeros(3))
    assert list(keys) == list(pack(np.array([[-1, 0, 0], [0, 0, 0], [1, 0, 0]])))
    assert len(occupied_cells(np.full((2, 3), np.inf), 0.1, np.zeros(3))) == 0


def test_lookup_reads_a_cell_at_its_centre_blends_between_and_renormalises_at_the_edge():
    g = _grid([[1.0, 0.0], [3.0, 1.0]])
    out = g(_t([[0.05, 0.05, 0.05], [0.15, 0.05, 0.05], [0.10, 0.05, 0.05], [0.075, 0.07, 0.02],
                [0.5, 0.5, 0.5]]), torch.zeros(3)).detach().numpy()
    np.testing.assert_allclose(out[0], [1.0, 0.0], atol=1e-6)  # the first cell's centre
    np.testing.assert_allclose(out[1], [3.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(out[2], [2.0, 0.5], atol=1e-6)  # halfway between the two centres
    # (0.075, 0.07, 0.02): x a quarter of the way from the first centre to the second; the cells
    # above and below in y and z are not in the grid, so only these two count: 0.75·row0 + 0.25·row1
    np.testing.assert_allclose(out[3], [1.5, 0.25], atol=1e-6)
    np.testing.assert_allclose(out[4], [0.0, 0.0], atol=0)  # no cell near: zeros


def test_gradients_reach_only_the_rows_a_point_reads():
    g = _grid([[1.0, 0.0], [3.0, 1.0]])
    g(_t([[0.075, 0.05, 0.05], [0.9, 0.9, 0.9]]), torch.zeros(3)).sum().backward()
    np.testing.assert_allclose(g.table.grad.numpy(), [[0.75, 0.75], [0.25, 0.25]], atol=1e-6)
    empty = SurfaceGrid(0, 3, 0.1)
    out = empty(torch.rand(5, 3), torch.zeros(3))
    assert out.shape == (5, 3) and torch.equal(out, torch.zeros(5, 3))


def test_the_field_reads_the_grid_learns_it_at_the_tables_rate_and_keeps_it_through_save_and_load(tmp_path):
    keys = occupied_cells(np.array([[0.3, 0.3, 0.3]]), 0.25, np.zeros(3))
    spec = FieldSpec(bbox_min=[0.0, 0.0, 0.0], bbox_max=[1.0, 1.0, 1.0], surface_cell=0.25,
                     surface_cells=len(keys), surface_features=4)
    model = GarmentField(spec)
    model.set_surface_cells(torch.from_numpy(keys))
    groups = make_optimizer(model, TrainSettings()).param_groups
    assert any(p is model.surface_grid.table for p in groups[1]["params"])  # the hash tables' group
    x = _t([[0.3, 0.3, 0.3], [0.9, 0.9, 0.9]])
    before = model.density(x)
    with torch.no_grad():
        model.surface_grid.table.fill_(0.5)
    after = model.density(x)
    assert not torch.equal(after[1][0], before[1][0])  # inside the grid: its features count
    assert torch.equal(after[1][1], before[1][1])  # outside it: the hash grid alone
    save_model(tmp_path / "model.pt", model, {})
    loaded, _ = load_model(tmp_path / "model.pt")
    assert loaded.spec.surface_cells == 1
    assert torch.equal(loaded.density(x)[1], after[1])
