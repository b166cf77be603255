"""Runs in separate processes: SIGKILL mid-stage, and two runs on one work dir."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from pipeline.cli import main
from tests.conftest import interruptible_child
from tests.pipeline.toy_stages import toy_registry

REPO = Path(__file__).resolve().parents[2]


def start_toy_cli(*args: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen([sys.executable, "-m", "tests.pipeline.toy_cli", *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=interruptible_child)


def wait_for(path: Path, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not path.exists():
        assert time.monotonic() < deadline, f"{path} did not appear"
        time.sleep(0.02)


def process_gone(pid: int, timeout: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except (FileNotFoundError, ProcessLookupError):
            return True
        if state in ("Z", "X"):
            return True
        time.sleep(0.02)
    return False


def start_run_blocked_in_mesh(capture_dir: Path, flag: Path, *args: str) -> tuple[subprocess.Popen, int]:
    """A run whose mesh stage waits for `flag`; returns it once mesh is running, with mesh's pid."""
    proc = start_toy_cli("run", str(capture_dir), "--set", f"mesh.block_until={flag}", *args)
    started = Path(str(flag) + ".started")
    wait_for(started)
    return proc, int(started.read_text())


def test_a_run_killed_mid_stage_is_completed_by_the_next_run(capture_dir, tmp_path, capsys):
    proc, stage_pid = start_run_blocked_in_mesh(capture_dir, tmp_path / "release")
    os.kill(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=30)
    assert process_gone(stage_pid), "the stage process outlived its killed parent"

    work = capture_dir / ".pipeline"
    assert not (work / "stages" / "mesh").exists(), "a killed stage must not publish"
    leftovers = list((work / "tmp").iterdir())
    assert len(leftovers) == 1 and (leftovers[0] / "partial.txt").exists()

    assert main(["run", str(capture_dir), "--json"], registry=toy_registry()) == 0
    out, err = capsys.readouterr()
    stages = json.loads(out)["stages"]
    assert {n: s["status"] for n, s in stages.items()} == {
        "ingest": "cached", "calibrate": "cached", "mesh": "ran", "evaluate": "ran"}
    assert "removed the unfinished output of an interrupted run" in err
    assert list((work / "tmp").iterdir()) == []
    assert main(["status", str(capture_dir), "--json"], registry=toy_registry()) == 0
    assert {s["status"] for s in json.loads(capsys.readouterr().out)["stages"].values()} == {"cached"}


def test_two_runs_on_one_work_dir(capture_dir, tmp_path, capsys):
    flag = tmp_path / "release"
    first, _ = start_run_blocked_in_mesh(capture_dir, flag)

    # A second run fails at once with a message that says who holds the work dir.
    assert main(["run", str(capture_dir)], registry=toy_registry()) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err
    assert f"is in use by pid {first.pid}" in err and "--wait" in err

    # A third waits for it, then finds everything done and executes nothing.
    third = start_toy_cli("run", str(capture_dir), "--json", "--wait", "60")
    time.sleep(0.5)
    assert third.poll() is None, "the waiting run should still be waiting"
    flag.write_text("go")
    out1, err1 = first.communicate(timeout=60)
    out3, err3 = third.communicate(timeout=60)
    assert first.returncode == 0, err1
    assert third.returncode == 0, err3
    assert "waiting up to 60 s for pid" in err3
    assert {s["status"] for s in json.loads(out3)["stages"].values()} == {"cached"}
    assert list((capture_dir / ".pipeline" / "tmp").iterdir()) == []


def test_ctrl_c_mid_stage_keeps_finished_stages_and_leaves_no_partial_output(capture_dir, tmp_path, capsys):
    proc, stage_pid = start_run_blocked_in_mesh(capture_dir, tmp_path / "release")
    os.kill(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130
    assert "interrupted: finished stages are kept" in err and "Traceback" not in err
    assert process_gone(stage_pid)
    work = capture_dir / ".pipeline"
    assert list((work / "tmp").iterdir()) == []
    assert not (work / "stages" / "mesh").exists()
    main(["status", str(capture_dir), "--json"], registry=toy_registry())
    stages = json.loads(capsys.readouterr().out)["stages"]
    assert [stages[n]["status"] for n in ("ingest", "calibrate", "mesh")] == ["cached", "cached", "stale"]
