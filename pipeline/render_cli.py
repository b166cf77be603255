"""`pipeline render`: a lighting timeline along a camera path, from a capture's cached stage outputs.

The stage that renders is found through the registry (its `render_timeline` method); this module
only locates the up-to-date outputs of the stages it reads, the way `pipeline status` does."""

from __future__ import annotations

from pathlib import Path

import click

from .errors import UsageError

RENDER_STAGE = "render"


def stage_views(runner, capture_dir: Path, command: str) -> tuple:
    """The render stage and the cached outputs of the stages it reads (an `UpstreamView` each;
    one that is not up to date says how to make it so)."""
    from .stage import UpstreamView

    registry = runner.registry
    if RENDER_STAGE not in registry.stages:
        raise UsageError(f"{command} needs the {RENDER_STAGE!r} stage, which is not installed")
    stage = registry.stages[RENDER_STAGE]
    plans = {p.name: p for p in runner.plan()}
    views = {}
    for name in list(stage.upstream) + ["calibrate", RENDER_STAGE]:
        p = plans.get(name)
        if p is None:
            continue
        if p.action == "cached":
            views[name] = runner.view(name, "cached", p.key, p.record)
        elif p.action == "skipped" and p.key is None:  # does not apply (e.g. the manifest gives the poses)
            views[name] = UpstreamView(name, "skipped", p.reason, None, {}, {})
        else:  # the stage says what it lacks, after checking its own arguments
            views[name] = UpstreamView(name, "not up to date", f"{p.reason or 'never run'}; run `pipeline run "
                                       f"{capture_dir}` first, with the same --preset/--set", None, {}, {})
    return stage, views


def _mark_debug(ctx: click.Context, _param, value):
    if value:
        from .app import AppState

        ctx.find_object(AppState).debug = True
    return value


@click.command("render")
@click.argument("capture_dir", metavar="CAPTURE", type=click.Path(path_type=Path))
@click.option("--camera", "camera", required=True, metavar="PATH",
              help="A camera id (e.g. a test camera), 'orbit' or 'orbit:turns=1,radius=R,height=H,start=DEG,fov=DEG', "
                   "or a camera-path YAML file of keyframes.")
@click.option("--lighting", "lighting", required=True, type=click.Path(path_type=Path), metavar="TIMELINE",
              help="A lighting timeline YAML: keyframes per light (time, intensity, colour, position).")
@click.option("--out", "out", required=True, type=click.Path(path_type=Path), metavar="OUT",
              help="OUT.mp4: a video; otherwise a folder of numbered PNG frames. A frame-time log goes beside.")
@click.option("--model", "mode", type=click.Choice(["full", "student", "progressive"]), default="full", show_default=True,
              help="full: the trained field; student: the distilled student (needs the render stage's output); "
                   "progressive: the student while the view moves, refined by the full field while it holds still.")
@click.option("--size", "size", default=None, metavar="WxH",
              help="Image size (default: a camera's own size, 640x480 for orbits and keyframes).")
@click.option("--fps", "fps", type=click.FloatRange(min=0, min_open=True), default=None,
              help="Frames per second (default: the timeline's, else 30).")
@click.option("--duration", "duration", type=click.FloatRange(min=0), default=None,
              help="Seconds to render (default: the timeline's duration, else its last key).")
@click.option("--linear", is_flag=True, help="Write 16-bit linear PNG frames instead of 8-bit sRGB.")
@click.option("--work", "work_dir", type=click.Path(path_type=Path), default=None,
              help="Work directory (default: CAPTURE/.pipeline).")
@click.option("--preset", default=None, help="Settings whose outputs to use (default: those of the last run).")
@click.option("--config", "config_file", type=click.Path(path_type=Path), help="YAML config file (as for run).")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Config override (as for run).")
@click.option("--debug", is_flag=True, expose_value=False, callback=_mark_debug, is_eager=True,
              help="Show tracebacks on errors.")
@click.pass_obj
def render(state, capture_dir, camera, lighting, out, mode, size, fps, duration, linear, work_dir, preset,
           config_file, overrides) -> None:
    """Render a lighting TIMELINE along a camera PATH from the trained field (real-time path).

    Exit 0: written; 2: bad input (an unknown camera, a malformed timeline naming its key, the
    stages it needs not up to date)."""
    from .app import load_runner as _load

    runner, _ = _load(state, capture_dir, work_dir, preset, config_file, overrides)
    stage, views = stage_views(runner, capture_dir, "pipeline render")
    stage.render_timeline(runner.capture, runner.config[RENDER_STAGE], views, camera, lighting, out, size=size,
                          fps=fps, duration=duration, mode=mode, linear=linear, say=lambda s: click.echo(s, err=True))


def _common_options(fn):
    for option in reversed([
        click.option("--work", "work_dir", type=click.Path(path_type=Path), default=None,
                     help="Work directory (default: CAPTURE/.pipeline)."),
        click.option("--preset", default=None, help="Settings whose outputs to use (default: those of the last run)."),
        click.option("--config", "config_file", type=click.Path(path_type=Path), help="YAML config file (as for run)."),
        click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="Config override (as for run)."),
        click.option("--debug", is_flag=True, expose_value=False, callback=_mark_debug, is_eager=True,
                     help="Show tracebacks on errors."),
    ]):
        fn = option(fn)
    return fn


@click.command("export")
@click.argument("capture_dir", metavar="CAPTURE", type=click.Path(path_type=Path))
@click.option("--format", "fmt", type=click.Choice(["glb", "obj"]), default="glb", show_default=True,
              help="glb: glTF 2.0 binary with PBR textures, lights and cameras; obj: OBJ + MTL + PNG textures.")
@click.option("--out", "out", type=click.Path(path_type=Path), default=None, metavar="FILE",
              help="Output file (default: WORK/export/garment.glb or .obj).")
@click.option("--texture-size", "texture_size", default="1k", show_default=True, metavar="1k|2k|4k",
              help="Side of the texture atlas in texels (1k = 1024; a power of two from 64 to 8192 also works).")
@click.option("--variants", is_flag=True,
              help="glb: also one look per material code (KHR_materials_variants), for material swaps.")
@_common_options
@click.pass_obj
def export(state, capture_dir, fmt, out, texture_size, variants, work_dir, preset, config_file, overrides) -> None:
    """Export the garment: the mesh UV-unwrapped with textures baked from the trained field.

    Exit 0: written; 2: bad input (the stages it needs not up to date, a bad texture size)."""
    from .app import load_runner as _load

    runner, _ = _load(state, capture_dir, work_dir, preset, config_file, overrides)
    stage, views = stage_views(runner, capture_dir, "pipeline export")
    target = out if out is not None else runner.store.root / "export" / f"garment.{fmt}"
    stage.export_asset(runner.capture, runner.config[RENDER_STAGE], views, fmt, Path(target), texture_size,
                       variants=variants, say=lambda s: click.echo(s, err=True))


@click.command("view")
@click.argument("capture_dir", metavar="CAPTURE", type=click.Path(path_type=Path))
@click.option("--port", type=click.IntRange(0, 65535), default=8765, show_default=True,
              help="Port to listen on (0: any free port).")
@click.option("--host", default="127.0.0.1", show_default=True,
              help="Address to listen on; the default serves this machine only.")
@click.option("--static", "static", type=click.Path(path_type=Path), default=None, metavar="DIR",
              help="Write the page and its files to DIR (for any web server) instead of serving it.")
@click.option("--lighting", "lighting", type=click.Path(path_type=Path), default=None, metavar="TIMELINE",
              help="A lighting timeline YAML to play (the format of `pipeline render`; default: the built-in one).")
@click.option("--texture-size", "texture_size", default="1k", show_default=True, metavar="1k|2k|4k",
              help="Side of the baked texture atlas.")
@click.option("--no-variants", is_flag=True, help="Skip the per-material looks (no material swap; a smaller page).")
@click.option("--no-open", is_flag=True, help="Do not open a browser window.")
@click.option("--score", is_flag=True,
              help="Render the test cameras under the test patterns in headless Chromium, score them against the "
                   "captured shots beside the full field and the student, measure the frame rate, and exit.")
@_common_options
@click.pass_obj
def view(state, capture_dir, port, host, static, lighting, texture_size, no_variants, no_open, score, work_dir, preset,
         config_file, overrides) -> None:
    """The relightable garment in the web browser: orbit, every stage light, a spot to drag, the
    lighting timeline, material swaps and the frame rate.

    Serves until Ctrl-C (offline: every script ships with the package). Exit 0: served or
    written; 2: bad input (no trained field yet, a port in use, a malformed timeline)."""
    from .app import load_runner as _load
    from .serve import SiteServer

    if lighting is not None and not Path(lighting).is_file():
        raise UsageError(f"--lighting {lighting}: no such file")
    runner, _ = _load(state, capture_dir, work_dir, preset, config_file, overrides)
    stage, views = stage_views(runner, capture_dir, "pipeline view")
    echo = lambda s: click.echo(s, err=True)  # noqa: E731
    if static is None and not score:  # the port is checked before minutes of baking
        server = SiteServer(Path("."), host, port)
    folder = stage.build_viewer(runner.capture, runner.config[RENDER_STAGE], views, runner.store.root / "viewer",
                                static, texture_size, lighting, not no_variants, say=echo)
    if score:
        out = stage.score_viewer(runner.capture, runner.config[RENDER_STAGE], views, folder, say=echo)
        if "page_psnr" not in out:
            raise UsageError("pipeline view --score: the capture has no test camera with a test-pattern shot to score")
        student = out.get("student_psnr")
        click.echo(f"test views × test patterns ({len(out['views'])} images): page {out['page_psnr']:.2f} dB, "
                   f"exported textures {out['asset_psnr']:.2f} dB, full field {out['full_psnr']:.2f} dB"
                   + (f", student {student:.2f} dB" if student is not None else "")
                   + f"; page vs textures {out['page_vs_asset_psnr']:.2f} dB; {out['fps']:.1f} FPS at "
                   f"{out['fps_size'][0]}×{out['fps_size'][1]} (software WebGL unless a GPU is present); "
                   f"{folder / 'faithfulness.json'}")
        return
    if static is not None:
        echo(f"wrote the viewer to {static}: serve that folder with any web server (it loads index.html)")
        return
    server.set_root(folder)
    echo(f"serving {folder} at {server.url} (Ctrl-C stops)")
    if not no_open:
        import webbrowser

        webbrowser.open(server.url)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        echo("stopped")
    finally:
        server.close()
