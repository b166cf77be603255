"""The `pipeline` commands in the README's and the docs' code blocks: each names a command and
options the CLI has, and the concrete ones (the `bash` blocks) run on a tiny capture and exit 0, in
the order the pages give them. A command that cannot run in CI is listed in NOT_RUN with why; a new
one must be run or listed. To fit CI, where a command names its settings (`run`, or `--preset`/
`--set` on the line) the test adds a short nerf training and distillation and a lighter evaluation (the commands
that follow use the last run's settings), and `pipeline view` bakes 256² textures."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from pipeline.cli import cli, main
from pipeline.registry import default_registry
from tests.conftest import interruptible_child
from tests.stages.test_nerf_stage import FAST

ROOT = Path(__file__).resolve().parents[2]
PAGES = [ROOT / "README.md"] + sorted((ROOT / "docs").rglob("*.md"))
BLOCK = re.compile(r"```(\w*)\n(.*?)```", re.S)
OPTION = re.compile(r"(?<![\w-])--[a-z][a-z0-9-]*")

SHORT = FAST + ["nerf.steps=30", "nerf.edge_supersample=1", "nerf.pixel_supersample=1", "render.distill_steps=40", "render.full_frames=2", "render.bench_seconds=2", "normals.iterations=2",
                "evaluate.render_test_views=false", "evaluate.mesh_views=1", "evaluate.normal_views=1"]

# concrete commands that CI does not run (matched by prefix after the substitutions), and why
NOT_RUN = {
    "pipeline bench --quick --out": "tests/pipeline/test_bench.py runs the quick bench and checks what it writes",
    "pipeline bench --out /tmp/bench --sizes tiny,small": "every setting on small: hours on 2 cores",
    "pipeline bench --seeds 3,4,5,6,7 --sizes small": "five small captures generated and run: about an hour on "
                                                      "2 cores; tests/pipeline/test_bench.py runs --seeds on tiny",
    "pipeline bench --capture tiny=": "every mesh setting on tiny, several minutes; the bench's capture option is "
                                      "tested in tests/pipeline/test_bench.py",
    "pipeline bench --quick --stages sfm --capture fountain=": "needs photos from pipeline init in /tmp/fountain; "
                                                               "tests/stages/test_real_sfm.py runs sfm on them",
    "pipeline init $D/images": "$D is the DiLiGenT download; tests/pipeline/test_init.py imports a folder laid out so",
    "pipeline run /tmp/cat": "the default chain on DiLiGenT's full photos, after the init above",
    "pipeline export CAPTURE --format glb --texture-size 2k": "a 2k bake is 50 s on 2 cores; tests/stages/"
                                                              "test_export_view.py bakes and validates at 256",
    "pipeline view CAPTURE --score": "renders every test view in Chromium (minutes); tests/stages/"
                                     "test_export_view.py scores the page against the field",
    "pipeline render CAPTURE --camera orbit": "a 300-frame orbit of the full field; the student render below "
                                              "runs the same command path",
}


def _segments():
    """(page, fenced-block language, command) for every `pipeline …` command in a code block."""
    for page in PAGES:
        for m in BLOCK.finditer(page.read_text()):
            body = re.sub(r"\\\n\s*", " ", m.group(2))  # shell line continuations
            for line in body.splitlines():
                line = line.split(" #", 1)[0].strip()
                for seg in line.split("&&"):
                    seg = seg.strip().removeprefix("$ ").strip()
                    if seg.startswith("pipeline "):
                        yield page, m.group(1), seg


SEGMENTS = list(_segments())


def _concrete(lang: str, seg: str) -> bool:
    """A command to run as written (a shell block, no synopsis brackets or alternatives)."""
    return lang in ("bash", "sh") and not re.search(r"[\[|]|\.\.\.", seg)


def test_the_pages_hold_commands():
    assert sum(p.name == "README.md" for p, _, _ in SEGMENTS) >= 10
    assert sum(_concrete(lang, s) for _, lang, s in SEGMENTS) >= 10


@pytest.mark.parametrize("page,lang,seg", SEGMENTS, ids=[f"{p.name}:{s[:50]}" for p, _, s in SEGMENTS])
def test_every_documented_command_and_option_exists(page, lang, seg):
    name = seg.split()[1]
    assert name in cli.commands, f"{page.relative_to(ROOT)}: `{seg}`: no command {name!r}"
    command = cli.commands[name]
    known = {o for p in command.params for o in (*p.opts, *p.secondary_opts)} | {"--help", "--debug"}
    unknown = [o for o in OPTION.findall(seg) if o not in known]
    assert not unknown, f"{page.relative_to(ROOT)}: `{seg}`: pipeline {name} has no option {unknown}"


def test_every_command_is_run_or_said_why_not():
    for _page, lang, seg in SEGMENTS:
        if _concrete(lang, seg) and not any(seg.startswith(p) for p in NOT_RUN):
            assert not re.search(r"\$[A-Z]|/tmp/(?!garment|bench)", seg), f"`{seg}` needs data CI lacks: list it"
    for prefix in NOT_RUN:
        assert any(seg.startswith(prefix) for _, _, seg in SEGMENTS), f"NOT_RUN lists a command no page has: {prefix}"


def _timeline_yaml() -> str:
    """docs/rendering.md's lighting-timeline example, which its commands read as spot.yaml."""
    text = (ROOT / "docs" / "rendering.md").read_text()
    blocks = [m.group(2) for m in BLOCK.finditer(text) if m.group(1) == "yaml" and "lights:" in m.group(2)]
    assert blocks, "docs/rendering.md has no lighting timeline example"
    return blocks[0]


def _argv(seg: str, capture: Path, work: Path) -> list[str]:
    seg = seg.replace("/tmp/garment", str(capture)).replace("CAPTURE", str(capture))
    seg = seg.replace("/tmp/bench", str(work.parent / "bench"))
    argv = shlex.split(seg)[1:]
    for i, a in enumerate(argv):
        if a.startswith("WORK/"):
            found = sorted(work.glob(a.removeprefix("WORK/")))
            assert found, f"`{seg}`: nothing matches {a}"
            argv[i] = str(found[-1])
    if argv[0] == "run" or {"--preset", "--set"} & set(argv):
        argv += [x for item in SHORT for x in ("--set", item)]
    if argv[0] == "view" and "--texture-size" not in argv:
        argv += ["--texture-size", "256"]
    return argv


def _serve(argv: list[str], cwd: Path) -> None:
    """`pipeline view` without --static serves until stopped: start it, read its page, stop it with
    Ctrl-C (SIGINT), and expect exit 0. BROWSER=true makes its browser opening a no-op."""
    port = 18765 + os.getpid() % 1000
    env = dict(os.environ, BROWSER="true")
    exe = Path(sys.executable).with_name("pipeline")  # the installed console script
    proc = subprocess.Popen([str(exe), *argv, "--port", str(port)], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            preexec_fn=interruptible_child)
    try:
        deadline, page = time.monotonic() + 240, None
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=2) as r:
                    page = r.read().decode()
                break
            except OSError:
                time.sleep(0.5)
        assert page is not None and "<html" in page.lower(), f"pipeline view never served a page: {proc.poll()}"
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/garment.glb", timeout=30) as r:
            assert r.read()[:4] == b"glTF"  # read it all: a client that hangs up mid-file makes the server log a reset
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=90)
        assert proc.returncode == 0, out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_the_docs_commands_run_on_tiny(tiny_capture, tmp_path):
    capture = tmp_path / "garment"
    shutil.copytree(tiny_capture, capture, ignore=shutil.ignore_patterns(".pipeline"), copy_function=os.link)
    work = capture / ".pipeline"
    (tmp_path / "spot.yaml").write_text(_timeline_yaml())
    ran, cwd = [], Path.cwd()
    os.chdir(tmp_path)
    try:
        for page, lang, seg in SEGMENTS:
            if not _concrete(lang, seg) or any(seg.startswith(p) for p in NOT_RUN):
                continue
            if seg.startswith("pipeline sample /tmp/garment"):
                continue  # the capture above is that command's output (tests/sample_data_gen runs it)
            argv = _argv(seg, capture, work)
            t0 = time.monotonic()
            if argv[0] == "view" and "--static" not in argv and "--score" not in argv:
                _serve(argv, tmp_path)
            else:
                code = main(argv, registry=default_registry())
                assert code == 0, f"{page.relative_to(ROOT)}: `{seg}` exited {code}"
            ran.append(seg)
            print(f"{time.monotonic() - t0:6.1f} s  {seg}")  # shown with -s or on a failure
    finally:
        os.chdir(cwd)
    assert len(ran) >= 8, ran
    assert (tmp_path / "site" / "index.html").is_file() and any((tmp_path / "frames").glob("frame_*.png"))
    assert (work / "report" / "index.html").is_file()
