"""One `graphloc optimise` run as a plain library call: a log in, a committed run folder out.

Why a module of its own: the command line and the fleet runner (``graphloc.fleet``, one Ray task per log)
must write the same folder from the same code, so the whole run lives here and both call
:func:`optimise_log`. Every refusal the command prints (a bad config, a log with no usable sensor, a ground
truth with no time overlap, an output folder it may not replace) is an :class:`OptimiseError` carrying that
one line; the command prints it and exits, the fleet records it as the log's reason. What the run says on
the way (mounts, rejections, the ATE) goes to the consoles the caller passes, so a worker can keep it.

Imports stay light at module level: the pipeline, gtsam and the readers are imported inside the calls.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterator, Optional

from rich.console import Console

if TYPE_CHECKING:  # hints only
    from .run_outputs import RunFolder

__all__ = ["OptimiseError", "optimise_log", "open_log", "kinds_in", "log_extrinsics", "parse_gt_datum",
           "read_reference"]


class OptimiseError(Exception):
    """A run refused or stopped with one clear line, its ``str`` (what ``graphloc optimise`` prints after ``error:``)."""


def _consoles(console: Optional[Console], err_console: Optional[Console]) -> tuple[Console, Console]:
    return console or Console(), err_console or Console(stderr=True)


def open_log(log: Path, cfg):
    """The log's reader with the config's format, options and topics."""
    from .io.source import open_source

    opts = dict(cfg.input.options)
    if cfg.input.topics.as_dict():
        opts["topics"] = cfg.input.topics.as_dict()
    return open_source(log, cfg.input.format, **opts)


def kinds_in(log: Path, cfg, head: int = 20000, geodetic: Optional[list] = None,
             frames: Optional[dict] = None, span: Optional[list] = None) -> set[str]:
    """Message kinds of a log from its first messages: cheap, and the log is then streamed, not held.
    ``geodetic``: a list that gets True appended when a geodetic GNSS fix (one that sets a datum) is among them;
    ``frames``: a dict that gets the frame id of each kind's first message that has one (its sensor's frame);
    ``span``: a list that gets the earliest and latest stamp among them (where the log starts, in time)."""
    from .types import GnssFix

    kinds: set[str] = set()
    for i, m in enumerate(open_log(log, cfg)):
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


def log_extrinsics(log: Path, cfg, sensors: list[str], frames: dict[str, str], src=None,
                   console: Optional[Console] = None, err_console: Optional[Console] = None):
    """Sensor mounts the config leaves open, from the log's /tf_static (``frames``: each kind's frame id, from
    :func:`kinds_in`); each one's source said on the console. ``src``: the log already open, else it is opened."""
    from .frontend.registry import apply_log_extrinsics

    console, err_console = _consoles(console, err_console)
    tf = (src if src is not None else open_log(log, cfg)).static_transforms()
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


def parse_gt_datum(text: Optional[str]):
    """--gt-datum LAT,LON,ALT as a Datum (None: none given); a bad one is an :class:`OptimiseError`."""
    if text is None:
        return None
    from .geo import Datum

    try:
        return Datum.parse(text)
    except ValueError as exc:
        raise OptimiseError(f"--gt-datum: {exc}") from None


def read_reference(gt: Path, gt_datum):
    """The reference trajectory with its datum: its own record, the simulator's manifest.json beside it, --gt-datum."""
    from .eval.frames import with_reference_datum
    from .io.trajectory_files import read_trajectory

    ref, _source = with_reference_datum(read_trajectory(gt), gt, gt_datum)
    return ref


#: metres added to the lidar's reach around the log's GNSS fixes when choosing tiles: canyon fixes can be off
#: by tens of metres, and a tile left out is a building the run cannot match
PRIOR_TILE_SLACK_M = 100.0


def load_run_prior(prior: Path, log: Path, cfg):
    """The building prior a run uses, and a note when it is a tiled prior (``priors.tiles``): then only the
    tiles within reach of the log's GNSS fixes are loaded (reach: the buildings frontend's search radius or
    range, whichever is larger, plus :data:`PRIOR_TILE_SLACK_M`); a log without fixes loads every tile."""
    import math

    import numpy as np

    from priors import load_prior
    from priors.tiles import TiledPrior, is_tiled_prior

    from .types import GnssFix

    if not is_tiled_prior(prior):
        return load_prior(prior), None
    tiled = TiledPrior(prior)
    ll = np.array([(m.lat, m.lon) for m in open_log(log, cfg) if isinstance(m, GnssFix)
                   and math.isfinite(m.lat) and math.isfinite(m.lon)], dtype=np.float64).reshape(-1, 2)
    if not len(ll):
        pr = tiled.load()
        return pr, f"no GNSS fix in the log: all {len(tiled.tiles)} tiles loaded"
    b = cfg.sensors.buildings
    reach = max(b.association.search_radius, b.scan.max_range) + PRIOR_TILE_SLACK_M
    pr = tiled.load_near(tiled.datum.to_enu(ll[:, 0], ll[:, 1])[:, :2], reach)
    pr.data.provenance["tile_ij"] = tiled.loaded
    return pr, (f"{len(tiled.loaded)} of {len(tiled.tiles)} tiles loaded ({len(pr)} footprints), those within "
                f"{reach:.0f} m of the log's {len(ll)} GNSS fixes")


def _streamed(src, prog, task) -> Iterator:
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


def optimise_log(log: Path, out: Path, *, config: Optional[Path] = None, prior: Optional[Path] = None,
                 sensors: Optional[str] = None, gt: Optional[Path] = None, gt_datum: Optional[str] = None,
                 overwrite: bool = False, console: Optional[Console] = None,
                 err_console: Optional[Console] = None, mcap: bool = False) -> dict[str, Any]:
    """``graphloc optimise LOG -o OUT``: read the inputs, stage the output folder, run, write, commit.

    Returns the run's summary (what summary.json holds). Raises :class:`OptimiseError` with the one line the
    command prints; the staging folder of a run that did not commit is always removed (an error, Ctrl-C)."""
    from .config import ConfigError, load_config
    from .core.rejections import LogReadError
    from .run_outputs import ATE_MAX_DT_S, OutputFolderError, RunFolder

    log, out = Path(log), Path(out)
    ref_datum = parse_gt_datum(gt_datum)
    try:
        cfg = load_config(config)
        geodetic: list = []
        frames: dict[str, str] = {}
        head_span: list = []
        present = kinds_in(log, cfg, geodetic=geodetic, frames=frames, span=head_span)
        reference = read_reference(gt, ref_datum) if gt is not None else None  # a bad file fails before the run
    except (ConfigError, LogReadError, ValueError) as exc:
        raise OptimiseError(str(exc)) from None
    if reference is not None and head_span and not _overlaps(head_span[0], float("inf"), reference, ATE_MAX_DT_S):
        raise OptimiseError(f"{gt}: no time overlap with {log}: the ground truth spans {_span(reference.timestamps)}, "
                            f"the log starts at {head_span[0]:.3f} s (both must be on one clock); nothing was run "
                            "or written")
    try:
        folder = RunFolder(out, overwrite)  # the inputs read, the output folder next: all before the run
    except OutputFolderError as exc:
        raise OptimiseError(str(exc)) from None
    try:
        return _optimise(log, out, folder, cfg, prior, sensors, gt, reference, present, geodetic, frames,
                         *_consoles(console, err_console), mcap=mcap)
    finally:  # an error, a refusal, Ctrl-C: the staging folder (and any parent made for it) goes
        folder.discard()


def _optimise(log: Path, out: Path, folder: RunFolder, cfg, prior: Optional[Path], sensors: Optional[str],
              gt: Optional[Path], reference, present: set[str], geodetic: list, frames: dict[str, str],
              console: Console, err_console: Console, mcap: bool = False) -> dict[str, Any]:
    """The run once its inputs are read and its output folder is staged: every check that can be made before
    the run is made before it; the folder is committed only when every file is written."""
    from .core.rejections import LogReadError
    from .frontend.registry import SENSOR_KINDS, SENSOR_NAMES, with_prior_lines
    from .pipeline import OfflinePipeline
    from .run_outputs import ATE_MAX_DT_S, write_run_outputs

    wanted = [s.strip() for s in sensors.split(",")] if sensors else list(cfg.sensors.default)
    unknown = [s for s in wanted if s not in SENSOR_NAMES]
    if unknown:
        raise OptimiseError(f"unknown sensor(s) {', '.join(unknown)}; known: {', '.join(SENSOR_NAMES)}")
    missing = [s for s in wanted if not set(SENSOR_KINDS[s]) & present]
    if sensors and missing:
        err_console.print(f"[yellow]warning:[/] the log has no messages for {', '.join(missing)}")
    use = [s for s in wanted if set(SENSOR_KINDS[s]) & present]
    if not sensors and "raw_gnss" in use and "gnss" in use:
        # raw pseudoranges and the receiver's own fixes are one sensor twice: the raw path weighs each
        # satellite (and drops the blocked ones), so it is the default; `--sensors ...,gnss` keeps the fixes
        use.remove("gnss")
        console.print("GNSS: raw pseudoranges and Doppler (raw_gnss) in place of the receiver's fixes")
    if not use:
        raise OptimiseError(f"{log}: no usable sensor messages (log has {', '.join(sorted(present)) or 'nothing'})")
    try:
        cfg, mounts = log_extrinsics(log, cfg, use, frames, console=console, err_console=err_console)
    except LogReadError as exc:
        raise OptimiseError(str(exc)) from None
    datum = None
    buildings = []
    tiles_note = None
    if prior is not None:
        try:
            pr, tiles_note = load_run_prior(prior, log, cfg)
            datum = pr.datum
            buildings = pr.outline_rings()
        except Exception as exc:  # a bad prior file is a clear error, not a traceback
            raise OptimiseError(f"{prior}: cannot load prior ({exc})") from None
        if tiles_note is not None:
            console.print(f"prior {prior}: {tiles_note}", highlight=False)
    if reference is not None and reference.datum is None and (prior is not None or ("gnss" in use and geodetic)):
        raise OptimiseError(f"{gt}: records no datum (no datum comment or sidecar, no manifest.json beside it), and "
                            "this run will be in ENU at a datum (the prior's or its first GNSS fix's): give "
                            "--gt-datum LAT,LON,ALT")
    try:
        if prior is not None:
            use = with_prior_lines(use, cfg)
        pipe = OfflinePipeline(cfg, use, datum=datum)
        if prior is not None:
            pipe.ctx.prior = pr
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        src = open_log(log, cfg)
        with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed} messages"),
                      TimeElapsedColumn(), console=err_console, transient=True) as prog:
            task = prog.add_task(f"fusing {', '.join(use)} from {log.name}", total=None)
            result = pipe.run(_streamed(src, prog, task))
    except (ValueError, LogReadError) as exc:
        raise OptimiseError(str(exc)) from None
    if reference is not None:
        times = result.dense_trajectory().timestamps
        if not len(times) or not _overlaps(float(times.min()), float(times.max()), reference, ATE_MAX_DT_S):
            raise OptimiseError(f"{gt}: no time overlap with the run: its poses span {_span(times)}, the ground "
                                f"truth {_span(reference.timestamps)} (both must be on one clock); nothing written")
    extra = {"log": str(log), "sensors": use, "extrinsics": mounts,
             "reader": {"counts": dict(src.counts), "rejected": dict(src.rejections.counts)}}
    if tiles_note is not None:
        extra["prior_tiles"] = {"loaded": [list(t) for t in pr.data.provenance.get("tile_ij", [])], "note": tiles_note}
    if hasattr(src, "read_report"):  # a damaged bag: the chunks skipped, what they held, when
        extra["reader"]["damage"] = src.read_report()
    header = ("graphloc optimise: the resolved config of this run, every field (defaults and 'auto' choices as the\n"
              f"run made them; sensors.default = the sensors it fused). Repeat it with\n"
              f"  graphloc optimise {log} -c config.yaml{f' --prior {prior}' if prior is not None else ''} -o OUT\n"
              "(the log and a --prior are not part of a config)")
    kw = dict(extra=extra, buildings=buildings, config=pipe.cfg, sensors=use, config_header=header, folder=folder,
              mcap=mcap)
    from .eval.frames import FrameError

    try:
        summary = write_run_outputs(result, out, reference=reference, **kw)
    except FrameError as exc:  # the ground truth cannot be related to the run's frame: the run is still written
        write_run_outputs(result, out, **kw)
        folder.commit()
        raise OptimiseError(f"{exc} (outputs in {out}/ written without the ATE)") from None
    except ValueError as exc:  # e.g. too few poses paired in time with the ground truth: checked before writing
        raise OptimiseError(f"{gt}: {exc}; nothing written") from None
    folder.commit()
    _print_outcome(summary, src, use, out, console, err_console)
    return summary


def _print_outcome(summary: dict[str, Any], src, use: list[str], out: Path, console: Console,
                   err_console: Console) -> None:
    """What the command prints after a committed run: keyframes, rejections, damage, config caveats, the ATE."""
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
