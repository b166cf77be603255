"""The issue's test: three tiny synthetic captures (seeds 0 and 1, and a copy of seed 0 with a
truncated shot and board photo) run by the real CLI with a local Ray instance of 2 CPUs, against
the local executor. `--only ingest,calibrate` keeps it to about two minutes on 2 cores."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import pytest
import yaml

from pipeline.cli import main

ray = pytest.importorskip("ray", reason="the Ray executor needs the optional extra: pip install -e '.[ray]'")

ONLY = ["--only", "ingest,calibrate"]
GOOD = ["seed0", "seed1"]


def linked_copy(src: Path, dst: Path) -> Path:
    """A copy whose files are hard links (cheap); replace a file with `unlink` first, never in place."""
    shutil.copytree(src, dst, copy_function=os.link, ignore=shutil.ignore_patterns(".pipeline"))
    return dst


def truncate(capture: Path, rel: str) -> None:
    path = capture / rel
    data = path.read_bytes()
    path.unlink()  # break the hard link: the source capture stays intact
    path.write_bytes(data[: len(data) // 3])


@pytest.fixture(scope="module")
def captures(tiny_capture, tmp_path_factory) -> dict[str, Path]:
    from sample_data_gen import generate

    root = tmp_path_factory.mktemp("ray_tiny")
    seed0 = linked_copy(tiny_capture, root / "seed0")
    seed1 = generate(root / "seed1", size="tiny", seed=1, progress=False)
    corrupt = linked_copy(tiny_capture, root / "corrupt")
    manifest = yaml.safe_load((corrupt / "capture.yaml").read_text())
    truncate(corrupt, manifest["shots"][0]["file"])
    truncate(corrupt, manifest["calibration"][0]["file"])
    return {"seed0": seed0, "seed1": seed1, "corrupt": corrupt,
            "bad_shot": manifest["shots"][0]["file"], "bad_board": manifest["calibration"][0]["file"]}


def run(args: list[str], capsys, expect: int) -> tuple[dict, str]:
    code = main(["run", *args, "--json"])
    out, err = capsys.readouterr()
    assert code == expect, err
    return json.loads(out), err


def keys_and_metrics(capture: dict) -> tuple[dict, dict]:
    return ({n: s.get("key") for n, s in capture["stages"].items()},
            {k: v for k, v in capture["metrics"].items() if not k.startswith("timings.")})


def test_ray_equals_local_reruns_nothing_and_a_corrupt_capture_fails_alone(captures, tmp_path, capsys):
    all3 = [str(captures[n]) for n in (*GOOD, "corrupt")]
    local, _ = run([*all3, *ONLY, "--work-root", str(tmp_path / "laptop")], capsys, 1)
    on_ray, err = run([*all3, *ONLY, "--work-root", str(tmp_path / "cluster"), "--executor", "ray",
                       "--ray-cpus", "2"], capsys, 1)
    assert on_ray["executor"] == "ray" and "Ray 2." in err and "2 CPUs" in err
    for name in GOOD:
        c = on_ray["captures"][name]
        assert c["status"] == "ok"
        assert [c["stages"][s]["status"] for s in ("ingest", "calibrate")] == ["ran", "ran"]
        assert keys_and_metrics(c) == keys_and_metrics(local["captures"][name])
        assert c["metrics"]["calibrate.reproj_rms_px"] < 0.5 and c["metrics"]["ingest.mask_iou_mean"] > 0.9
    assert keys_and_metrics(on_ray["captures"]["seed0"]) != keys_and_metrics(on_ray["captures"]["seed1"])

    for result in (local, on_ray):  # the corrupt capture fails alone, with the file and the log named
        bad = result["captures"]["corrupt"]
        assert bad["status"] == "bad input"
        assert bad["stages"]["ingest"]["status"] == "failed" and bad["stages"]["calibrate"]["status"] == "failed"
        assert captures["bad_shot"] in bad["stages"]["ingest"]["error"]
        assert captures["bad_board"] in bad["stages"]["calibrate"]["error"]
        assert "(log: " in bad["error"] and "\n" not in bad["error"]
        assert Path(bad["stages"]["ingest"]["log"]).is_file()
    assert "error: 1 of 3 captures failed (corrupt)" in err

    # A re-run on the cluster executes no stage, and the laptop's work dirs are not recomputed.
    good = [str(captures[n]) for n in GOOD]
    for root in ("cluster", "laptop"):
        again, _ = run([*good, *ONLY, "--work-root", str(tmp_path / root), "--executor", "ray", "--ray-cpus", "2"],
                       capsys, 0)
        for name in GOOD:
            stages = again["captures"][name]["stages"]
            assert {stages[s]["status"] for s in ("ingest", "calibrate")} == {"cached"}
            assert keys_and_metrics(again["captures"][name]) == keys_and_metrics(local["captures"][name])
