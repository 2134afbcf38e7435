"""``graphloc simulate``: a typer sub-app (the lead mounts it) with ``urban`` and ``track``.

Thin: each command builds a config (defaults, then a YAML file, then the flags) and calls
``simulate_urban`` / ``simulate_track``; the work and every figure it prints are library calls.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

from ..config.sim import LIDAR_PRESETS, TrackSimConfig, UrbanSimConfig, lidar_preset, parse_length

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Simulated drives with ground truth: an urban drive through real OSM data, or laps of a cone track.")
console = Console(stderr=True)


def _fail(msg: str) -> None:
    console.print(f"[bold red]error:[/] {msg}", highlight=False, soft_wrap=True)
    raise typer.Exit(2)


def _load(cls, path: Optional[Path]):
    if path is None:
        return cls()
    import yaml

    try:
        return cls(**(yaml.safe_load(Path(path).read_text()) or {}))
    except FileNotFoundError:
        _fail(f"{path}: no such config file")
    except Exception as exc:  # pydantic ValidationError, YAML errors: say which file
        _fail(f"{path}: {exc}")


class _Bars:
    """rich progress bars, one per task name the simulator reports."""

    def __init__(self, progress: Progress) -> None:
        self.p = progress
        self.tasks: dict[str, int] = {}

    def __call__(self, task: str, done: float, total: float) -> None:
        if task not in self.tasks:
            self.tasks[task] = self.p.add_task(task, total=max(total, 1))
        self.p.update(self.tasks[task], completed=done if total > 1 else 1, total=max(total, 1))


def _run(fn, **kw):
    with Progress(TextColumn("{task.description:<14}"), BarColumn(), TextColumn("{task.completed:>6.0f}/{task.total:.0f}"),
                  TimeElapsedColumn(), TimeRemainingColumn(), console=console, transient=False) as p:
        try:
            return fn(progress=_Bars(p), **kw)
        except (ValueError, FileExistsError, OSError) as exc:
            p.stop()
            _fail(str(exc))


def _summary(res) -> None:
    out = Console()
    out.print(f"[bold]wrote[/] {res.out_dir}")
    for k, v in res.files.items():
        out.print(f"  {k:<22} {v}")
    st = res.stats
    out.print("  topics: " + ", ".join(f"{k} {v}" for k, v in st["topics"].items()))
    g = st.get("gnss")
    if g:
        out.print(f"  gnss: {g['fixes']}/{g['epochs']} fixes, horizontal RMS {g['horizontal_error_rms_m'] or float('nan'):.2f} m,"
                  f" no fix {g['no_fix']}")
    out.print(f"  time: {res.elapsed_s.get('total', 0):.1f} s")


@app.command()
def urban(
    out: Path = typer.Option(..., "-o", "--out", help="output folder (bag/, ground_truth.tum, maps, manifest.json)"),
    osm: Optional[Path] = typer.Option(None, "--osm", help="OSM file (.osm, .osm.bz2, .osm.pbf)"),
    prior: Optional[Path] = typer.Option(None, "--prior", help="graphloc building prior (streets from its source OSM)"),
    streets: Optional[Path] = typer.Option(None, "--streets", help="OSM file for the street graph (with --prior)"),
    length: str = typer.Option("3km", "--length", help="route length, e.g. 3km, 800m"),
    loop: bool = typer.Option(False, "--loop", help="drive a loop back to the start instead of A to B"),
    gnss_outage: Optional[str] = typer.Option(None, "--gnss-outage", help="deny GNSS over this length, in the densest canyon"),
    lidar: str = typer.Option("vlp16", "--lidar", help=f"LiDAR preset: {', '.join(k for k in LIDAR_PRESETS if k != 'rplidar-a2')}"),
    seed: int = typer.Option(0, "--seed"),
    config: Optional[Path] = typer.Option(None, "--config", help="YAML with UrbanSimConfig fields"),
) -> None:
    """A drive through a real OSM area: bag (MCAP), ground truth, true and published maps."""
    from .urban import simulate_urban

    if (osm is None) == (prior is None):
        _fail("give exactly one of --osm FILE or --prior FILE")
    cfg = _load(UrbanSimConfig, config)
    try:
        cfg.seed = seed
        cfg.route.length = parse_length(length)
        cfg.route.mode = "loop" if loop else "ab"
        cfg.lidar = lidar_preset(lidar, mount=cfg.lidar.mount)
        if gnss_outage:
            cfg.gnss.outage_length = parse_length(gnss_outage)
    except ValueError as exc:
        _fail(str(exc))
    res = _run(simulate_urban, out_dir=out, osm=osm, prior=prior, config=cfg, streets_osm=streets)
    _summary(res)


@app.command()
def track(
    out: Path = typer.Option(..., "-o", "--out", help="output folder"),
    layout: Path = typer.Option(..., "--layout", help="cone layout CSV (tag,x,y,direction,...)"),
    laps: int = typer.Option(2, "--laps", min=1),
    seed: int = typer.Option(0, "--seed"),
    config: Optional[Path] = typer.Option(None, "--config", help="YAML with TrackSimConfig fields"),
) -> None:
    """Laps of a Formula Student cone track: 2D and 3D LiDAR, camera cone patches, IMU, wheel, GNSS."""
    from .track import simulate_track

    cfg = _load(TrackSimConfig, config)
    cfg.seed = seed
    cfg.laps = laps
    res = _run(simulate_track, out_dir=out, layout=layout, config=cfg)
    _summary(res)
