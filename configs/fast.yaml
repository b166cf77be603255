# Preset "fast": values over each stage config's defaults (the defaults are the "default" preset).
# Sections are "run" and the stage names; `pipeline config --preset fast` lists every field.
run: {}
# mesh on small (mesh v5): Chamfer 0.25 % / F-score 0.995 in 12.8 s (default: 0.21 % / 0.997 in 22.0 s);
# fused normals 3.94°, denim 3.20° (default 3.42°, 2.69°).
mesh:
  depth_scale: 0.25
  num_depths: 24
  voxel_rel: 0.007
  hull_resolution: 96
  refine_scale: 0  # the full-resolution refinement sweep costs about 60 s on small
# nerf: a 2 min training budget on 2 cores: a smaller hash grid, half-size batches, fewer steps.
# On small (nerf v6, mesh v5): 600 steps at 2 samples per ray → 28.70 dB (sRGB), SSIM 0.851 in 43 s
# of training (default: 29.46 dB, 0.903 in 325 s). nerf v5 on mesh v4: 28.69 dB, 0.843 in 48 s.
nerf:
  steps: 600
  samples: 2
  batch_rays: 2048
  levels: 8
  log2_table: 15
  max_resolution: 512
# render: a short distillation and only the headline resolution (student every frame of the
# 10 s timeline, the full model on 10 of them).
render:
  distill_steps: 500
  resolutions: ["256x192"]
  full_frames: 10
