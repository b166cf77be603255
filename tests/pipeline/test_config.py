"""Stage configs: documented fields, presets, --set type checks, unknown keys rejected."""

from __future__ import annotations

import dataclasses

import pytest

from pipeline.config import field_docs, parse_set_overrides, resolve_config
from pipeline.errors import ConfigError
from pipeline.registry import default_registry
from tests.pipeline.toy_stages import toy_registry


@pytest.mark.parametrize("registry_factory", [default_registry, toy_registry])
def test_every_config_field_has_a_docstring(registry_factory):
    for section, cls in registry_factory().section_classes().items():
        docs = field_docs(cls)
        for f in dataclasses.fields(cls):
            assert docs.get(f.name), f"{section}.{f.name} has no docstring"


def test_shipped_presets_validate_against_installed_stages():
    registry = default_registry()
    names = sorted(p.stem for p in registry.presets_dir.glob("*.yaml"))
    assert names == ["default", "fast", "quality"]
    from pipeline.config import load_config_file

    for name in names:
        path = registry.preset_path(name)
        resolve_config(registry.section_classes(), [(name, load_config_file(path, str(path)))])


def test_layers_apply_in_order_and_record_their_source():
    sections = toy_registry().section_classes()
    resolved = resolve_config(sections, [("preset fast", {"mesh": {"factor": 1}}),
                                         ("--set", parse_set_overrides(["mesh.factor=7", "run.threads=2"]))])
    assert resolved["mesh"].factor == 7 and resolved.run.threads == 2
    assert resolved.sources["mesh.factor"] == "--set"
    assert resolved["calibrate"].scale == 1.0 and "calibrate.scale" not in resolved.sources


def test_set_values_are_parsed_as_yaml_scalars():
    assert parse_set_overrides(["a.b=4000", "a.c=true", "a.d=0.5", "a.e=[1, 2]", "a.f=text"]) == {
        "a": {"b": 4000, "c": True, "d": 0.5, "e": [1, 2], "f": "text"}}


@pytest.mark.parametrize("items, fragments", [
    (["mesh.factor=abc"], ["--set", "mesh.factor", "'abc'", "expected int"]),
    (["mesh.factor=2.5"], ["mesh.factor", "2.5"]),
    (["mesh.factr=3"], ["unknown key mesh.factr", "valid keys of mesh", "factor"]),
    (["mush.factor=3"], ["unknown section 'mush'", "valid sections", "run", "mesh"]),
    (["run.log_level=loud"], ["run.log_level", "'loud'"]),
    (["calibrate.scale=.nan"], ["calibrate.scale", "finite"]),
    (["meshfactor=3"], ["expected SECTION.KEY=VALUE"]),
])
def test_bad_overrides_are_rejected_with_the_fix(items, fragments):
    with pytest.raises(ConfigError) as info:
        resolve_config(toy_registry().section_classes(), [("--set", parse_set_overrides(items))])
    for fragment in fragments:
        assert fragment in str(info.value), str(info.value)
