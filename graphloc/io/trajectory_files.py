"""Trajectory files: TUM, KITTI, CSV and GeoJSON, read and written through one pair of calls.

Formats (docs/architecture.md): TUM is ``t x y z qx qy qz qw``; KITTI is 3x4 row-major world_T_body with
no time (a ``<name>.times.txt`` sidecar carries it, as KITTI's own ``times.txt`` does); CSV has a
header row and optional covariance columns; GeoJSON is always WGS84 lon/lat.

Every file holding local coordinates records its datum: a ``# graphloc-datum {json}`` comment line
in TUM and CSV (evo and most tools skip ``#`` lines), a ``<name>.datum.json`` sidecar for KITTI
(the devkit reader accepts nothing but numbers), and a top-level member in GeoJSON.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import numpy as np
from scipy.spatial.transform import Rotation

from ..core.rejections import LogReadError
from ..geo import Datum
from ..types import Trajectory
from .atomic import atomic_output

__all__ = ["read_trajectory", "write_trajectory", "detect_format", "FORMATS"]

FORMATS = ("tum", "kitti", "csv", "geojson")
_DATUM_TAG = "# graphloc-datum "
_TRI = np.triu_indices(6)
_COV_NAMES = [f"cov_{i}{j}" for i, j in zip(*_TRI)]


def detect_format(path: str | Path) -> str:
    """Format from the suffix, then from the column count of the first data row."""
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix in (".geojson",) or p.name.lower().endswith(".geo.json"):
        return "geojson"
    if suffix == ".csv":
        return "csv"
    if suffix == ".tum":
        return "tum"
    if suffix == ".kitti":
        return "kitti"
    if not p.exists():
        raise LogReadError(p, "no such file")
    with p.open("r", errors="replace") as fh:
        for line in fh:
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            if s.startswith("{"):
                return "geojson"
            if "," in s:
                return "csv"
            n = len(s.split())
            if n == 8:
                return "tum"
            if n == 12:
                return "kitti"
            raise LogReadError(p, f"cannot tell trajectory format: first row has {n} columns (TUM has 8, KITTI 12)")
    raise LogReadError(p, "empty trajectory file")


def _atomic_write_text(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path) as fh:
        fh.write(text)


def _quats(traj: Trajectory) -> np.ndarray:
    return Rotation.from_matrix(traj.rotations).as_quat() if len(traj) else np.zeros((0, 4))  # xyzw


def _poses_from(xyz: np.ndarray, quat_xyzw: np.ndarray, path: Path) -> np.ndarray:
    norms = np.linalg.norm(quat_xyzw, axis=1)
    bad = np.flatnonzero(~np.isfinite(norms) | (norms < 1e-9))
    if len(bad):
        raise LogReadError(path, "quaternion is zero or not finite", record=f"row {bad[0] + 1}", field="qx qy qz qw")
    poses = np.tile(np.eye(4), (len(xyz), 1, 1))
    poses[:, :3, :3] = Rotation.from_quat(quat_xyzw / norms[:, None]).as_matrix()
    poses[:, :3, 3] = xyz
    return poses


def _datum_comment(datum: Optional[Datum]) -> str:
    return f"{_DATUM_TAG}{json.dumps(datum.to_dict())}\n" if datum is not None else ""


def _read_datum_comment(path: Path) -> Optional[Datum]:
    with path.open("r", errors="replace") as fh:
        for line in fh:
            if line.startswith(_DATUM_TAG):
                return Datum.from_dict(json.loads(line[len(_DATUM_TAG):]))
            if line.strip() and not line.startswith("#"):
                return None
    return None


def _load_numeric(path: Path, ncols: tuple[int, ...], delimiter: Optional[str] = None, skip_header: int = 0) -> np.ndarray:
    rows: list[list[float]] = []
    with path.open("r", errors="replace") as fh:
        seen = 0
        for lineno, line in enumerate(fh, 1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            seen += 1
            if seen <= skip_header:
                continue
            parts = s.split(delimiter) if delimiter else s.split()
            if len(parts) not in ncols:
                raise LogReadError(path, f"expected {' or '.join(map(str, ncols))} columns, found {len(parts)}", record=f"line {lineno}")
            try:
                vals = [float(x) for x in parts]
            except ValueError as exc:
                raise LogReadError(path, f"not a number ({exc})", record=f"line {lineno}") from exc
            if not all(np.isfinite(vals)):
                raise LogReadError(path, "value is NaN or infinite", record=f"line {lineno}")
            rows.append(vals)
    if not rows:
        raise LogReadError(path, "no poses in file")
    return np.asarray(rows, dtype=np.float64)


# --- TUM -------------------------------------------------------------------------------------

def _write_tum(traj: Trajectory, path: Path) -> None:
    q = _quats(traj)
    lines = ["# t x y z qx qy qz qw (world_T_body, TUM RGB-D format)\n", _datum_comment(traj.datum)]
    for t, p, qq in zip(traj.timestamps, traj.positions, q):
        lines.append(f"{t:.9f} {p[0]:.6f} {p[1]:.6f} {p[2]:.6f} {qq[0]:.9f} {qq[1]:.9f} {qq[2]:.9f} {qq[3]:.9f}\n")
    _atomic_write_text(path, "".join(lines))


def _read_tum(path: Path) -> Trajectory:
    m = _load_numeric(path, (8,))
    return Trajectory(m[:, 0], _poses_from(m[:, 1:4], m[:, 4:8], path), datum=_read_datum_comment(path))


# --- KITTI -----------------------------------------------------------------------------------

def _kitti_sidecars(path: Path) -> tuple[Path, Path]:
    return path.with_name(path.name + ".times.txt"), path.with_name(path.name + ".datum.json")


def _write_kitti(traj: Trajectory, path: Path) -> None:
    rows = traj.poses[:, :3, :].reshape(len(traj), 12)
    _atomic_write_text(path, "".join(" ".join(f"{v:.9e}" for v in r) + "\n" for r in rows))
    times_p, datum_p = _kitti_sidecars(path)
    _atomic_write_text(times_p, "".join(f"{t:.9f}\n" for t in traj.timestamps))
    if traj.datum is not None:
        _atomic_write_text(datum_p, json.dumps(traj.datum.to_dict(), indent=2) + "\n")
    elif datum_p.exists():  # a sidecar left by an earlier file of this name would give these poses its datum
        datum_p.unlink()


def _read_kitti(path: Path) -> Trajectory:
    m = _load_numeric(path, (12,))
    poses = np.tile(np.eye(4), (len(m), 1, 1))
    poses[:, :3, :] = m.reshape(-1, 3, 4)
    times_p, datum_p = _kitti_sidecars(path)
    if not times_p.exists() and (path.parent / "times.txt").exists():
        times_p = path.parent / "times.txt"  # KITTI odometry layout: one times.txt per sequence
    if times_p.exists():
        t = _load_numeric(times_p, (1,))[:, 0]
        if len(t) != len(m):
            raise LogReadError(times_p, f"{len(t)} times for {len(m)} poses in {path.name}")
    else:
        t = np.arange(len(m), dtype=np.float64)  # frame index: KITTI poses alone carry no time
    datum = Datum.from_dict(json.loads(datum_p.read_text())) if datum_p.exists() else None
    return Trajectory(t, poses, datum=datum)


# --- CSV -------------------------------------------------------------------------------------

_CSV_ALIASES = {"t": "t", "time": "t", "timestamp": "t", "stamp": "t", "x": "x", "y": "y", "z": "z",
                "qx": "qx", "qy": "qy", "qz": "qz", "qw": "qw"}


def _write_csv(traj: Trajectory, path: Path) -> None:
    q = _quats(traj)
    cols = ["t", "x", "y", "z", "qx", "qy", "qz", "qw"]
    data = np.column_stack([traj.timestamps, traj.positions, q]) if len(traj) else np.zeros((0, 8))
    if traj.covariances is not None:
        cols += _COV_NAMES
        data = np.column_stack([data, traj.covariances[:, _TRI[0], _TRI[1]]])
    lines = [_datum_comment(traj.datum), ",".join(cols) + "\n"]
    lines += [",".join(f"{v:.9g}" if k else f"{v:.9f}" for k, v in enumerate(row)) + "\n" for row in data]
    _atomic_write_text(path, "".join(lines))


def _read_csv(path: Path) -> Trajectory:
    """Reads our CSV, and position-only CSVs such as GTSAM's ``Time,X,Y,Z`` GPS files."""
    with path.open("r", errors="replace") as fh:
        header = next((ln for ln in fh if ln.strip() and not ln.startswith("#")), None)
    if header is None:
        raise LogReadError(path, "empty CSV")
    names = [h.strip().lower() for h in header.split(",")]
    canon = [_CSV_ALIASES.get(n, n) for n in names]
    for need in ("t", "x", "y"):
        if need not in canon:
            raise LogReadError(path, f"CSV header lacks a {need!r} column (has {', '.join(names)})", record="line 1")
    m = _load_numeric(path, (len(names),), delimiter=",", skip_header=1)
    col = {c: i for i, c in enumerate(canon)}
    xyz = np.column_stack([m[:, col["x"]], m[:, col["y"]], m[:, col["z"]] if "z" in col else np.zeros(len(m))])
    if all(k in col for k in ("qx", "qy", "qz", "qw")):
        poses = _poses_from(xyz, m[:, [col["qx"], col["qy"], col["qz"], col["qw"]]], path)
    else:
        poses = np.tile(np.eye(4), (len(m), 1, 1))
        poses[:, :3, 3] = xyz
    cov = None
    if all(n in col for n in _COV_NAMES):
        cov = np.zeros((len(m), 6, 6))
        vals = m[:, [col[n] for n in _COV_NAMES]]
        cov[:, _TRI[0], _TRI[1]] = vals
        cov[:, _TRI[1], _TRI[0]] = vals
    return Trajectory(m[:, col["t"]], poses, cov, datum=_read_datum_comment(path))


# --- GeoJSON ---------------------------------------------------------------------------------

def _write_geojson(traj: Trajectory, path: Path) -> None:
    if traj.datum is None:
        raise ValueError(f"{path}: GeoJSON is WGS84; this trajectory has no datum to put it on the globe")
    datum: Datum = traj.datum  # type: ignore[assignment]
    llh = datum.to_geodetic(traj.positions[:, 0], traj.positions[:, 1], traj.positions[:, 2])
    q = _quats(traj)
    yaw = np.arctan2(traj.rotations[:, 1, 0], traj.rotations[:, 0, 0]) if len(traj) else np.zeros(0)
    features = [{
        "type": "Feature",
        "geometry": {"type": "LineString", "coordinates": [[float(lo), float(la), float(h)] for la, lo, h in llh]},
        "properties": {"kind": "trajectory", "n_poses": len(traj), "t_start": float(traj.timestamps[0]) if len(traj) else None,
                       "t_end": float(traj.timestamps[-1]) if len(traj) else None, "length_m": traj.path_length()},
    }]
    for i, ((la, lo, h), t) in enumerate(zip(llh, traj.timestamps)):
        props = {"kind": "pose", "index": i, "t": float(t), "quat_enu_xyzw": [float(v) for v in q[i]],
                 "heading_deg": float(np.degrees(np.pi / 2 - yaw[i]) % 360.0)}  # compass heading, clockwise from north
        if traj.covariances is not None:
            props["covariance"] = traj.covariances[i].tolist()
            props["sigma_en_m"] = [float(np.sqrt(traj.covariances[i, 3, 3])), float(np.sqrt(traj.covariances[i, 4, 4]))]
        features.append({"type": "Feature", "geometry": {"type": "Point", "coordinates": [float(lo), float(la), float(h)]},
                         "properties": props})
    doc = {"type": "FeatureCollection", "graphloc": {"datum": datum.to_dict(), "frame": traj.frame}, "features": features}
    _atomic_write_text(path, json.dumps(doc) + "\n")


def _read_geojson(path: Path) -> Trajectory:
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise LogReadError(path, f"not valid JSON ({exc.msg} at line {exc.lineno})") from exc
    pts = [f for f in doc.get("features", []) if f.get("geometry", {}).get("type") == "Point"
           and f.get("properties", {}).get("kind", "pose") == "pose"]
    if not pts:
        raise LogReadError(path, "no pose Point features")
    meta = doc.get("graphloc", {})
    lonlat = np.array([f["geometry"]["coordinates"] + [0.0] * (3 - len(f["geometry"]["coordinates"])) for f in pts], dtype=float)
    datum = Datum.from_dict(meta["datum"]) if "datum" in meta else Datum(float(lonlat[0, 1]), float(lonlat[0, 0]), float(lonlat[0, 2]))
    enu = datum.to_enu(lonlat[:, 1], lonlat[:, 0], lonlat[:, 2])
    t = np.array([float(f["properties"].get("t", i)) for i, f in enumerate(pts)])
    quat = np.array([f["properties"].get("quat_enu_xyzw", [0.0, 0.0, 0.0, 1.0]) for f in pts], dtype=float)
    cov = None
    if all("covariance" in f["properties"] for f in pts):
        cov = np.array([f["properties"]["covariance"] for f in pts], dtype=float)
    return Trajectory(t, _poses_from(enu, quat, path), cov, datum=datum, frame=meta.get("frame", "world"))


_SUFFIX_FORMATS = {".tum": "tum", ".txt": "tum", ".kitti": "kitti", ".csv": "csv", ".geojson": "geojson", ".json": "geojson"}
_WRITERS = {"tum": _write_tum, "kitti": _write_kitti, "csv": _write_csv, "geojson": _write_geojson}
_READERS = {"tum": _read_tum, "kitti": _read_kitti, "csv": _read_csv, "geojson": _read_geojson}


def write_trajectory(traj: Trajectory, path: str | Path, fmt: Optional[str] = None) -> Path:
    """Write in ``fmt``, or in the format the suffix names (.tum/.txt TUM, .kitti, .csv, .geojson)."""
    p = Path(path)
    if fmt is None:
        fmt = _SUFFIX_FORMATS.get(p.suffix.lower(), "tum")
    if fmt not in _WRITERS:
        raise ValueError(f"unknown trajectory format {fmt!r}; use one of {', '.join(FORMATS)}")
    _WRITERS[fmt](traj, p)
    return p


def read_trajectory(path: str | Path, fmt: Optional[str] = None) -> Trajectory:
    p = Path(path)
    if not p.exists():
        raise LogReadError(p, "no such file")
    fmt = fmt or detect_format(p)
    if fmt not in _READERS:
        raise LogReadError(p, f"unknown trajectory format {fmt!r}; use one of {', '.join(FORMATS)}")
    return _READERS[fmt](p)
