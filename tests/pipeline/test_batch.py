"""`pipeline run` with several captures on the local executor (no Ray needed): the capture list and
catalogue, per-capture work dirs and locks, failure isolation, the summary table, exit codes."""

from __future__ import annotations

import fcntl
import json
import sys
from pathlib import Path

import pytest

from pipeline.batch import capture_labels, read_catalogue
from pipeline.cli import main
from pipeline.errors import UsageError
from tests.conftest import base_manifest, write_capture
from tests.pipeline.toy_fault_stages import fault_registry
from tests.pipeline.toy_stages import toy_registry

ALL = ["ingest", "calibrate", "mesh", "evaluate"]


def make_captures(root: Path, n: int) -> list[Path]:
    out = []
    for i in range(n):
        manifest = base_manifest()
        manifest["name"] = f"garment-{i}"
        out.append(write_capture(root / f"g{i}", manifest))
    return out


def run_batch(args: list[str], capsys, expect: int) -> tuple[dict, str]:
    code = main(["run", *args, "--json"], registry=toy_registry())
    out, err = capsys.readouterr()
    assert code == expect, err
    return json.loads(out), err


def test_several_captures_run_each_in_its_own_work_dir_with_a_summary(tmp_path, capsys):
    caps = make_captures(tmp_path, 3)
    code = main(["run", *map(str, caps)], registry=toy_registry())
    out, err = capsys.readouterr()
    assert code == 0, err
    lines = out.splitlines()
    assert lines[0].split()[:6] == ["capture", "status", *ALL]
    assert [line.split()[:2] for line in lines[1:4]] == [["g0", "ok"], ["g1", "ok"], ["g2", "ok"]]
    assert "calibrate.reproj_rms_px=0.25" in lines[1] and "mesh.chamfer_rel=0.004" in lines[1]
    assert "[1/12] g0 ingest: ran in" in err and "[12/12] g2 evaluate: ran in" in err
    assert "done: 3 of 3 captures succeeded" in err
    for cap in caps:
        assert (cap / ".pipeline" / "stages" / "evaluate").is_dir()
        metrics = json.loads((cap / ".pipeline" / "report" / "metrics.json").read_text())["metrics"]
        assert metrics["ingest.images"] == 9
    # A second run executes nothing, and the table marks cached stages.
    data, _ = run_batch([*map(str, caps)], capsys, 0)
    assert {s["status"] for c in data["captures"].values() for s in c["stages"].values()} == {"cached"}


def test_keys_equal_those_of_single_capture_runs(tmp_path, capsys):
    caps = make_captures(tmp_path, 2)
    data, _ = run_batch([*map(str, caps), "--work-root", str(tmp_path / "root")], capsys, 0)
    for cap in caps:
        assert main(["run", str(cap), "--json"], registry=toy_registry()) == 0
        single = json.loads(capsys.readouterr().out)["stages"]
        assert all(s["status"] == "ran" for s in single.values())  # its own work dir: computed afresh
        batch = data["captures"][cap.name]["stages"]
        assert {n: s["key"] for n, s in single.items()} == {n: s["key"] for n, s in batch.items()}
        assert data["captures"][cap.name]["work"] == str(tmp_path / "root" / cap.name)


def test_a_capture_with_a_bad_manifest_fails_alone(tmp_path, capsys):
    caps = make_captures(tmp_path, 3)
    (caps[1] / "capture.yaml").write_text("schema_version: 1\nname: [unclosed\n")
    data, err = run_batch(list(map(str, caps)), capsys, 1)
    assert data["captures"]["g1"]["status"] == "bad input"
    assert "capture.yaml" in data["captures"]["g1"]["error"]
    assert data["captures"]["g0"]["status"] == data["captures"]["g2"]["status"] == "ok"
    assert "error: 1 of 3 captures failed (g1)" in err
    # The human summary names it with its one-line error.
    main(["run", *map(str, caps)], registry=toy_registry())
    out = capsys.readouterr().out
    assert "failures:" in out and f"g1 ({caps[1]}): " in out


def test_every_capture_bad_exits_2(tmp_path, capsys):
    caps = make_captures(tmp_path, 2)
    for cap in caps:
        (cap / "capture.yaml").write_text("schema_version: 1\n")
    _, err = run_batch(list(map(str, caps)), capsys, 2)
    assert "2 of 2 captures failed" in err


def test_a_failing_stage_in_one_capture_does_not_stop_the_others(tmp_path, capsys):
    caps = make_captures(tmp_path, 3)
    manifest = base_manifest()
    manifest["name"] = "corrupt-garment"
    write_capture(caps[1], manifest, create_files=False)
    code = main(["run", *map(str, caps), "--json"], registry=fault_registry())
    out, err = capsys.readouterr()
    assert code == 1, err
    data = json.loads(out)["captures"]
    bad = data["g1"]
    assert bad["status"] == "bad input" and bad["error"].startswith("stage ingest: images/cam0_olat_L0.png: truncated")
    assert "(log: " in bad["error"] and "calibrate" in bad["stages"]
    assert bad["stages"]["calibrate"] == {"status": "skipped", "reason": "upstream ingest failed", "seconds": 0.0}
    assert data["g0"]["status"] == data["g2"]["status"] == "ok"
    assert {s["status"] for s in data["g2"]["stages"].values()} == {"ran"}


def test_a_busy_work_dir_fails_that_capture_only(tmp_path, capsys):
    caps = make_captures(tmp_path, 2)
    lock = caps[0] / ".pipeline" / ".lock"
    lock.parent.mkdir(parents=True)
    with open(lock, "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        data, _ = run_batch(list(map(str, caps)), capsys, 1)
    assert data["captures"]["g0"]["status"] == "bad input" and "is in use by" in data["captures"]["g0"]["error"]
    assert data["captures"]["g1"]["status"] == "ok"


@pytest.mark.parametrize("kind", ["yaml", "mapping", "text"])
def test_catalogue_files(tmp_path, capsys, kind):
    caps = make_captures(tmp_path / "caps", 2)
    if kind == "yaml":
        cat = tmp_path / "caps" / "list.yaml"
        cat.write_text("- g0\n- path: g1\n")
    elif kind == "mapping":
        cat = tmp_path / "list.yml"
        cat.write_text(f"captures:\n  - {caps[0]}\n  - caps/g1\n")
    else:
        cat = tmp_path / "caps" / "list.txt"
        cat.write_text("# garments of the week\ng0\n\n  g1   # the blue one\n")
    assert [p.resolve() for p in read_catalogue(cat)] == [c.resolve() for c in caps]
    data, _ = run_batch(["--catalogue", str(cat)], capsys, 0)
    assert list(data["captures"]) == ["g0", "g1"]


@pytest.mark.parametrize("args, fragment", [
    (["--work", "W"], "--work names one work dir, but several captures were given"),
    (["--ray-address", "x:1"], "--ray-address/--ray-cpus need --executor ray"),
    (["--catalogue", "/nonexistent.txt"], "--catalogue /nonexistent.txt: cannot read it"),
    (["--only", "nope"], "--only: unknown stage 'nope'"),
])
def test_usage_errors_exit_2(tmp_path, capsys, args, fragment):
    caps = make_captures(tmp_path, 2)
    assert main(["run", *map(str, caps), *args], registry=toy_registry()) == 2
    err = capsys.readouterr().err.strip()
    assert fragment in err and "\n" not in err


def test_no_capture_and_duplicates_are_usage_errors(tmp_path, capsys):
    assert main(["run"], registry=toy_registry()) == 2
    assert "give at least one CAPTURE or --catalogue FILE" in capsys.readouterr().err
    cap = make_captures(tmp_path, 1)[0]
    assert main(["run", str(cap), str(cap)], registry=toy_registry()) == 2
    assert "is listed twice" in capsys.readouterr().err


def test_labels_are_unique():
    assert capture_labels([Path("/a/x"), Path("/b/x"), Path("/b/y")]) == ["a/x", "b/x", "y"]
    with pytest.raises(UsageError):
        read_catalogue(Path("/nonexistent.yaml"))


def test_dry_run_for_several_captures(tmp_path, capsys):
    caps = make_captures(tmp_path, 2)
    assert main(["run", *map(str, caps), "--dry-run"], registry=toy_registry()) == 0
    out = capsys.readouterr().out
    assert out.count("ingest       would run  never run") == 2 and "plan for g1" in out
    assert not (caps[0] / ".pipeline" / "stages").exists()


def test_ray_executor_without_ray_is_a_usage_error(tmp_path, capsys, monkeypatch):
    caps = make_captures(tmp_path, 2)
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    assert main(["run", *map(str, caps), "--executor", "ray"], registry=toy_registry()) == 2
    err = capsys.readouterr().err
    assert "--executor ray needs Ray, which is not installed" in err and "garment-pipeline[ray]" in err
    assert not (caps[0] / ".pipeline" / "stages").exists()


def test_declared_resources_map_to_ray_options():
    from pipeline.ray_executor import stage_resources

    nerf = {"cpu": 1, "gpu": 1}
    assert stage_resources(nerf, {"CPU": 32.0, "GPU": 4.0}, 16) == {"num_cpus": 1.0, "num_gpus": 1.0}
    assert stage_resources(nerf, {"CPU": 2.0}, 2) == {"num_cpus": 1.0, "num_gpus": 0.0}  # no GPUs: on a CPU
    assert stage_resources({"cpu": 64}, {"CPU": 32.0}, 16) == {"num_cpus": 16.0, "num_gpus": 0.0}  # fits a node
    assert stage_resources({}, {"CPU": 2.0}, 2) == {"num_cpus": 1.0, "num_gpus": 0.0}
