# Preset "fast": values over each stage config's defaults (the defaults are the "default" preset).
# Sections are "run" and the stage names; `pipeline config --preset fast` lists every field.
run: {}
# mesh on small (mesh v4): Chamfer 0.25 % / F-score 0.994 in 14.6 s (default: 0.23 % / 0.992 in 21.5 s);
# fused normals 3.95°, denim 3.20° (default 3.53°, 2.70°).
mesh:
  depth_scale: 0.25
  num_depths: 24
  voxel_rel: 0.007
  hull_resolution: 96
# nerf: a 2 min training budget on 2 cores: a smaller hash grid, half-size batches, fewer steps.
# On small (nerf v5, mesh v4): 600 steps at 2 samples per ray → 28.69 dB (sRGB), SSIM 0.843 in 48 s
# of training (default: 28.88 dB, 0.887 in 291 s). Before nerf v5 and mesh v4: 26.4 dB in 27 s.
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
