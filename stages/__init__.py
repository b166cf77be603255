"""Pipeline stages, one module each. A stage never imports another stage; the runner finds
them through the `pipeline.stages` entry points in pyproject.toml."""
