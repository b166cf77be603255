from __future__ import annotations

import pytest

from sample_data_gen import generate


@pytest.fixture(scope="session")
def tiny_capture(tmp_path_factory):
    """One tiny capture (seed 0, 16-bit linear PNG) shared by the read-only tests."""
    return generate(tmp_path_factory.mktemp("gen") / "tiny", size="tiny", seed=0, progress=False)
