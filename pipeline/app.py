"""What every command shares: the app state (registry, --debug) and the runner for a capture
with its resolved config. The command modules (`cli`, `render_cli`, `bench`) build on it; `cli`
only wires the commands together."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from .config import load_config_file, parse_set_overrides, resolve_config
from .errors import UsageError
from .manifest import load_manifest
from .registry import Registry, default_registry
from .runner import Console, Runner, default_work_dir, read_json

RUN_OPTIONS_FILE = "run_options.json"


@dataclass
class AppState:
    registry: Registry | None = None
    debug: bool = False

    def get_registry(self) -> Registry:
        if self.registry is None:
            self.registry = default_registry()
        return self.registry



def load_runner(state: AppState, capture_dir: Path, work_dir: Path | None, preset: str | None,
          config_file: Path | None, overrides: tuple[str, ...], explicit: bool = False,
          console: Console | None = None) -> tuple[Runner, dict]:
    """The runner for a capture with its resolved config, and the config options used.

    Without any config option and unless `explicit`, the options of the last run are reused, so
    that `status` and `report` describe what `run` produced."""
    registry = state.get_registry()
    capture = load_manifest(capture_dir)
    work = work_dir or default_work_dir(capture_dir)
    options = {"preset": preset, "config": str(config_file.resolve()) if config_file else None,
               "set": list(overrides)}
    saved_path = work / RUN_OPTIONS_FILE
    if not explicit and preset is None and config_file is None and not overrides:
        saved = read_json(saved_path)
        if isinstance(saved, dict):  # status/report follow the settings of the last run
            options = {"preset": saved.get("preset"), "config": saved.get("config"), "set": saved.get("set", [])}
    layers = []
    if options["preset"] or registry.presets_dir is not None:
        name = options["preset"] or "default"
        path = registry.preset_path(name)
        layers.append((f"preset {name} ({path})", load_config_file(path, str(path))))
    if options["config"]:
        path = Path(options["config"])
        if not path.is_file():
            raise UsageError(f"--config {path}: file not found")
        layers.append((f"config file {path}", load_config_file(path, str(path))))
    if options["set"]:
        layers.append(("--set", parse_set_overrides(options["set"])))
    config = resolve_config(registry.section_classes(), layers)
    return Runner(capture, config, registry, work, console), options
