"""Synthetic light-stage garment captures with complete ground truth.

    from sample_data_gen import generate
    generate("capture_dir", size="tiny", seed=0)          # what `pipeline sample` runs

Lower-level pieces for tests and benchmarks: `build_scene` (all random choices for a seed),
`render_view` (clean linear per-light responses and ground truth for one camera).
"""

from .capture import SampleError, build_scene, exposure_for, generate, render_view
from .sizes import SIZES

__all__ = ["SIZES", "SampleError", "build_scene", "exposure_for", "generate", "render_view"]
