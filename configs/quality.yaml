# Preset "quality": values over each stage config's defaults (the defaults are the "default" preset).
# Sections are "run" and the stage names; `pipeline config --preset quality` lists every field.
# Measured time and error of each preset: docs/stages.md and docs/benchmark.md.
run: {}
# mesh: a finer depth sweep over more depths and a finer volume; larger holes are closed (the
# finer volume leaves gaps where dark print goes unmatched).
mesh:
  depth_scale: 0.35
  num_depths: 64
  voxel_rel: 0.003
  max_hole_rel: 0.4
# nerf: a larger hash grid, larger batches, more samples and steps.
nerf:
  steps: 6000
  batch_rays: 8192
  levels: 16
  log2_table: 18
  max_resolution: 2048
  samples: 6
# render: a finer student texture, longer distillation, and a 1280x960 benchmark too.
render:
  texels_per_edge: 4
  distill_steps: 4000
  resolutions: ["256x192", "640x480", "1280x960"]
