# Preset "fast": values over each stage config's defaults (the defaults are the "default" preset).
# Sections are "run" and the stage names; `pipeline config --preset fast` lists every field.
run: {}
