# Preset "fast": values over each stage config's defaults (the defaults are the "default" preset).
# Sections are "run" and the stage names; `pipeline config --preset fast` lists every field.
# Measured time and error of each preset: docs/stages.md and docs/benchmark.md.
run: {}
# sfm: at most 2048 SIFT features per image, half the default's 4096 (synthetic captures have
# fewer and are unchanged).
sfm:
  max_features: 2048
# mesh: a quarter-resolution depth sweep over fewer depths, a coarser volume, no refinement sweep.
mesh:
  depth_scale: 0.25
  num_depths: 24
  voxel_rel: 0.007
  hull_resolution: 96
  refine_scale: 0
# nerf: about 2 minutes of training on 2 cores: a smaller hash grid and no surface grid, half-size
# batches, fewer steps.
nerf:
  surface_grid_rel: 0
  steps: 600
  samples: 2
  batch_rays: 2048
  levels: 8
  log2_table: 15
  max_resolution: 512
# render: a short distillation and only the headline resolution (the student on every frame of
# the 10 s timeline, the full model on 10 of them).
render:
  distill_steps: 500
  resolutions: ["256x192"]
  full_frames: 10
# evaluate: the targets are set for the `small` capture with the default preset; a fast run shows
# them as a reference, not as pass or fail.
evaluate:
  targets_as_reference: true
