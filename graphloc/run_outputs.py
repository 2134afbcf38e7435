"""Everything `graphloc optimise` leaves in its output folder, written from a PipelineResult.

- ``trajectory.tum`` / ``.kitti`` / ``.geojson``: a pose for every LiDAR scan (every odometry message when
  there is no LiDAR; the keyframes when neither: ``PipelineResult.dense_trajectory``), with its datum;
- ``keyframes.tum``: the graph's keyframe poses alone;
- ``config.yaml``: the resolved config the run used, every field (``-c`` it to repeat the run);
- ``summary.json`` and ``report.html``; with a reference, the absolute and the SE3-aligned ATE;
- ``results.mcap`` when asked (``mcap=True``): the same run with Foxglove's schemas (``io/mcap_results.py``).

A run owns its folder (:class:`RunFolder`): everything is written into a fresh hidden sibling and swapped in
whole at the end, so no file of an earlier run survives beside the new one (an odometry-frame
``trajectory.kitti`` next to the last run's ``trajectory.geojson`` would read back as georeferenced), and a
run that fails leaves the folder as it was. A non-empty folder that is not an earlier graphloc run (no
``summary.json`` of ours) is refused unless ``overwrite``: replacing it whole would delete someone's files.
"""

from __future__ import annotations

import ctypes
import errno
import json
import os
import shutil
import tempfile
from pathlib import Path
from types import TracebackType
from typing import Any, Optional, Sequence

import numpy as np

from .eval.evaluate import ate_figures, ate_lines, error_series, public
from .eval.frames import express_in
from .eval.report import factor_residuals, residual_rms_per_dof, write_report
from .io.trajectory_files import write_trajectory
from .types import Trajectory

__all__ = ["ATE_MAX_DT_S", "OutputFolderError", "RunFolder", "check_output_folder", "config_yaml",
           "is_run_folder", "write_config", "write_run_outputs"]

ATE_MAX_DT_S = 0.05  # pairing a pose with the nearest reference pose (the simulator's ground truth is 200 Hz)

_AT_FDCWD, _RENAME_EXCHANGE = -100, 2  # <fcntl.h>, <linux/fs.h>


class OutputFolderError(ValueError):
    """The output folder cannot be this run's: a file, not writable, or someone else's files (the message says)."""


def is_run_folder(folder: Path) -> bool:
    """Whether ``folder`` holds an earlier graphloc run: a ``summary.json`` that is a JSON object with the
    ``files`` entry ``write_run_outputs`` records. Why this test: it is what every run, old or new, has left."""
    try:
        data = json.loads((Path(folder) / "summary.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and isinstance(data.get("files"), dict)


def check_output_folder(out: Path, overwrite: bool = False) -> Path:
    """The absolute folder a run may replace, or an :class:`OutputFolderError` saying why it may not.

    Refused: an existing file (not a folder); a non-empty folder that is not an earlier graphloc run, unless
    ``overwrite`` (the run then replaces its contents). Writability is tested by :class:`RunFolder` itself, by
    creating its staging folder: permission bits do not tell (root ignores them, an immutable folder ignores root).
    """
    target = Path(os.path.abspath(out))
    if target.is_symlink() and target.resolve().is_dir():
        target = target.resolve()  # the run replaces the folder the link points to, the link stays
    if target.exists() and not target.is_dir():
        raise OutputFolderError(f"{out}: exists and is a file, not a folder (-o takes an output folder)")
    if target.is_dir() and not overwrite and any(target.iterdir()) and not is_run_folder(target):
        raise OutputFolderError(f"{out}: not empty and not an earlier graphloc run (no summary.json of one); "
                                "a run replaces its folder whole: give another -o, or --overwrite to replace it")
    return target


def _exchange(a: Path, b: Path) -> bool:
    """Swap two paths in one step (Linux renameat2 RENAME_EXCHANGE); False where the system cannot."""
    try:
        fn = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):  # not Linux, or a libc without it (glibc < 2.28)
        return False
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    if fn(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP):  # a kernel or filesystem without the flag
        return False
    raise OSError(err, os.strerror(err), str(b))


class RunFolder:
    """A run's output folder, written whole: files go into :attr:`path` (a fresh hidden sibling of the target,
    ``.<name>.<random>.partial``); :meth:`commit` swaps it in for the target in one rename, :meth:`discard`
    removes it (and any parent folders it had to create), so a failed run leaves nothing half-written.

    Made before the run starts, it is also the check that the target can be written (``OutputFolderError``).
    As a context manager it commits when the block ends cleanly and discards otherwise.
    """

    def __init__(self, out: Path, overwrite: bool = False) -> None:
        self.given = Path(out)
        self.final = check_output_folder(out, overwrite)
        self.committed = False
        self._made: list[Path] = []  # parent folders this run created, removed again if it fails
        missing = []
        p = self.final.parent
        while not p.exists():
            missing.append(p)
            p = p.parent
        try:
            if not p.is_dir():
                raise OutputFolderError(f"{out}: {p} is a file, not a folder")
            for d in reversed(missing):
                d.mkdir()
                self._made.append(d)
            self.path = Path(tempfile.mkdtemp(prefix=f".{self.final.name}.", suffix=".partial", dir=self.final.parent))
        except OSError as exc:
            self._remove_made()
            raise OutputFolderError(f"{out}: cannot write the output folder in {p} "
                                    f"({exc.strerror or exc})") from None
        mask = os.umask(0)
        os.umask(mask)
        os.chmod(self.path, 0o777 & ~mask)  # mkdtemp makes 0700; the folder gets what a plain mkdir would give

    def final_name(self, path: str) -> str:
        """``path`` (a file written under :attr:`path`) as it will be named once committed; other text unchanged."""
        p = Path(path)
        try:
            return str(self.final / p.relative_to(self.path))
        except ValueError:
            return path

    def commit(self) -> Path:
        """Put the new folder in the target's place in one step; an earlier run there is removed afterwards."""
        if self.committed:
            return self.final
        if not self.final.exists():
            os.rename(self.path, self.final)
        elif _exchange(self.path, self.final):
            shutil.rmtree(self.path)  # now the earlier run's files
        else:  # no atomic exchange here: two renames, the target missing for an instant between them
            old = self.path.with_name(self.path.name.removesuffix(".partial") + ".old")
            os.rename(self.final, old)
            os.rename(self.path, self.final)
            shutil.rmtree(old)
        self.committed = True
        return self.final

    def discard(self) -> None:
        """Remove the staging folder and the parents made for it (nothing of a failed run stays); after
        :meth:`commit`, nothing to do."""
        if self.committed:
            return
        shutil.rmtree(self.path, ignore_errors=True)
        self._remove_made()

    def _remove_made(self) -> None:
        for d in reversed(self._made):
            try:
                d.rmdir()
            except OSError:  # something else was put there meanwhile: not ours to remove
                break
        self._made = []

    def __enter__(self) -> "RunFolder":
        return self

    def __exit__(self, exc_type: Optional[type[BaseException]], exc: Optional[BaseException],
                 tb: Optional[TracebackType]) -> None:
        if exc_type is None:
            self.commit()
        else:
            self.discard()


def _stray_fieldinfo(v: Any) -> Optional[Any]:
    """A field default left as a FieldInfo (a stray comma after ``Field(...)`` makes the default a tuple holding
    one): the value it meant, else None."""
    from pydantic.fields import FieldInfo

    if isinstance(v, tuple) and len(v) == 1:
        v = v[0]
    return v if isinstance(v, FieldInfo) else None


def _plain(model, data: dict) -> dict:
    """``data`` (``model``'s JSON dump) with every stray FieldInfo default written as the default it meant."""
    from pydantic import BaseModel

    for name in type(model).model_fields:
        v = getattr(model, name)
        if isinstance(v, BaseModel):
            _plain(v, data[name])
        elif (fi := _stray_fieldinfo(v)) is not None:
            data[name] = fi.default
    return data


def config_yaml(cfg, sensors: Optional[Sequence[str]] = None, header: str = "") -> str:
    """``cfg`` (every field, defaults included) as YAML that ``load_config`` reads back; ``sensors``
    becomes ``sensors.default``, so the same command without ``--sensors`` fuses the same sensors."""
    import yaml

    data = _plain(cfg, cfg.model_dump(mode="json", fallback=lambda v: None, warnings=False))
    if sensors is not None:
        data["sensors"]["default"] = list(sensors)
    body = yaml.safe_dump(data, sort_keys=False, default_flow_style=False, allow_unicode=True)
    return "".join(f"# {ln}\n" if ln else "#\n" for ln in header.splitlines()) + body


def _differences(a, b, path: str = "") -> list[str]:
    """Dotted paths of the fields where two configs differ (values compared as Python objects)."""
    from pydantic import BaseModel

    if isinstance(a, BaseModel) and type(a) is type(b):
        out: list[str] = []
        for name in type(a).model_fields:
            out += _differences(getattr(a, name), getattr(b, name), f"{path}{name}.")
        return out
    return [] if a == b else [path.rstrip(".")]


def write_config(cfg, path: Path, sensors: Optional[Sequence[str]] = None, header: str = "") -> list[str]:
    """Write ``config.yaml`` and read it back; the fields that did not come back as the run held them."""
    from .config import load_config

    path.write_text(config_yaml(cfg, sensors, header))
    back = load_config(path)
    want = cfg.model_copy(deep=True)
    if sensors is not None:
        want.sensors.default = list(sensors)
    return _differences(want, back)


def _reference_for_route(traj: Trajectory, reference: Trajectory, fig: dict) -> tuple[str, np.ndarray]:
    """The reference drawn in the run's own frame (buildings and fixes are in it)."""
    if traj.datum is not None and reference.datum is not None:
        return "ground truth", express_in(reference, traj.datum).positions
    if traj.datum is None and reference.datum is not None:  # the estimate's frame is its own: undo the alignment
        T = fig["_results"]["se3"].transform
        Ti = np.linalg.inv(T)
        return "ground truth (SE3-aligned onto the estimate)", (Ti[:3, :3] @ reference.positions.T).T + Ti[:3, 3]
    return "ground truth", reference.positions


def write_run_outputs(result, out: Path, extra: Optional[dict[str, Any]] = None,
                      reference: Optional[Trajectory] = None, buildings=(), config=None,
                      sensors: Optional[Sequence[str]] = None, config_header: str = "",
                      folder: Optional[RunFolder] = None, overwrite: bool = False,
                      mcap: bool = False) -> dict[str, Any]:
    """Trajectory (TUM, KITTI, GeoJSON when a datum exists) at every scan, keyframes.tum, config.yaml (when
    ``config`` is given: the run's resolved config), summary.json, report.html; with ``mcap``, ``results.mcap``
    too (``graphloc.io.mcap_results``: the same run with Foxglove's schemas, for Foxglove or Lichtblick).

    With a ``reference`` (carrying its datum: ``graphloc.eval.frames.with_reference_datum``), the dense
    trajectory is put into the reference's frame and scored: absolute and SE3-aligned ATE. A reference that
    cannot be related to the run's frame (``FrameError``) or matched in time (``ValueError``) fails before
    anything is written.

    The folder is written whole (:class:`RunFolder`): into ``folder``'s staging path when given (the caller
    made it before the run and commits it), else into a new one committed here; ``overwrite`` lets that new
    one replace a non-empty folder that is not an earlier run. ``summary.json`` names the files where they
    end up, in ``out``.
    """
    traj = result.dense_trajectory()
    fig = ate_figures(traj, reference, max_dt=ATE_MAX_DT_S) if reference is not None else None
    if folder is not None:
        return _write_into(folder, result, traj, fig, extra, reference, buildings, config, sensors, config_header,
                           mcap)
    with RunFolder(out, overwrite) as own:
        return _write_into(own, result, traj, fig, extra, reference, buildings, config, sensors, config_header,
                           mcap)


def _write_into(folder: RunFolder, result, traj: Trajectory, fig: Optional[dict[str, Any]],
                extra: Optional[dict[str, Any]], reference: Optional[Trajectory], buildings, config,
                sensors: Optional[Sequence[str]], config_header: str, mcap: bool = False) -> dict[str, Any]:
    """Every file of the run into ``folder.path`` (empty: nothing of an earlier run is there to go stale)."""
    out = folder.path
    keyframes = result.trajectory
    files = {"tum": str(write_trajectory(traj, out / "trajectory.tum")),
             "kitti": str(write_trajectory(traj, out / "trajectory.kitti")),
             "keyframes_tum": str(write_trajectory(keyframes, out / "keyframes.tum"))}
    if traj.datum is not None:
        files["geojson"] = str(write_trajectory(traj, out / "trajectory.geojson"))
    summary = result.summary()
    summary["n_poses"] = len(traj)
    summary.update(extra or {})
    errors = None
    if config is not None:
        files["config"] = str(out / "config.yaml")
        lost = write_config(config, out / "config.yaml", sensors, config_header)
        summary["config_not_round_tripped"] = lost
    if fig is not None:
        summary["ate"] = public(fig)
        summary["ate_absolute_rmse_m"] = fig["absolute"]["rmse"] if fig["absolute"] else None
        summary["ate_se3_rmse_m"] = fig["se3"]["rmse"] if fig["se3"] else None
        summary["ate_headline"] = fig["headline"]
        head = fig["_results"][fig["headline"]]
        label = dict(ate_lines(fig))
        errors = (head.aligned.timestamps, error_series(head), next(iter(label)).removesuffix(" RMSE"))
    fixes = None
    layers: dict[str, Any] = {}
    for fe in result.frontends.values():  # each frontend writes its own files (maps, cone map, matched lines)
        got = fe.export(result.graph, result.values, out, traj.datum)
        files.update(got.files)
        summary.update(got.summary)
        if got.report.get("fixes") is not None:
            fixes = got.report["fixes"]
        layers.update({k: v for k, v in got.report.items() if k != "fixes" and v is not None})
    if mcap:  # after the frontends' exports: the map, matched lines and cones are read from them
        from .io.mcap_results import scene_from_run, write_results_mcap

        files["mcap"] = str(out / "results.mcap")
        summary["mcap_messages"] = write_results_mcap(scene_from_run(result, out, buildings, traj),
                                                      out / "results.mcap")
    fronts = {}
    for name, fe in result.frontends.items():
        try:
            fronts[name] = json.loads(json.dumps(fe.summary(), default=float))
        except (TypeError, ValueError) as exc:  # a summary that cannot be written is reported, not fatal
            fronts[name] = {"error": f"summary not serialisable: {exc}"}
    summary["frontends"] = fronts
    files["summary"] = str(out / "summary.json")
    files["report"] = str(out / "report.html")
    summary["files"] = {k: folder.final_name(v) for k, v in files.items()}
    res = factor_residuals(result.graph, result.values)
    summary["residual_rms_sigma"] = {k: float(np.sqrt(np.mean(v**2))) for k, v in res.items() if len(v)}
    # the same per measured dimension: 1 when a sensor's noise model fits its data, whatever the factor's size
    summary["residual_rms_per_dof"] = residual_rms_per_dof(result.graph, result.values, res)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=float))
    ref_track = _reference_for_route(traj, reference, fig) if reference is not None else None
    write_report(out / "report.html", summary, traj, res, buildings=buildings, fixes=fixes, reference=ref_track,
                 errors=errors, ate_rows=ate_lines(fig) if fig is not None else None, layers=layers)
    return summary
