"""The `pipeline` command line. Exit codes: 0 success, 1 a stage failed, 2 bad input or usage."""

from __future__ import annotations

import json
import sys
import traceback
from pathlib import Path

import click

from . import __version__
from .app import RUN_OPTIONS_FILE, AppState, load_runner as _load
from .batch import read_catalogue
from .bench import add_command as add_bench_command
from .config import describe_fields, load_config_file, parse_set_overrides, resolve_config
from .errors import InputError, PipelineError, StageFailed, UsageError
from .fsutil import atomic_write_json
from .registry import Registry
from .render_cli import export as export_command, render as render_command, view as view_command
from .runner import Console, raise_for_failures


def _debug_option(f):
    def mark(ctx: click.Context, _param, value):
        if value:
            ctx.find_object(AppState).debug = True
        return value

    return click.option("--debug", is_flag=True, expose_value=False, callback=mark, is_eager=True,
                        help="Show tracebacks on errors.")(f)


def _config_options(f):
    f = click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE",
                     help="Override one config field, e.g. --set run.threads=2 (repeatable).")(f)
    f = click.option("--config", "config_file", type=click.Path(path_type=Path),
                     help="YAML file of {section: {field: value}} applied over the preset.")(f)
    f = click.option("--preset", default=None, help="Named preset from configs/ (fast, default, quality).")(f)
    return f


def _work_option(f):
    return click.option("--work", "work_dir", type=click.Path(path_type=Path), default=None,
                        help="Work directory (default: CAPTURE/.pipeline).")(f)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="pipeline")
@_debug_option
def cli() -> None:
    """Light-stage garment capture to calibrated cameras, mesh, normals and a relightable NeRF."""


def _names(registry: Registry, values: tuple[str, ...], option: str) -> list[str] | None:
    names = [n for v in values for n in registry.resolve_names(v, option)]
    return names or None


@cli.command()
@click.argument("capture_dirs", metavar="CAPTURE [CAPTURE ...]", nargs=-1, type=click.Path(path_type=Path))
@_work_option
@click.option("--work-root", "work_root", type=click.Path(path_type=Path), default=None,
              help="With several captures: each capture's work dir is WORK_ROOT/NAME (default: CAPTURE/.pipeline).")
@click.option("--catalogue", "catalogue", type=click.Path(path_type=Path), default=None, metavar="FILE",
              help="A file listing captures (YAML list, or one path a line), run like CAPTURE arguments.")
@click.option("--executor", type=click.Choice(["local", "ray"]), default="local", show_default=True,
              help="local: one stage after another here; ray: each (capture, stage) is a Ray task.")
@click.option("--ray-address", "ray_address", default=None, metavar="ADDRESS",
              help="An existing Ray cluster (e.g. ray://head:10001 or head:6379); default: a local instance.")
@click.option("--ray-cpus", "ray_cpus", type=click.IntRange(min=1), default=None, metavar="N",
              help="CPUs of the local Ray instance (default: all); ignored with --ray-address.")
@_config_options
@click.option("--only", "only", multiple=True, metavar="STAGE,...", help="Run only these stages.")
@click.option("--from", "from_stage", multiple=True, metavar="STAGE", help="Re-run this stage and all downstream.")
@click.option("--force", multiple=True, metavar="STAGE,...", help="Re-run these stages even if cached.")
@click.option("--dry-run", is_flag=True, help="Print the plan (and why) without running anything.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object with each stage's outcome.")
@click.option("--wait", "wait_s", type=float, default=0.0, metavar="SECONDS",
              help="Wait this long for another run holding the work dir (default: fail at once).")
@_debug_option
@click.pass_obj
def run(state: AppState, capture_dirs, work_dir, work_root, catalogue, executor, ray_address, ray_cpus, preset,
        config_file, overrides, only, from_stage, force, dry_run, as_json, wait_s) -> None:
    """Run every stage that is not up to date, for one capture or many.

    With several captures (or --catalogue, --work-root or --executor ray) each capture keeps its own
    work dir, lock and cache; one that fails does not stop the others, and a summary table ends the
    run. Exit 0: all succeeded; 1: a stage (or some capture) failed; 2: usage, or bad input for all."""
    captures = list(capture_dirs) + (read_catalogue(catalogue) if catalogue else [])
    if not captures:
        raise UsageError("run: give at least one CAPTURE or --catalogue FILE")
    if executor == "local" and (ray_address or ray_cpus):
        raise UsageError("--ray-address/--ray-cpus need --executor ray")
    if len(captures) > 1 or catalogue or work_root or executor != "local":
        _run_batch(state, captures, work_dir, work_root, executor, ray_address, ray_cpus, preset, config_file,
                   overrides, only, from_stage, force, dry_run, as_json, wait_s)
        return
    capture_dir = captures[0]
    console = Console()
    runner, options = _load(state, capture_dir, work_dir, preset, config_file, overrides, explicit=True,
                            console=console)
    registry = runner.registry
    only_names = _names(registry, only, "--only")
    from_names = _names(registry, from_stage, "--from")
    force_names = _names(registry, force, "--force")
    if only_names and from_names:
        raise UsageError("--only and --from cannot be combined; use --only with --force instead")
    if dry_run:
        plan = runner.plan(only_names, from_names, force_names)
        if as_json:
            click.echo(json.dumps({"dry_run": True, "stages": {
                p.name: {"status": p.action, "reason": p.reason, "key": p.key} for p in plan}}, indent=2))
        else:
            click.echo(f"plan for {runner.capture.manifest.name} (work dir {runner.store.root}):")
            for p in plan:
                verb = {"run": "would run", "cached": "cached", "skipped": "skip"}[p.action]
                click.echo(f"  {p.name:<12} {verb:<10} {p.reason}")
            if not plan:
                click.echo("  (no stages are installed)")
        return
    if not registry.stages:
        console.line("no stages are installed; nothing to run")
    runner.store.root.mkdir(parents=True, exist_ok=True)
    atomic_write_json(runner.store.root / RUN_OPTIONS_FILE, options)
    summary = runner.run(only_names, from_names, force_names, wait_s=wait_s)
    from .report import write_report

    _, html_path = write_report(runner, runner.plan())
    if as_json:
        click.echo(json.dumps(summary.to_json(), indent=2))
    else:
        ran = sum(r.status == "ran" for r in summary.stages.values())
        cached = sum(r.status == "cached" for r in summary.stages.values())
        skipped = sum(r.status == "skipped" for r in summary.stages.values())
        console.line(f"done: {ran} ran, {cached} cached, {skipped} skipped, {len(summary.failed)} failed; "
                     f"report: {html_path}")
    raise_for_failures(summary)


def _run_batch(state: AppState, captures: list[Path], work_dir, work_root, executor, ray_address, ray_cpus, preset,
               config_file, overrides, only, from_stage, force, dry_run, as_json, wait_s) -> None:
    import time

    from . import batch

    console = Console()
    registry = state.get_registry()
    only_names = _names(registry, only, "--only")
    from_names = _names(registry, from_stage, "--from")
    force_names = _names(registry, force, "--force")
    if only_names and from_names:
        raise UsageError("--only and --from cannot be combined; use --only with --force instead")
    if config_file is not None and not config_file.is_file():
        raise UsageError(f"--config {config_file}: file not found")

    def load(capture_dir: Path, work: Path, con: Console):
        return _load(state, capture_dir, work, preset, config_file, overrides, explicit=True, console=con)

    runs = batch.prepare(captures, work_dir, work_root, load, console)
    if dry_run:
        out: dict = {}
        for r in runs:
            if r.runner is not None:
                try:
                    r.plan = r.runner.plan(only_names, from_names, force_names)
                except InputError as exc:
                    r.error, r.input_error = str(exc), True
            out[r.label] = ({"capture": str(r.capture_dir), "error": r.error} if r.error else
                            {"capture": str(r.capture_dir), "stages": {
                                p.name: {"status": p.action, "reason": p.reason, "key": p.key} for p in r.plan}})
            if not as_json:
                click.echo(f"plan for {r.label} ({r.capture_dir}, work dir {r.work_dir}):")
                if r.error:
                    click.echo(f"  error: {r.error}")
                for p in r.plan or []:
                    verb = {"run": "would run", "cached": "cached", "skipped": "skip"}[p.action]
                    click.echo(f"  {p.name:<12} {verb:<10} {p.reason}")
        if as_json:
            click.echo(json.dumps({"dry_run": True, "captures": out}, indent=2))
        return
    for r in runs:
        if r.runner is not None:
            r.runner.store.root.mkdir(parents=True, exist_ok=True)
            atomic_write_json(r.runner.store.root / RUN_OPTIONS_FILE, r.options)
    started = time.perf_counter()
    if executor == "ray":
        batch.run_ray(runs, only_names, from_names, force_names, wait_s, console, ray_address, ray_cpus)
    else:
        batch.run_local(runs, only_names, from_names, force_names, wait_s, console)
    wall = time.perf_counter() - started
    batch.write_reports(runs)
    done = sum(r.status == "ok" for r in runs)
    if as_json:
        click.echo(json.dumps({"executor": executor, "seconds": round(wall, 3),
                               "captures": {r.label: r.to_json() for r in runs}}, indent=2))
    else:
        click.echo(batch.summary_table(runs, batch.stage_names_of(runs)))
        console.line(f"done: {done} of {len(runs)} captures succeeded in {wall:.1f} s ({executor} executor)")
    if state.debug:
        for r in runs:
            for name, report in (r.summary.stages.items() if r.summary else []):
                if report.status == "failed" and report.traceback:
                    click.echo(f"{r.label} {name}:\n{report.traceback}", err=True)
    failure = batch.exit_status(runs)
    if failure is not None:
        raise failure


@cli.command()
@click.argument("capture_dir", metavar="CAPTURE", type=click.Path(path_type=Path))
@_work_option
@_config_options
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object.")
@_debug_option
@click.pass_obj
def status(state: AppState, capture_dir, work_dir, preset, config_file, overrides, as_json) -> None:
    """Each stage: cached, stale (and why) or skipped (and why)."""
    runner, _ = _load(state, capture_dir, work_dir, preset, config_file, overrides)
    plan = runner.plan()
    rows = {}
    for p in plan:
        state_name = {"run": "stale"}.get(p.action, p.action)
        rows[p.name] = {"status": state_name, "reason": p.reason, "key": p.key,
                        "reasons": p.stale_reasons if p.action == "run" else []}
    if as_json:
        click.echo(json.dumps({"stages": rows}, indent=2))
        return
    click.echo(f"{runner.capture.manifest.name} (work dir {runner.store.root})")
    for name, row in rows.items():
        click.echo(f"  {name:<12} {row['status']:<8} {row['reason']}")
    if not rows:
        click.echo("  (no stages are installed)")


@cli.command()
@click.argument("capture_dir", metavar="CAPTURE", type=click.Path(path_type=Path))
@_work_option
@_config_options
@_debug_option
@click.pass_obj
def report(state: AppState, capture_dir, work_dir, preset, config_file, overrides) -> None:
    """Write WORK/report/metrics.json and WORK/report/index.html."""
    from .report import write_report

    runner, _ = _load(state, capture_dir, work_dir, preset, config_file, overrides)
    metrics_path, html_path = write_report(runner, runner.plan())
    click.echo(f"wrote {html_path} and {metrics_path}")


@cli.command()
@click.argument("out", type=click.Path(path_type=Path))
@click.option("--size", type=click.Choice(["tiny", "small", "full"]), default="tiny", show_default=True,
              help="tiny: for CI; small: the reference set for accuracy figures; full: 48 cameras (sizes: docs/sample.md).")
@click.option("--seed", type=int, default=0, show_default=True, help="Another seed: another drape, fabrics, lights.")
@click.option("--raw", is_flag=True, help="Write Bayer DNG files instead of PNG.")
@click.option("--format", "image_format", type=click.Choice(["png16", "png8"]), default="png16", show_default=True,
              help="png16: 16-bit linear; png8: 8-bit sRGB.")
@click.option("--single-camera", is_flag=True,
              help="One camera under the light dome (its pose in the manifest), as a photometric-stereo dome.")
@_debug_option
def sample(out: Path, size: str, seed: int, raw: bool, image_format: str, single_camera: bool) -> None:
    """Render a synthetic light-stage capture with full ground truth into OUT."""
    import time

    from sample_data_gen import SampleError, generate

    started = time.perf_counter()
    try:
        path = generate(out, size=size, seed=seed, raw=raw, image_format=image_format, progress=True,
                        single_camera=single_camera)
    except SampleError as exc:
        raise UsageError(str(exc)) from None
    kind = ", one camera" if single_camera else ""
    click.echo(f"wrote {path} ({size}{kind}, seed {seed}) in {time.perf_counter() - started:.1f} s")


@cli.command("init")
@click.argument("images_dir", metavar="IMAGES_DIR", type=click.Path(path_type=Path))
@click.option("--out", "out", type=click.Path(path_type=Path), default=None, metavar="CAPTURE",
              help="Capture folder for capture.yaml (default: IMAGES_DIR's parent if it is named images, else IMAGES_DIR).")
@click.option("--force", is_flag=True, help="Overwrite an existing capture.yaml (and differing files init places).")
@click.option("--name", default=None, help="Capture name (default: the capture folder's name).")
@click.option("--length-unit", "length_unit", default=None, metavar="m|cm|mm",
              help="Unit of positions, board sizes and poses (default m).")
@click.option("--colmap", type=click.Path(path_type=Path), default=None, metavar="DIR",
              help="COLMAP model (cameras/images .bin or .txt): intrinsics and poses.")
@click.option("--transforms", type=click.Path(path_type=Path), default=None, metavar="FILE",
              help="NeRF/nerfstudio transforms.json: intrinsics and poses.")
@click.option("--opencv-calib", "opencv_calib", multiple=True, metavar="[CAM=]FILE",
              help="OpenCV YAML/XML calibration for camera CAM, or for every camera (repeatable).")
@click.option("--lights", type=click.Path(path_type=Path), default=None, metavar="FILE",
              help="Light table: 'x y z' rows, one per image (distant lights), or CSV id,x,y,z[,r,g,b][,type].")
@click.option("--light-intensities", "light_intensities", type=click.Path(path_type=Path), default=None,
              metavar="FILE", help="'r g b' rows for a whitespace light table.")
@click.option("--light-axes", "light_axes", default=None, metavar="opencv|opengl",
              help="Axes of the light table (default opencv; opengl = x right, y up, z towards the viewer).")
@click.option("--patterns", type=click.Path(path_type=Path), default=None, metavar="FILE",
              help="Pattern weights, CSV pattern,light,weight or pattern,light,r,g,b.")
@click.option("--board", default=None, metavar="SPEC",
              help="ChArUco board, charuco:SQUARES_XxSQUARES_Y:SQUARE:MARKER:DICT (e.g. charuco:7x5:0.08:0.056:DICT_4X4_50).")
@click.option("--calibration", type=click.Path(path_type=Path), default=None, metavar="DIR",
              help="Board photos: DIR/CAM/*.png or camera tokens in the names.")
@click.option("--mask", type=click.Path(path_type=Path), default=None, metavar="FILE",
              help="Foreground mask of the only camera.")
@click.option("--masks", type=click.Path(path_type=Path), default=None, metavar="DIR", help="Masks DIR/CAM.png.")
@click.option("--ground-truth", "ground_truth", type=click.Path(path_type=Path), default=None, metavar="DIR",
              help="Reference folder (views/CAM/normal.*, mask.png, cameras.json, mesh.ply, ...) → ground_truth/.")
@click.option("--test-cameras", "test_cameras", multiple=True, metavar="CAM,...", help="Held-out cameras.")
@click.option("--test-patterns", "test_patterns", multiple=True, metavar="PATTERN,...", help="Held-out patterns.")
@click.option("--sensor-width", "sensor_width", default=None, metavar="MM",
              help="Sensor width for the EXIF focal-length prior when the files lack a 35 mm equivalent.")
@_debug_option
def init_command(images_dir: Path, **options) -> None:
    """Write CAPTURE/capture.yaml for a folder of photos, importing cameras, lights and boards.

    Prints what it found and guessed, 'check:' lines to verify and '?' questions it could not decide."""
    from .capture_init import InitOptions, init_capture

    result = init_capture(InitOptions(images_dir=images_dir, **options))
    for line in result.lines():
        click.echo(line)


@cli.command("config")
@click.option("--preset", default=None, help="Show the values of this preset.")
@click.option("--config", "config_file", type=click.Path(path_type=Path), help="And of this config file.")
@click.option("--set", "overrides", multiple=True, metavar="KEY=VALUE", help="And these overrides.")
@_debug_option
@click.pass_obj
def config_command(state: AppState, preset, config_file, overrides) -> None:
    """List every config field: value, type, whether it affects output, and what it does."""
    registry = state.get_registry()
    layers = []
    if registry.presets_dir is not None:
        path = registry.preset_path(preset or "default")
        layers.append((f"preset {preset or 'default'}", load_config_file(path, str(path))))
    if config_file:
        layers.append((f"config file {config_file}", load_config_file(config_file, str(config_file))))
    if overrides:
        layers.append(("--set", parse_set_overrides(list(overrides))))
    resolved = resolve_config(registry.section_classes(), layers)
    click.echo("# [runtime]: not in the cache key; docs/stages/")
    for section, cls in registry.section_classes().items():
        click.echo(f"{section}:")
        for name, type_name, _default, affects, doc in describe_fields(cls):
            value = getattr(resolved[section], name)
            tag = "" if affects else "  [runtime]"
            click.echo(f"  {name}: {json.dumps(value, default=str)}    # {type_name}. {doc}{tag}")


cli.add_command(render_command)
cli.add_command(export_command)
cli.add_command(view_command)


add_bench_command(cli, lambda argv, registry=None: main(argv, registry=registry))


def main(argv: list[str] | None = None, registry: Registry | None = None) -> int:
    """Run the CLI and return its exit code; library code below never calls sys.exit."""
    state = AppState(registry=registry)
    try:
        cli.main(args=argv, prog_name="pipeline", standalone_mode=False, obj=state)
        return 0
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except click.ClickException as exc:
        exc.show()
        return exc.exit_code
    except (click.exceptions.Abort, KeyboardInterrupt):  # click turns Ctrl-C into Abort
        click.echo("interrupted: finished stages are kept; run again to continue", err=True)
        return 130
    except PipelineError as exc:
        click.echo(f"error: {exc}", err=True)
        if state.debug:
            if isinstance(exc, StageFailed) and exc.traceback:
                click.echo(exc.traceback, err=True)
            else:
                traceback.print_exc()
        return exc.exit_code
    except Exception as exc:  # noqa: BLE001 - a bug: one line, the traceback with --debug
        click.echo(f"internal error: {type(exc).__name__}: {exc} (rerun with --debug for the traceback)", err=True)
        if state.debug:
            traceback.print_exc()
        return 1


def entry() -> None:
    sys.exit(main())
