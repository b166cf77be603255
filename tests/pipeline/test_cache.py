"""Cache keys, staleness explanations, file hashing and the registry's DAG."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import pytest

from pipeline.cache import explain_change, key_of, make_key_material
from pipeline.config import option, runtime_option, config_to_dict
from pipeline.fsutil import FileHashCache, sha256_file
from pipeline.registry import Registry, RegistryError
from pipeline.stage import Stage, StageResult


def material(**changes):
    base = dict(stage="mesh", version="1", config={"voxel": 0.01}, upstream={"sfm": "abc"},
                manifest_part={"cameras": [1, 2]}, files={"images/a.png": "h1", "images/b.png": "h2"})
    base.update(changes)
    return make_key_material(**base)


def test_key_is_deterministic_and_order_independent():
    a = material(files={"images/a.png": "h1", "images/b.png": "h2"})
    b = material(files={"images/b.png": "h2", "images/a.png": "h1"})
    assert key_of(a) == key_of(b) and len(key_of(a)) == 64


@pytest.mark.parametrize("changes", [dict(version="2"), dict(config={"voxel": 0.02}), dict(upstream={"sfm": "abd"}),
                                     dict(manifest_part={"cameras": [1]}), dict(files={"images/a.png": "h9"})])
def test_every_ingredient_changes_the_key(changes):
    assert key_of(material(**changes)) != key_of(material())


def test_explain_change_names_what_changed():
    old = material()
    assert explain_change(None, old) == ["never run"]
    new = material(version="2", config={"voxel": 0.02}, upstream={"sfm": "zzz"},
                   files={"images/a.png": "h9", "images/c.png": "h3"})
    reasons = explain_change(old, new)
    assert reasons == ["code version 1 → 2", "config mesh.voxel: 0.01 → 0.02", "upstream sfm changed",
                       "capture file changed: images/a.png", "capture file added: images/c.png",
                       "capture file removed: images/b.png"]
    many = material(files={f"images/{i}.png": "x" for i in range(10)})
    assert any("(10 in all)" in r for r in explain_change(old, many))
    assert explain_change(old, material(manifest_part={"cameras": [1], "lights": []}),
                          {"cameras": [1, 2]}, {"cameras": [1], "lights": []}) == [
        "manifest changed (cameras, lights)"]


def test_runtime_fields_stay_out_of_the_key():
    @dataclass(frozen=True)
    class Cfg:
        voxel: float = option(0.01)
        """Voxel size."""
        threads: int = runtime_option(4)
        """Threads."""

    assert config_to_dict(Cfg(), output_only=True) == {"voxel": 0.01}
    assert config_to_dict(Cfg()) == {"voxel": 0.01, "threads": 4}


def test_file_hash_cache_rehashes_only_changed_files(tmp_path):
    path = tmp_path / "img.png"
    path.write_bytes(b"one")
    cache = FileHashCache(tmp_path / "hashes.json")
    first = cache.digest(path)
    assert first == sha256_file(path)
    cache.save()
    reloaded = FileHashCache(tmp_path / "hashes.json")
    assert reloaded.digest(path) == first and not reloaded._dirty  # served from the stat cache
    path.write_bytes(b"two")
    assert reloaded.digest(path) == sha256_file(path) != first
    # Same size and restored mtime but new inode (editors that write and rename) is caught too.
    st = path.stat()
    replacement = tmp_path / "new.png"
    replacement.write_bytes(b"six")
    os.utime(replacement, ns=(st.st_atime_ns, st.st_mtime_ns))
    os.replace(replacement, path)
    assert reloaded.digest(path) == sha256_file(path)


def test_corrupt_hash_cache_is_ignored(tmp_path):
    (tmp_path / "hashes.json").write_text("{not json")
    path = tmp_path / "f"
    path.write_bytes(b"x")
    assert FileHashCache(tmp_path / "hashes.json").digest(path) == sha256_file(path)


def _stage(name, upstream=()):
    return type(name, (Stage,), {"name": name, "version": "1", "upstream": tuple(upstream),
                                 "run": lambda self, ctx: StageResult()})()


def test_registry_orders_the_dag_and_finds_downstream():
    reg = Registry.of([_stage("ingest"), _stage("calibrate", ["ingest"]), _stage("sfm", ["calibrate", "ingest"]),
                       _stage("mesh", ["sfm"]), _stage("normals", ["mesh"]), _stage("aux", ["ingest"])])
    assert reg.order() == ["ingest", "calibrate", "aux", "sfm", "mesh", "normals"]
    assert reg.downstream_of(["sfm"]) == {"sfm", "mesh", "normals"}
    assert list(reg.section_classes())[0] == "run"


def test_registry_rejects_cycles_unknown_upstream_and_reserved_names():
    with pytest.raises(RegistryError, match="cycle"):
        Registry.of([_stage("a", ["b"]), _stage("b", ["a"])])
    with pytest.raises(RegistryError, match="unknown upstream"):
        Registry.of([_stage("a", ["ghost"])])
    with pytest.raises(RegistryError, match="taken"):
        Registry.of([_stage("run")])


def test_cached_outputs_are_checked_by_stamp_and_an_edit_is_still_caught(tmp_path):
    """Output files found intact are not read again while size, mtime and inode stay; a file
    rewritten (same size) is caught, and so is one written in the same timestamp tick as its stamp."""
    import time

    from pipeline.cache import VERIFIED_NAME, WorkStore

    store = WorkStore(tmp_path / "work")
    tmp = store.new_temp_dir("s", "k" * 16)
    (tmp / "out.txt").write_text("abc")
    old = time.time_ns() - 5_000_000_000
    os.utime(tmp / "out.txt", ns=(old, old))  # written long before publishing
    store.publish(tmp, "s", "k" * 16, {"stage": "s"})
    folder = store.stage_dir("s", "k" * 16)
    stamps = json.loads((folder / VERIFIED_NAME).read_text())
    assert stamps["files"]["out.txt"][3] == sha256_file(folder / "out.txt")
    assert store.lookup("s", "k" * 16).record is not None
    (folder / "out.txt").write_text("abd")  # same size, new mtime
    assert "content changed" in store.lookup("s", "k" * 16).problem
    (folder / "out.txt").write_text("abc")
    assert store.lookup("s", "k" * 16).record is not None
    # Same size, same mtime as stamped, written just now: too recent to trust the stamp.
    st = (folder / "out.txt").stat()
    (folder / "out.txt").write_text("xyz")
    os.utime(folder / "out.txt", ns=(st.st_atime_ns, st.st_mtime_ns))
    assert "content changed" in store.lookup("s", "k" * 16).problem
