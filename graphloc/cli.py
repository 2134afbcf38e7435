"""The `graphloc` command line: thin wrappers over library calls (every result is also a Python call)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console
from rich.table import Table

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  help="Factor-graph localization with OpenStreetMap building priors.")
console = Console()

from .sim.cli import app as _simulate_app  # noqa: E402  (a light sub-app: heavy imports stay inside commands)

app.add_typer(_simulate_app, name="simulate", help="simulated drives with ground truth: urban (OSM) and cone track")

from .online.cli import app as _online_app  # noqa: E402  (serve, replay)

app.registered_commands += _online_app.registered_commands
err_console = Console(stderr=True)


def _fail(msg: str, code: int = 2) -> None:
    err_console.print(f"[bold red]error:[/] {msg}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def _fmt(v: Optional[float], unit: str = "", nd: int = 4) -> str:
    return "-" if v is None else f"{v:.{nd}f}{unit}"


def _print_eval(res: dict) -> None:
    from .eval.evaluate import ate_lines

    t = Table(title="Trajectory error", show_header=True, header_style="bold")
    t.add_column("metric", no_wrap=True)
    t.add_column("value", justify="right")
    for label, value in ate_lines(res["ate"]):
        t.add_row(label, value)
    ate = res["ate_m"]
    name = {"none": "absolute", "se3": "SE3-aligned", "sim3": "Sim3-aligned"}[res["align"]]
    t.add_row(f"ATE {name} mean / median / max", f"{ate['mean']:.4f} / {ate['median']:.4f} / {ate['max']:.4f} m")
    rp = res["rpe"]
    t.add_row(f"RPE ({rp['delta']:g} {rp['unit']}) trans RMSE", _fmt(rp["translation_m"]["rmse"], " m"))
    t.add_row("RPE rot RMSE", _fmt(rp["rotation_deg"]["rmse"], " deg"))
    for key, name in (("kitti_relative", "KITTI rel. error 100-800 m"), ("rit_relative", "RIT rel. error 100-3000 m")):
        k = res.get(key)
        if k:
            t.add_row(name, f"{k['translation_pct']:.3f} %  {k['rotation_deg_per_m']:.5f} deg/m  ({k['n_segments']} seg.)")
        else:
            t.add_row(name, f"- (route {res['reference_length_m']:.0f} m too short)")
    nn = res["ordered_nn_m"]
    t.add_row("ordered NN distance mean / RMSE", f"{nn['mean']:.4f} / {nn['rmse']:.4f} m")
    t.add_row("poses matched", f"{res['n_matched']} of {res['n_est']} est, {res['n_ref']} ref")
    console.print(t)
    fr = res["ate"]["frames"]
    if fr["estimate_re_expressed_in_reference_datum"]:
        console.print("estimate re-expressed in the reference's datum (its ENU frame) before comparing", highlight=False)
    elif fr["reason"]:
        console.print(fr["reason"], highlight=False)


def _gt_datum(text: Optional[str]):
    """--gt-datum LAT,LON,ALT as a Datum (a bad one is a one-line error)."""
    from .optimise_run import OptimiseError, parse_gt_datum

    try:
        return parse_gt_datum(text)
    except OptimiseError as exc:
        _fail(str(exc))


def _print_relations(res: dict) -> None:
    t = Table(title=f"Relation error (Kuemmerle et al. 2009), {res['n_used']} relations", header_style="bold")
    t.add_column("error")
    t.add_column("mean ± std", justify="right")
    ta, ra, ts, rs = res["translation_abs"], res["rotation_abs_deg"], res["translation_sq"], res["rotation_sq_deg2"]
    t.add_row("translation |e|", f"{ta['mean']:.4f} ± {ta['std']:.4f} m")
    t.add_row("rotation |e|", f"{ra['mean']:.4f} ± {ra['std']:.4f} deg")
    t.add_row("translation e²", f"{ts['mean']:.4f} ± {ts['std']:.4f} m²")
    t.add_row("rotation e²", f"{rs['mean']:.4f} ± {rs['std']:.4f} deg²")
    if res["n_missing"]:
        t.add_row("relations without a pose", str(res["n_missing"]))
    console.print(t)


@app.command("eval")
def eval_cmd(
    est: Path = typer.Argument(..., help="estimate: TUM/KITTI/CSV/GeoJSON trajectory, or a log (its odometry track)"),
    gt: Path = typer.Argument(..., help="reference trajectory file, or a Kuemmerle .relations file"),
    align: str = typer.Option("se3", help="se3 | sim3 | none: the figure under ate_m, the plot's and the ordered NN's "
                              "(the absolute and SE3-aligned ATE are always both reported)"),
    gt_datum: Optional[str] = typer.Option(None, "--gt-datum", help="LAT,LON,ALT of the reference's local ENU frame, "
                                           "when neither its file nor a manifest.json beside it records one"),
    max_dt: float = typer.Option(0.01, help="time tolerance pairing estimate and reference poses [s]"),
    rpe_delta: float = typer.Option(1.0, help="RPE pair spacing"),
    rpe_unit: str = typer.Option("frames", help="frames | m"),
    plot: Optional[Path] = typer.Option(None, help="write a PNG of the route coloured by error"),
    json_out: Optional[Path] = typer.Option(None, "--json", help="write every figure as JSON"),
) -> None:
    """ATE (absolute and SE3-aligned), RPE, KITTI and RIT relative errors, the ordered-NN distance; or the relation error."""
    from .core.rejections import LogReadError
    from .eval.evaluate import evaluate, evaluate_relations, load_estimate
    from .optimise_run import read_reference

    if align not in ("se3", "sim3", "none"):
        _fail(f"--align must be se3, sim3 or none, not {align!r}")
    datum = _gt_datum(gt_datum)
    try:
        estimate = load_estimate(est)
        if gt.suffix == ".relations":
            res = evaluate_relations(estimate, gt)
            _print_relations(res)
        else:
            reference = read_reference(gt, datum)
            res = evaluate(estimate, reference, align=align, max_dt=max_dt, rpe_delta=rpe_delta, rpe_unit=rpe_unit)
            _print_eval(res)
            if plot is not None:
                from .eval import metrics as M
                from .eval.frames import relate
                from .eval.overlap import in_time_order
                from .eval.plots import plot_error_map

                e_ok, r_ok = in_time_order(estimate)[0], in_time_order(reference)[0]  # the poses evaluate compared
                a = M.ate(relate(e_ok, r_ok)[0], r_ok, align=align, max_dt=max_dt)
                name = {"none": "absolute", "se3": "SE3-aligned", "sim3": "Sim3-aligned"}[align]
                plot_error_map(a.aligned, a.reference, a.errors, plot, title=f"{est.name} vs {gt.name} ({name})")
                console.print(f"plot: {plot}")
    except (LogReadError, ValueError) as exc:
        _fail(str(exc))
    if json_out is not None:
        json_out.parent.mkdir(parents=True, exist_ok=True)
        json_out.write_text(json.dumps(res, indent=2))
        console.print(f"json: {json_out}")


@app.command("info")
def info_cmd(log: Path = typer.Argument(..., help="a sensor log: rosbag/MCAP, KITTI raw drive, CARMEN .clf, NMEA")) -> None:
    """Read a whole log: messages by kind, time span, and every rejected record with its reason."""
    from rich.progress import Progress

    from .core.rejections import LogReadError
    from .io.source import open_source

    try:
        src = open_source(log)
        src.name_every_rejection()  # as info promises: every rejected record with its reason
        t0 = t1 = None
        frames: dict[str, str] = {}
        with Progress(transient=True, console=err_console) as prog:
            task = prog.add_task(f"reading {log.name}", total=None)
            for i, msg in enumerate(src):
                t0 = msg.t if t0 is None else min(t0, msg.t)
                t1 = msg.t if t1 is None else max(t1, msg.t)
                if msg.frame_id and msg.kind not in frames:
                    frames[msg.kind] = msg.frame_id.strip("/")
                if i % 2000 == 0:
                    prog.update(task, completed=i)
    except LogReadError as exc:
        _fail(str(exc))
    rej = src.rejections
    t = Table(title=f"{log.name} ({src.name} reader, clock: {src.clock})", header_style="bold")
    t.add_column("kind")
    t.add_column("messages", justify="right")
    for kind, n in sorted(src.counts.items()):
        t.add_row(kind, str(n))
    for reason, n in sorted(rej.counts.items()):
        t.add_row(f"[yellow]rejected: {reason}[/]", str(n))
    console.print(t)
    if t0 is not None:
        console.print(f"time span {t0:.3f} .. {t1:.3f} s ({t1 - t0:.1f} s)")
    if rej.counts:
        console.print(f"rejected records ({rej.total()}), each with its reason:", highlight=False)
    for reason, n in sorted(rej.counts.items()):
        where = rej.examples.get(reason, [])
        for w in where:
            console.print(f"  {reason}: {w}", highlight=False, soft_wrap=True)
        if len(where) != n:  # a reader that counts per item (beams, points) names the record that held them
            console.print(f"  {reason}: {n} counted, {len(where)} record(s) named"
                          f"{' (the reader names none)' if not where else ''}", highlight=False)
    _print_topics_and_mounts(log, src, frames)


def _print_topics_and_mounts(log: Path, src, frames: dict[str, str]) -> None:
    """Which topic feeds which sensor, the log's /tf_static tree, and the mount each default frontend would use."""
    from .config import GraphlocConfig
    from .frontend.registry import SENSOR_KINDS

    used = getattr(src, "topics_used", None)
    if used:
        console.print("topics: " + ", ".join(f"{k} <- {t}" + (f" (frame {frames[k]})" if k in frames else "")
                                             for k, t in sorted(used.items())), highlight=False)
    for note in getattr(src, "notes", []):
        console.print(f"  {note}", highlight=False)
    tf = src.static_transforms()
    if tf is not None and len(tf):
        console.print(f"/tf_static ({len(tf)} transforms):", highlight=False)
        for child, (parent, T) in sorted(tf.parent.items()):
            console.print(f"  {parent} -> {child}: xyz {', '.join(f'{v:.3f}' for v in T[:3, 3])} m", highlight=False)
    cfg = GraphlocConfig()
    use = [s for s in cfg.sensors.default if set(SENSOR_KINDS[s]) & set(src.counts)]
    if use:
        _log_extrinsics(log, cfg, use, frames, src)  # prints each mount's source (log, config or a default, warned)


def _log_extrinsics(log: Path, cfg, sensors: list[str], frames: dict[str, str], src=None):
    """Sensor mounts the config leaves open, from the log's /tf_static, each one's source said on this console
    (:func:`graphloc.optimise_run.log_extrinsics`)."""
    from .optimise_run import log_extrinsics

    return log_extrinsics(log, cfg, sensors, frames, src, console=console, err_console=err_console)


@app.command("optimise")
def optimise_cmd(
    log: Path = typer.Argument(..., help="sensor log: rosbag/MCAP, KITTI raw, CARMEN, NMEA"),
    out: Path = typer.Option(Path("out/optimise"), "-o", "--out",
                             help="output folder, written whole: the run writes a fresh hidden sibling and swaps it "
                                  "in at the end, so no file of an earlier run survives and a failed run leaves "
                                  "nothing; a file is refused, and so is a non-empty folder that is not an earlier "
                                  "graphloc run (no summary.json of one) unless --overwrite"),
    overwrite: bool = typer.Option(False, "--overwrite", help="let -o replace a non-empty folder that is not an "
                                   "earlier graphloc run (its contents are removed)"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML config (see data/configs/)"),
    prior: Optional[Path] = typer.Option(None, "--prior", help="building prior file (graphloc-prior ingest)"),
    sensors: Optional[str] = typer.Option(None, help="comma list of odom,imu,gnss (default: all the log has)"),
    gt: Optional[Path] = typer.Option(None, "--gt", help="ground-truth trajectory: adds the absolute and the "
                                      "SE3-aligned ATE to the console, summary.json and report.html; one with no "
                                      "time overlap with the log is refused (before the run when the log starts "
                                      "after it ends, else before anything is written)"),
    gt_datum: Optional[str] = typer.Option(None, "--gt-datum", help="LAT,LON,ALT of the ground truth's local ENU "
                                           "frame, when neither its file nor a manifest.json beside it records one"),
    mcap: bool = typer.Option(False, "--mcap", help="also write results.mcap (Foxglove schemas: poses, fixes, map, "
                              "building lines, cones; opens with docs/foxglove_layout.json)"),
) -> None:
    """Batch fusion of a whole log into one optimised trajectory, with report and rejections."""
    from .optimise_run import OptimiseError, optimise_log

    try:
        optimise_log(log, out, config=config, prior=prior, sensors=sensors, gt=gt, gt_datum=gt_datum,
                     overwrite=overwrite, console=console, err_console=err_console, mcap=mcap)
    except OptimiseError as exc:
        _fail(str(exc))


@app.command("optimise-many")
def optimise_many_cmd(
    logs: list[Path] = typer.Argument(..., help="sensor logs (files or folders), each run as `graphloc optimise`"),
    out: Path = typer.Option(..., "-o", "--out", help="fleet folder: OUT/<log name>/ per log (the log's name up "
                             "to its first dot; clashing names get their parent folders prefixed), fleet.json "
                             "(the resume ledger), fleet.csv and fleet.html"),
    config: Optional[Path] = typer.Option(None, "--config", "-c", help="YAML config for every log"),
    config_for: list[str] = typer.Option([], "--config-for", help="PATTERN=CONFIG.yaml: logs whose path matches "
                                         "the fnmatch PATTERN use CONFIG (first match wins; repeatable)"),
    prior: Optional[Path] = typer.Option(None, "--prior", help="building prior file for every log"),
    sensors: Optional[str] = typer.Option(None, help="comma list, as for optimise (default: all each log has)"),
    gt_beside: Optional[str] = typer.Option(None, "--gt-beside", help="a ground-truth file name looked for in each "
                                            "log's own folder (e.g. ground_truth.tum): the ATE where it exists"),
    gt_datum: Optional[str] = typer.Option(None, "--gt-datum", help="LAT,LON,ALT of those ground truths' frame"),
    address: Optional[str] = typer.Option(None, "--address", help="an existing Ray cluster (ray://host:10001 or "
                                          "auto); default: a local Ray started for this command and shut down after"),
    cpus_per_log: float = typer.Option(1.0, "--cpus-per-log", help="CPUs Ray reserves for each log's task"),
    local_cpus: Optional[int] = typer.Option(None, "--local-cpus", help="CPUs of the local Ray (default: all)"),
) -> None:
    """Many logs on Ray, one task each; a rerun skips logs already done from the same inputs and config."""
    from .fleet import FleetError, run_fleet

    try:
        res = run_fleet(logs, out, config=config, config_for=config_for, prior=prior, sensors=sensors,
                        gt_beside=gt_beside, gt_datum=gt_datum, address=address, cpus_per_log=cpus_per_log,
                        num_cpus=local_cpus, console=err_console)
    except FleetError as exc:
        _fail(str(exc))
    for e in res.entries:
        if e["status"] == "failed":
            err_console.print(f"[red]failed[/] {e['name']}: {e['reason']}", highlight=False, soft_wrap=True)
    console.print(f"{res.count('ok')} run, {res.count('skipped')} skipped, {res.count('failed')} failed in "
                  f"{res.wall_s:.1f} s (Ray start {res.ray_init_s:.1f} s); {res.files['csv']}, {res.files['html']}",
                  highlight=False)
    if res.count("failed"):
        raise typer.Exit(1)


@app.command("building-table")
def building_table_cmd(
    runs: list[Path] = typer.Argument(..., help="run folders of `graphloc optimise --prior` (or their "
                                      "building_shifts.json files), over one area"),
    prior: Path = typer.Option(..., "--prior", help="the prior whose outlines the table draws (buildings are "
                               "matched by OSM id)"),
    out: Path = typer.Option(..., "-o", "--out", help="folder for building_corrections.geojson and .csv"),
    min_share: float = typer.Option(0.1, "--min-share", help="an axis counts as observed when this share of the "
                                    "observations constrains it"),
    max_spread: float = typer.Option(0.5, "--max-spread", help="an axis is consistent when two runs or more agree "
                                     "on it within this, m (default: the line factor's building sigma)"),
) -> None:
    """How far each building's outline is off, pooled over runs: a correction table for a mapper to review."""
    from .fleet.building_table import BuildingTableError, prior_for_table, write_correction_table

    if not 0.0 < min_share <= 0.5:
        _fail(f"--min-share must be in (0, 0.5], got {min_share}")
    try:
        res = write_correction_table(out, runs, prior_for_table(prior), min_share, max_spread)
    except (BuildingTableError, OSError, ValueError) as exc:  # LogReadError is a ValueError
        _fail(str(exc))
    seen2 = sum(1 for e in res["entries"] if e["runs"] >= 2)
    cons = sum(1 for e in res["entries"] if any(a["consistent"] for a in e["relative"]["axes"]))
    console.print(f"{len(res['entries'])} buildings from {res['runs']} runs ({seen2} seen by two or more, {cons} "
                  f"with a consistent axis); {res['geojson']}, {res['csv']}", highlight=False)


@app.command("demo")
def demo_cmd(out: Path = typer.Option(Path("out/demo"), "-o", "--out", help="output folder")) -> None:
    """The whole chain on the bundled samples in data/, no network."""
    from .demo import run_demo

    try:
        run_demo(out, console)
    except Exception as exc:  # the demo must end with a message, not a traceback
        _fail(f"demo failed: {exc}", code=1)


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    sys.exit(app())
