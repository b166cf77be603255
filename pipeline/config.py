"""Typed stage configs, presets and overrides.

Every stage has a frozen dataclass config with a docstring under each field (read from the
source, as nerfstudio/tyro do). A field declares whether it affects the stage's output; only
those enter the cache key, so changing threads or verbosity re-runs nothing.

Values come in layers, later winning: dataclass defaults, the preset (`configs/NAME.yaml`), a
`--config FILE`, then `--set SECTION.FIELD=VALUE`. Every layer is checked against the configs
(unknown sections or keys are rejected with the valid ones listed) and types are validated by
pydantic, with the layer that supplied a bad value named in the error.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import math
import textwrap
import typing
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import TypeAdapter, ValidationError

from .errors import ConfigError, ManifestError

AFFECTS_OUTPUT = "affects_output"
RUN_SECTION = "run"


def option(default: Any = dataclasses.MISSING, *, default_factory: Any = dataclasses.MISSING,
           affects_output: bool = True):
    """A config field; `affects_output=False` keeps it out of the cache key."""
    return field(default=default, default_factory=default_factory, metadata={AFFECTS_OUTPUT: affects_output})


def runtime_option(default: Any = dataclasses.MISSING, *, default_factory: Any = dataclasses.MISSING):
    """A field that changes how a stage runs (threads, logging), never what it produces."""
    return option(default, default_factory=default_factory, affects_output=False)


@dataclass(frozen=True)
class RunConfig:
    """Settings of the runner itself; none of them changes any stage's output."""

    threads: int = runtime_option(0)
    """Threads; 0: all cores"""
    progress: bool = runtime_option(True)
    """Progress bars (terminal)"""
    log_level: Literal["debug", "info", "warning"] = runtime_option("info")
    """Stage log level"""


@dataclass(frozen=True)
class NoConfig:
    """For stages without settings."""


@lru_cache(maxsize=None)
def field_docs(cls: type) -> dict[str, str]:
    """Attribute docstrings (the string literal right under each field) of a dataclass."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError, SyntaxError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for stmt, nxt in zip(body, body[1:]):
            if (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)
                    and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                    and isinstance(nxt.value.value, str)):
                docs[stmt.target.id] = " ".join(nxt.value.value.split())
    return docs


def affects_output(f: dataclasses.Field) -> bool:
    return f.metadata.get(AFFECTS_OUTPUT, True)


def _jsonable(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _jsonable(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, Path):
        return str(value)
    return value


def config_to_dict(config: Any, *, output_only: bool = False) -> dict[str, Any]:
    """A config as plain JSON data; with `output_only`, just the fields in the cache key."""
    return {f.name: _jsonable(getattr(config, f.name)) for f in dataclasses.fields(config)
            if not output_only or affects_output(f)}


def _type_name(annotation: Any) -> str:
    return annotation if isinstance(annotation, str) else getattr(annotation, "__name__", str(annotation))


def _number(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _compact_type(annotation: Any) -> str:
    """`Annotated[float, Field(ge=0.0, lt=90.0)]` → `float in [0, 90)`; `Literal['a', 'b']` → `one of a|b`."""
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Annotated:
        base = _compact_type(args[0])
        bounds = {}
        for extra in args[1:]:
            for item in getattr(extra, "metadata", [extra]):
                for name in ("ge", "gt", "le", "lt"):
                    if getattr(item, name, None) is not None:
                        bounds[name] = getattr(item, name)
        low = ("[", bounds["ge"]) if "ge" in bounds else ("(", bounds["gt"]) if "gt" in bounds else None
        high = ("]", bounds["le"]) if "le" in bounds else (")", bounds["lt"]) if "lt" in bounds else None
        if low and high:
            return f"{base} in {low[0]}{_number(low[1])}, {_number(high[1])}{high[0]}"
        if low:
            return f"{base} {'≥' if low[0] == '[' else '>'} {_number(low[1])}"
        if high:
            return f"{base} {'≤' if high[0] == ']' else '<'} {_number(high[1])}"
        return base
    if origin is Literal:
        return "one of " + "|".join(str(a) for a in args)
    if origin in (tuple, list) and args:
        return f"list of {_compact_type(args[0])}"
    return _type_name(annotation)


def _compact_types(cls: type) -> dict[str, str]:
    try:
        hints = typing.get_type_hints(cls, include_extras=True)
    except Exception:  # an annotation that does not resolve: show it as written
        hints = {}
    return {f.name: _compact_type(hints[f.name]) if f.name in hints else _type_name(f.type)
            for f in dataclasses.fields(cls)}


@dataclass(frozen=True)
class ResolvedConfig:
    """One validated config instance per section (`run` and each stage)."""

    sections: dict[str, Any]
    sources: dict[str, str]
    """'section.field' → the layer that set it (preset, config file, --set); absent = default."""

    @property
    def run(self) -> RunConfig:
        return self.sections[RUN_SECTION]

    def __getitem__(self, section: str) -> Any:
        return self.sections[section]

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {name: config_to_dict(cfg) for name, cfg in self.sections.items()}


def describe_fields(cls: type) -> list[tuple[str, str, Any, bool, str]]:
    """(name, type, default, affects output, doc) for every field of a config class; the type is
    compact (`float ≥ 0`, `int in [1, 4]`, `one of auto|dark|lit`)."""
    docs = field_docs(cls)
    types = _compact_types(cls)
    rows = []
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:
            default = f.default_factory()
        else:
            default = None
        rows.append((f.name, types[f.name], _jsonable(default), affects_output(f), docs.get(f.name, "")))
    return rows


def resolve_config(section_classes: dict[str, type], layers: list[tuple[str, dict]]) -> ResolvedConfig:
    """Merge `layers` ((label, {section: {field: value}})) over the dataclass defaults and validate."""
    values: dict[str, dict[str, Any]] = {name: {} for name in section_classes}
    sources: dict[str, str] = {}
    for label, data in layers:
        if data is None:
            continue
        if not isinstance(data, dict):
            raise ConfigError(f"{label}: must be a mapping of sections ({', '.join(section_classes)}) "
                              f"to settings, got {type(data).__name__}")
        for section, settings in data.items():
            if section not in section_classes:
                raise ConfigError(f"{label}: unknown section {section!r}; "
                                  f"valid sections: {', '.join(section_classes)}")
            if settings is None:
                continue
            if not isinstance(settings, dict):
                raise ConfigError(f"{label}: section {section!r} must be a mapping of field: value, "
                                  f"got {type(settings).__name__}")
            valid = [f.name for f in dataclasses.fields(section_classes[section])]
            for key, value in settings.items():
                if key not in valid:
                    raise ConfigError(f"{label}: unknown key {section}.{key}; valid keys of {section}: "
                                      f"{', '.join(valid) if valid else '(none: this stage has no settings)'}")
                values[section][key] = value
                sources[f"{section}.{key}"] = label
    sections = {}
    for section, cls in section_classes.items():
        try:
            instance = TypeAdapter(cls).validate_python(values[section])
        except ValidationError as exc:
            err = exc.errors(include_url=False)[0]
            key = ".".join(str(p) for p in err["loc"]) or "?"
            label = sources.get(f"{section}.{err['loc'][0]}" if err["loc"] else "", "defaults")
            ftype = {f.name: _type_name(f.type) for f in dataclasses.fields(cls)}.get(str(err["loc"][0]), "")
            raise ConfigError(f"{label}: {section}.{key} = {err.get('input')!r}: {err['msg']}"
                              + (f" (expected {ftype})" if ftype else "")) from None
        _reject_non_finite(instance, section, sources)
        sections[section] = instance
    return ResolvedConfig(sections=sections, sources=sources)


def _reject_non_finite(instance: Any, section: str, sources: dict[str, str]) -> None:
    for f in dataclasses.fields(instance):
        value = getattr(instance, f.name)
        if isinstance(value, float) and not math.isfinite(value):
            label = sources.get(f"{section}.{f.name}", "defaults")
            raise ConfigError(f"{label}: {section}.{f.name} = {value}: must be a finite number")


def parse_set_overrides(items: list[str]) -> dict[str, dict[str, Any]]:
    """`["sfm.max_features=4000", ...]` → `{"sfm": {"max_features": 4000}}`; values are YAML scalars."""
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        section, dot, name = key.strip().partition(".")
        if not sep or not dot or not section or not name:
            raise ConfigError(f"--set {item!r}: expected SECTION.KEY=VALUE, e.g. --set run.threads=2")
        try:
            value = yaml.safe_load(raw) if raw.strip() else ""
        except yaml.YAMLError:
            value = raw
        out.setdefault(section, {})[name] = value
    return out


def load_config_file(path: Path, label: str) -> dict:
    from .manifest import load_yaml  # one YAML loader (duplicate keys rejected) for every file we read

    try:
        data = load_yaml(path, label)
    except ManifestError as exc:
        raise ConfigError(str(exc)) from None
    return data or {}
