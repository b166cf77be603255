"""The Ray executor on a local Ray instance (2 CPUs) over toy stages: same keys and metrics as the
local executor, a shared cache (nothing re-runs, whichever executor filled it), and failures that
stay with their capture, including a Ray worker that dies mid-stage."""

from __future__ import annotations

import fcntl
import json
import logging
from pathlib import Path

import pytest

from pipeline.cli import main
from tests.conftest import base_manifest, write_capture
from tests.pipeline.toy_fault_stages import greedy_registry
from tests.pipeline.toy_stages import toy_registry

ray = pytest.importorskip("ray", reason="the Ray executor needs the optional extra: pip install -e '.[ray]'")

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    """One local Ray instance for the module (start-up costs seconds); the CLI reuses it."""
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
             logging_level=logging.WARNING, runtime_env={"env_vars": {"PYTHONPATH": str(REPO)}})
    yield
    ray.shutdown()


def make_captures(root: Path, names: list[str]) -> list[Path]:
    out = []
    for i, name in enumerate(names):
        manifest = base_manifest()
        manifest["name"] = name
        cap = write_capture(root / name, manifest)
        (cap / "images" / "cam0_warm.png").write_bytes(bytes(range(i + 1)) * 50)  # different keys and metrics
        out.append(cap)
    return out


def run(registry, args: list[str], capsys, expect: int) -> tuple[dict, str]:
    code = main(["run", *args, "--json"], registry=registry)
    out, err = capsys.readouterr()
    assert code == expect, err
    return json.loads(out)["captures"], err


def keys_and_metrics(captures: dict) -> dict:
    return {label: ({n: s.get("key") for n, s in c["stages"].items()},
                    {k: v for k, v in c["metrics"].items() if not k.startswith("timings.")})
            for label, c in captures.items()}


def test_ray_gives_the_local_results_and_shares_the_cache(tmp_path, capsys):
    caps = list(map(str, make_captures(tmp_path / "caps", ["a", "b", "c"])))
    local, _ = run(toy_registry(), [*caps, "--work-root", str(tmp_path / "laptop")], capsys, 0)
    on_ray, err = run(toy_registry(), [*caps, "--work-root", str(tmp_path / "cluster"), "--executor", "ray"],
                      capsys, 0)
    assert {s["status"] for c in on_ray.values() for s in c["stages"].values()} == {"ran"}
    assert keys_and_metrics(on_ray) == keys_and_metrics(local)
    assert len({c["stages"]["evaluate"]["key"] for c in on_ray.values()}) == 3
    assert "Ray 2." in err and "[12/12]" in err
    for c in on_ray.values():  # the same spawned-child executor: logs with the stage's native output
        log = Path(c["stages"]["ingest"]["log"]).read_text()
        assert "native stdout chatter" in log and "stage ingest v1 key" in log
        record = json.loads((Path(c["stages"]["mesh"]["dir"]) / "_record.json").read_text())
        assert record["peak_rss_mb"] > 0 and record["seconds"] >= 0
    # A re-run on the cluster executes nothing; nor does the cluster recompute the laptop's work dirs.
    for root in ("cluster", "laptop"):
        again, _ = run(toy_registry(), [*caps, "--work-root", str(tmp_path / root), "--executor", "ray"], capsys, 0)
        assert {s["status"] for c in again.values() for s in c["stages"].values()} == {"cached"}
    assert list((tmp_path / "cluster" / "a" / "tmp").iterdir()) == []


def test_failures_stay_with_their_capture(tmp_path, capsys):
    caps = make_captures(tmp_path, ["good", "corrupt-one", "kill-worker", "busy"])
    lock = caps[3] / ".pipeline" / ".lock"
    lock.parent.mkdir(parents=True)
    with open(lock, "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        data, err = run(greedy_registry(), [*map(str, caps), "--executor", "ray"], capsys, 1)
    # The good capture finished, its evaluate placed although it asks for a GPU and 64 CPUs.
    assert {s["status"] for s in data["good"]["stages"].values()} == {"ran"}
    corrupt = data["corrupt-one"]
    assert corrupt["status"] == "bad input"
    assert corrupt["error"].startswith("stage ingest: images/cam0_olat_L0.png: truncated PNG; re-export the file (log: ")
    for name in ("calibrate", "mesh", "evaluate"):
        assert corrupt["stages"][name] == {"status": "skipped", "reason": "upstream ingest failed", "seconds": 0.0}
    log = Path(corrupt["stages"]["ingest"]["log"]).read_text()
    assert "Traceback" in log and "truncated PNG" in log
    killed = data["kill-worker"]
    assert killed["status"] == "failed"
    mesh = killed["stages"]["mesh"]
    assert mesh["status"] == "failed" and mesh["error"].startswith("worker error: ")
    assert mesh["log"].endswith(".log") and f"(log: {mesh['log']})" in killed["error"]
    assert killed["stages"]["evaluate"] == {"status": "skipped", "reason": "upstream mesh failed", "seconds": 0.0}
    assert data["busy"]["status"] == "bad input" and "is in use by" in data["busy"]["error"]
    assert "error: 3 of 4 captures failed (corrupt-one, kill-worker, busy)" in err
    # The killed stage published nothing; its unfinished folder is removed by the next run.
    assert not (caps[2] / ".pipeline" / "stages" / "mesh").exists()
    code = main(["run", str(caps[2]), "--executor", "ray", "--only", "ingest,calibrate"], registry=greedy_registry())
    assert code == 0
    assert list((caps[2] / ".pipeline" / "tmp").iterdir()) == []


def test_planning_runs_on_the_cluster_and_its_input_errors_stay_with_the_capture(tmp_path, capsys):
    done, fresh = map(str, make_captures(tmp_path, ["done", "fresh"]))
    run(toy_registry(), [done, "--executor", "ray"], capsys, 0)
    data, _ = run(toy_registry(), [done, fresh, "--executor", "ray", "--only", "mesh", "--force", "mesh"], capsys, 1)
    assert [s["status"] for s in data["done"]["stages"].values()] == ["cached", "cached", "ran", "cached"]
    assert data["fresh"]["status"] == "bad input"
    assert "--only mesh: stage mesh needs ingest" in data["fresh"]["error"] and "never run" in data["fresh"]["error"]
    assert not (Path(fresh) / ".pipeline" / "stages").exists()
    # The report written after a Ray run shows what ran as up to date.
    report = json.loads((Path(done) / ".pipeline" / "report" / "metrics.json").read_text())
    assert report["stages"]["mesh"]["status"] == "cached" and report["metrics"]["mesh.fscore"] == 0.93
