"""The `graphloc` command line: thin wrappers over library calls (every result is also a Python call)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Optional

import typer
from rich.console import Console
from rich.table import Table

if TYPE_CHECKING:  # the run's folder type, for hints only: the library is imported inside the commands
    from .run_outputs import RunFolder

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
    if text is None:
        return None
    from .geo import Datum

    try:
        return Datum.parse(text)
    except ValueError as exc:
        _fail(f"--gt-datum: {exc}")


def _read_reference(gt: Path, gt_datum):
    """The reference trajectory with its datum: its own record, the simulator's manifest.json beside it, --gt-datum."""
    from .eval.frames import with_reference_datum
    from .io.trajectory_files import read_trajectory

    ref, _source = with_reference_datum(read_trajectory(gt), gt, gt_datum)
    return ref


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

    if align not in ("se3", "sim3", "none"):
        _fail(f"--align must be se3, sim3 or none, not {align!r}")
    datum = _gt_datum(gt_datum)
    try:
        estimate = load_estimate(est)
        if gt.suffix == ".relations":
            res = evaluate_relations(estimate, gt)
            _print_relations(res)
        else:
            reference = _read_reference(gt, datum)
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


def _open_log(log: Path, cfg):
    from .io.source import open_source

    opts = dict(cfg.input.options)
    if cfg.input.topics.as_dict():
        opts["topics"] = cfg.input.topics.as_dict()
    return open_source(log, cfg.input.format, **opts)


def _kinds_in(log: Path, cfg, head: int = 20000, geodetic: Optional[list] = None,
              frames: Optional[dict] = None, span: Optional[list] = None) -> set[str]:
    """Message kinds of a log from its first messages: cheap, and the log is then streamed, not held.
    ``geodetic``: a list that gets True appended when a geodetic GNSS fix (one that sets a datum) is among them;
    ``frames``: a dict that gets the frame id of each kind's first message that has one (its sensor's frame);
    ``span``: a list that gets the earliest and latest stamp among them (where the log starts, in time)."""
    from .types import GnssFix

    kinds: set[str] = set()
    for i, m in enumerate(_open_log(log, cfg)):
        kinds.add(m.kind)
        if span is not None:
            span[:] = [m.t, m.t] if not span else [min(span[0], m.t), max(span[1], m.t)]
        if frames is not None and m.frame_id and m.kind not in frames:
            frames[m.kind] = m.frame_id.strip("/")
        if geodetic is not None and not geodetic and isinstance(m, GnssFix):
            geodetic.append(True)
        if i >= head:
            break
    return kinds


def _log_extrinsics(log: Path, cfg, sensors: list[str], frames: dict[str, str], src=None):
    """Sensor mounts the config leaves open, from the log's /tf_static (``frames``: each kind's frame id, from
    ``_kinds_in``); each one's source said on the console. ``src``: the log already open, else it is opened."""
    from .frontend.registry import apply_log_extrinsics

    tf = (src if src is not None else _open_log(log, cfg)).static_transforms()
    cfg, mounts = apply_log_extrinsics(cfg, sensors, frames, tf)
    for c in (tf.conflicts if tf is not None else []):
        err_console.print(f"[yellow]warning:[/] {log.name} /tf_static: {c}", highlight=False)
    for name, m in mounts.items():
        if m["source"].startswith("log"):
            console.print(f"{name} mount from {m['source']}: {m['base_frame']}_T_{m['frame']} xyz "
                          f"{', '.join(f'{v:.3f}' for v in m['xyz'])} m", highlight=False)
        elif m["source"] == "default":
            err_console.print(f"[yellow]warning:[/] {name} mount: {m['why']} and none in the config; using the "
                              f"default {m['value']} (set sensors.{name} in -c)", highlight=False)
    return cfg, mounts


def _streamed(src, prog, task):
    for i, m in enumerate(src):
        if i % 1000 == 0:
            prog.update(task, completed=i)
        yield m


def _span(times) -> str:
    return f"{times[0]:.3f} .. {times[-1]:.3f} s" if len(times) else "no poses"


def _overlaps(t0: float, t1: float, ref, slack: float) -> bool:
    """Whether [t0, t1] and the reference's time span meet (within ``slack``: the ATE's pairing tolerance)."""
    r = ref.timestamps
    return bool(len(r)) and t0 <= float(r.max()) + slack and t1 >= float(r.min()) - slack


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
) -> None:
    """Batch fusion of a whole log into one optimised trajectory, with report and rejections."""
    from .config import ConfigError, load_config
    from .core.rejections import LogReadError
    from .run_outputs import ATE_MAX_DT_S, OutputFolderError, RunFolder

    ref_datum = _gt_datum(gt_datum)
    try:
        cfg = load_config(config)
        geodetic: list = []
        frames: dict[str, str] = {}
        head_span: list = []
        present = _kinds_in(log, cfg, geodetic=geodetic, frames=frames, span=head_span)
        reference = _read_reference(gt, ref_datum) if gt is not None else None  # a bad file fails before the run
    except (ConfigError, LogReadError, ValueError) as exc:
        _fail(str(exc))
    if reference is not None and head_span and not _overlaps(head_span[0], float("inf"), reference, ATE_MAX_DT_S):
        _fail(f"{gt}: no time overlap with {log}: the ground truth spans {_span(reference.timestamps)}, the log starts "
              f"at {head_span[0]:.3f} s (both must be on one clock); nothing was run or written")
    try:
        folder = RunFolder(out, overwrite)  # the inputs read, the output folder next: all before the run
    except OutputFolderError as exc:
        _fail(str(exc))
    try:
        _optimise(log, out, folder, cfg, prior, sensors, gt, reference, present, geodetic, frames, head_span)
    finally:  # an error, a refusal, Ctrl-C: the staging folder (and any parent made for it) goes
        folder.discard()


def _optimise(log: Path, out: Path, folder: RunFolder, cfg, prior: Optional[Path], sensors: Optional[str], gt: Optional[Path],
              reference, present: set[str], geodetic: list, frames: dict[str, str], head_span: list) -> None:
    """``graphloc optimise`` once its inputs are read and its output folder is staged: every check that can be
    made before the run is made before it; the folder is committed only when every file is written."""
    from .core.rejections import LogReadError
    from .frontend.registry import SENSOR_KINDS, SENSOR_NAMES, with_prior_lines
    from .pipeline import OfflinePipeline
    from .run_outputs import ATE_MAX_DT_S, write_run_outputs

    wanted = [s.strip() for s in sensors.split(",")] if sensors else list(cfg.sensors.default)
    unknown = [s for s in wanted if s not in SENSOR_NAMES]
    if unknown:
        _fail(f"unknown sensor(s) {', '.join(unknown)}; known: {', '.join(SENSOR_NAMES)}")
    missing = [s for s in wanted if not set(SENSOR_KINDS[s]) & present]
    if sensors and missing:
        err_console.print(f"[yellow]warning:[/] the log has no messages for {', '.join(missing)}")
    use = [s for s in wanted if set(SENSOR_KINDS[s]) & present]
    if not use:
        _fail(f"{log}: no usable sensor messages (log has {', '.join(sorted(present)) or 'nothing'})")
    try:
        cfg, mounts = _log_extrinsics(log, cfg, use, frames)
    except LogReadError as exc:
        _fail(str(exc))
    datum = None
    buildings = []
    if prior is not None:
        try:
            from priors import load_prior

            pr = load_prior(prior)
            datum = pr.datum
            buildings = pr.outline_rings()
        except Exception as exc:  # a bad prior file is a clear error, not a traceback
            _fail(f"{prior}: cannot load prior ({exc})")
    if reference is not None and reference.datum is None and (prior is not None or ("gnss" in use and geodetic)):
        _fail(f"{gt}: records no datum (no datum comment or sidecar, no manifest.json beside it), and this run "
              "will be in ENU at a datum (the prior's or its first GNSS fix's): give --gt-datum LAT,LON,ALT")
    try:
        if prior is not None:
            use = with_prior_lines(use, cfg)
        pipe = OfflinePipeline(cfg, use, datum=datum)
        if prior is not None:
            pipe.ctx.prior = pr
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        src = _open_log(log, cfg)
        with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed} messages"),
                      TimeElapsedColumn(), console=err_console, transient=True) as prog:
            task = prog.add_task(f"fusing {', '.join(use)} from {log.name}", total=None)
            result = pipe.run(_streamed(src, prog, task))
    except (ValueError, LogReadError) as exc:
        _fail(str(exc))
    if reference is not None:
        times = result.dense_trajectory().timestamps
        if not len(times) or not _overlaps(float(times.min()), float(times.max()), reference, ATE_MAX_DT_S):
            _fail(f"{gt}: no time overlap with the run: its poses span {_span(times)}, the ground truth "
                  f"{_span(reference.timestamps)} (both must be on one clock); nothing written")
    extra = {"log": str(log), "sensors": use, "extrinsics": mounts,
             "reader": {"counts": dict(src.counts), "rejected": dict(src.rejections.counts)}}
    if hasattr(src, "read_report"):  # a damaged bag: the chunks skipped, what they held, when
        extra["reader"]["damage"] = src.read_report()
    header = ("graphloc optimise: the resolved config of this run, every field (defaults and 'auto' choices as the\n"
              f"run made them; sensors.default = the sensors it fused). Repeat it with\n"
              f"  graphloc optimise {log} -c config.yaml{f' --prior {prior}' if prior is not None else ''} -o OUT\n"
              "(the log and a --prior are not part of a config)")
    kw = dict(extra=extra, buildings=buildings, config=pipe.cfg, sensors=use, config_header=header, folder=folder)
    from .eval.frames import FrameError

    try:
        summary = write_run_outputs(result, out, reference=reference, **kw)
    except FrameError as exc:  # the ground truth cannot be related to the run's frame: the run is still written
        write_run_outputs(result, out, **kw)
        folder.commit()
        _fail(f"{exc} (outputs in {out}/ written without the ATE)")
    except ValueError as exc:  # e.g. too few poses paired in time with the ground truth: checked before writing
        _fail(f"{gt}: {exc}; nothing written")
    folder.commit()
    fp = summary["final_position_enu"]
    console.print(f"{summary['n_keyframes']} keyframes ({summary['n_poses']} poses in trajectory.tum), "
                  f"final position ({fp[0]:.3f}, {fp[1]:.3f}, {fp[2]:.3f}) m")
    for source, reasons in summary["rejected"].items():
        for reason, n in reasons.items():
            console.print(f"  rejected {source}: {reason} x{n}")
    for reason, n in src.rejections.counts.items():
        console.print(f"  rejected reader: {reason} x{n}")
    for a, b in getattr(src, "lost_time_ranges", []):
        err_console.print(f"[yellow]warning:[/] log damaged: messages received {a:.3f}..{b:.3f} s (bag clock) "
                          f"were lost; the run reads on past them")
    lost = [f for f in summary.get("config_not_round_tripped", [])
            if not f.startswith("sensors.") or f.split(".")[1] in use or f.split(".")[1] == "default"]
    if lost:
        err_console.print(f"[yellow]warning:[/] config.yaml cannot hold {', '.join(lost)} as this run had it: "
                          "a run from it may differ", highlight=False)
    if "ate" in summary:
        from .eval.evaluate import ate_lines

        for label, value in ate_lines(summary["ate"]):
            console.print(f"{label}: {value}" if not label.startswith("  ") else f"  {label.strip()}: {value}",
                          highlight=False)
        if summary["ate"]["frames"]["estimate_re_expressed_in_reference_datum"]:
            console.print("  (the trajectory re-expressed in the ground truth's datum before comparing)", highlight=False)
        elif summary["ate"]["frames"]["reason"]:
            console.print(f"  ({summary['ate']['frames']['reason']})", highlight=False)
    console.print(f"outputs in {out}/ (trajectory.tum at every scan, keyframes.tum, trajectory.kitti, config.yaml, "
                  "summary.json, report.html)")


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
