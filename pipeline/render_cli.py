"""`pipeline render`: a lighting timeline along a camera path, from a capture's cached stage outputs.

The stage that renders is found through the registry (its `render_timeline` method); this module
only locates the up-to-date outputs of the stages it reads, the way `pipeline status` does."""

from __future__ import annotations

from pathlib import Path

import click

from .errors import UsageError

RENDER_STAGE = "render"


def _mark_debug(ctx: click.Context, _param, value):
    if value:
        from .cli import AppState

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
    from .cli import _load
    from .stage import UpstreamView

    runner, _ = _load(state, capture_dir, work_dir, preset, config_file, overrides)
    registry = runner.registry
    if RENDER_STAGE not in registry.stages:
        raise UsageError(f"pipeline render needs the {RENDER_STAGE!r} stage, which is not installed")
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
        else:  # the stage says what it lacks, after checking the timeline and camera
            views[name] = UpstreamView(name, "not up to date", f"{p.reason or 'never run'}; run `pipeline run "
                                       f"{capture_dir}` first, with the same --preset/--set", None, {}, {})
    stage.render_timeline(runner.capture, runner.config[RENDER_STAGE], views, camera, lighting, out, size=size,
                          fps=fps, duration=duration, mode=mode, linear=linear, say=lambda s: click.echo(s, err=True))
