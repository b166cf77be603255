"""Named capture sizes. `tiny` is for CI, `small` is the reference set for accuracy figures."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SizeSpec:
    name: str
    cameras: int
    """Cameras in the rig (rings around the garment)."""
    camera_rings: int
    """Rings of cameras at different elevations."""
    test_cameras: int
    """Cameras held out of training (the first renders the dynamic-lighting sequence)."""
    width: int
    height: int
    lights: int
    """Lights on the dome; each gets a one-light-at-a-time (OLAT) shot."""
    colour_patterns: int
    """Coloured multi-light patterns; the last `test_colour_patterns` are test-only."""
    test_colour_patterns: int
    board_shots: int
    """ChArUco board poses per camera."""
    frame_poses: int
    """Poses of the board on the stage turntable (known in the stage frame), each photographed by
    every camera that sees its front: they tie the cameras to the stage frame and its metre."""
    dynamic_frames: int
    """Frames of the dynamic-lighting sequence (moving spot + colour sweep)."""
    supersample: int
    """Samples per pixel side for garment shots (anti-aliasing)."""
    board_supersample: int
    """Samples per pixel side for board shots (sub-pixel accurate corners)."""
    mesh_u: int
    """Garment mesh resolution around the body."""
    mesh_v: int
    """Garment mesh resolution from neckline to hem."""


SIZES: dict[str, SizeSpec] = {
    # tiny: 16 cameras 22.5° apart at 480x360 register reliably in SfM, PNG and RAW alike (8
    # cameras or 320x240 leave most out, 12 cameras fail now and then: too few features); one
    # sample per pixel, 6 lights and 4 board photos keep it inside the CI render budget.
    "tiny": SizeSpec("tiny", cameras=16, camera_rings=2, test_cameras=1, width=480, height=360, lights=6,
                     colour_patterns=3, test_colour_patterns=1, board_shots=4, frame_poses=4, dynamic_frames=6,
                     supersample=1, board_supersample=3, mesh_u=240, mesh_v=100),
    "small": SizeSpec("small", cameras=24, camera_rings=2, test_cameras=2, width=640, height=480, lights=16,
                      colour_patterns=4, test_colour_patterns=2, board_shots=10, frame_poses=6, dynamic_frames=24,
                      supersample=2, board_supersample=4, mesh_u=400, mesh_v=160),
    "full": SizeSpec("full", cameras=48, camera_rings=3, test_cameras=4, width=1024, height=768, lights=32,
                     colour_patterns=6, test_colour_patterns=2, board_shots=12, frame_poses=8, dynamic_frames=48,
                     supersample=2, board_supersample=4, mesh_u=720, mesh_v=300),
}
