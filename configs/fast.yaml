# Preset "fast": values over each stage config's defaults (the defaults are the "default" preset).
# Sections are "run" and the stage names; `pipeline config --preset fast` lists every field.
run: {}
# mesh on small: Chamfer 0.33 % / F-score 0.956 in 11 s (default: 0.29 % / 0.955 in 16 s); fused
# normals 5.67°, denim 3.20° (default 5.41°, 2.70°).
mesh:
  depth_scale: 0.25
  num_depths: 24
  voxel_rel: 0.007
  hull_resolution: 96
# nerf: a 2 min training budget on 2 cores: a smaller hash grid, half-size batches, fewer steps.
# On small: 600 steps at 2 samples per ray → 26.4 dB (sRGB) in 27 s of training (4 samples: 26.3 dB);
# 300 steps → 25.5 dB.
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
