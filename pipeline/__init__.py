"""The runner of the garment capture-to-render pipeline: manifest, registry, cache, CLI, report."""

__version__ = "0.1.0"
