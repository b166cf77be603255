# Preset "fast": values over each stage config's defaults (the defaults are the "default" preset).
# Sections are "run" and the stage names; `pipeline config --preset fast` lists every field.
run: {}
# mesh on small: Chamfer 0.35 % / F-score 0.956 in 13 s (default: 0.31 % / 0.957 in 19 s).
mesh:
  depth_scale: 0.25
  num_depths: 24
  voxel_rel: 0.007
  hull_resolution: 96
# nerf: about a 2 min training budget on 2 cores: a smaller hash grid, half-size batches, fewer steps.
nerf:
  steps: 300
  batch_rays: 2048
  levels: 8
  log2_table: 15
  max_resolution: 512
