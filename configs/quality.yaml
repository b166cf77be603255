# Preset "quality": values over each stage config's defaults (the defaults are the "default" preset).
# Sections are "run" and the stage names; `pipeline config --preset quality` lists every field.
run: {}
# mesh on small (mesh v4): Chamfer 0.22 % / F-score 0.993 in 22 s; fused normals 3.69°, cotton 1.74°,
# denim 2.99° (mesh v3: 0.28 % / 0.958, 5.41°, denim 3.05°). The finer TSDF leaves larger gaps where
# dark print goes unmatched: max_hole_rel 0.3 left them open (mesh v3: denim 4.04°).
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
