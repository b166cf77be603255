"""Saving and loading a trained garment field (`model.pt`), and re-dressing a region."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from .field import FieldSpec, GarmentField

MODEL_FORMAT = 1


def save_model(path: Path, model: GarmentField, extra: dict) -> None:
    torch.save({"format": MODEL_FORMAT, "spec": json.dumps(model.spec.to_json()), "state": model.state_dict(),
                "extra": json.dumps(extra)}, path)


def load_model(path, device: str = "cpu") -> tuple[GarmentField, dict]:
    """Rebuild a trained field from `model.pt` (the stage's `checkpoint` artifact).

    Returns (model in eval mode, extra) where extra holds what rendering needs besides the
    weights: `half_width` (sampling shell), `samples`, `mesh_guided`, `uniform_samples`,
    `shadow_offset`, `bbox_margin`, `normal_smoothing`, `edge_supersample`, `pixel_supersample`
    (both absent from older checkpoints: 0 and 1) and the material ids in code order. Render
    a camera with `render_view(model, cam, MeshCaster.from_ply(mesh, extra["normal_smoothing"]),
    LightTable.from_capture(capture, ids),
    weights, settings, ...)`. Only tensors and plain data are read (weights_only=True)."""
    blob = torch.load(path, weights_only=True, map_location=device)
    if blob.get("format") != MODEL_FORMAT:
        raise ValueError(f"{path}: unknown model format {blob.get('format')!r}")
    spec = FieldSpec(**json.loads(blob["spec"]))
    model = GarmentField(spec)
    state = dict(blob["state"])
    for k, v in model.state_dict().items():  # a checkpoint from before the normal bake: none
        if k.startswith("shade_") and k not in state:
            state[k] = v
    model.load_state_dict(state)
    model.to(device).eval()
    return model, json.loads(blob["extra"])


def swap_material(model: GarmentField, region: int | str, material: int | str) -> torch.Tensor:
    """Codes (K, D) in which region `region`'s code is replaced by material `material`'s (ids or
    indices): pass it as `code_override` to `render_view` to re-dress a region."""
    names = model.spec.material_names
    r = names.index(region) if isinstance(region, str) else region
    m = names.index(material) if isinstance(material, str) else material
    codes = model.codes.detach().clone()
    codes[r] = model.codes.detach()[m]
    return codes
