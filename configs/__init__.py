"""Named presets (fast, default, quality): YAML files of {section: {field: value}}."""
