# Preset "quality": values over each stage config's defaults (the defaults are the "default" preset).
# Sections are "run" and the stage names; `pipeline config --preset quality` lists every field.
run: {}
# mesh on small: Chamfer 0.28 % / F-score 0.958 in 25 s; fused normals 5.41°, denim 3.05°. The finer
# TSDF leaves larger gaps where dark print goes unmatched: max_hole_rel 0.3 left them open (denim 4.04°).
mesh:
  depth_scale: 0.35
  num_depths: 64
  voxel_rel: 0.003
  max_hole_rel: 0.4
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
