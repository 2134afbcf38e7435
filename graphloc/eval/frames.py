"""Which frame a trajectory is in, and how an estimate is put into its reference's frame before it is scored.

A graphloc trajectory lives in local ENU at a datum (``graphloc.geo.Datum``) or, with no datum, in a frame
of its own (a SLAM or odometry run's start). Two trajectories at different datums are the same world seen
from two origins: PROJ's topocentric conversion is a rigid map of ECEF, so re-expressing one in the other's
frame is one rigid transform (positions through pyproj, orientations rotated by the rotation between the two
ENU frames). Two trajectories of which only one has a datum cannot be related without being told how:
``relate`` refuses when it is the reference that lacks one (give its datum), and withholds the absolute
error when it is the estimate (its frame is its own; only an alignment can relate it).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np

from ..geo import Datum
from ..types import Trajectory

__all__ = ["FrameError", "FrameRelation", "datum_near", "enu_rotation", "express_in", "relate", "with_reference_datum"]

_SAME_DATUM_M = 1e-6  # datums closer than this (on the globe) are the same frame


class FrameError(ValueError):
    """Two trajectories whose frames cannot be related (or a datum that contradicts a recorded one)."""


def enu_rotation(src: Datum, dst: Datum) -> np.ndarray:
    """R with v_dst = R v_src for a direction v given in ``src``'s ENU axes and wanted in ``dst``'s."""
    return dst.ecef_R_enu().T @ src.ecef_R_enu()


def same_datum(a: Optional[Datum], b: Optional[Datum]) -> bool:
    if a is None or b is None:
        return a is None and b is None
    if a == b:
        return True
    return bool(np.linalg.norm(b.to_enu(a.lat0, a.lon0, a.h0)) < _SAME_DATUM_M)


def express_in(traj: Trajectory, datum: Datum) -> Trajectory:
    """``traj`` (at its own datum) re-expressed in local ENU at ``datum``: same poses on the globe.

    Positions go to WGS84 and back through pyproj (``Datum.to_geodetic`` / ``to_enu``); orientations
    world_R_body are rotated by the rotation between the two ENU frames. Covariances (GTSAM's body-frame
    tangent) do not change with the world frame and are kept.
    """
    if traj.datum is None:
        raise ValueError("trajectory has no datum: it cannot be put on the globe")
    src: Datum = traj.datum  # type: ignore[assignment]
    if src == datum:
        return traj
    p = traj.positions
    llh = src.to_geodetic(p[:, 0], p[:, 1], p[:, 2])
    enu = datum.to_enu(llh[:, 0], llh[:, 1], llh[:, 2])
    R = enu_rotation(src, datum)
    poses = traj.poses.copy()
    poses[:, :3, 3] = enu
    poses[:, :3, :3] = np.einsum("ij,njk->nik", R, traj.rotations)
    return Trajectory(traj.timestamps.copy(), poses, traj.covariances, datum, traj.frame)


def datum_near(path: str | Path) -> Optional[Datum]:
    """The datum in a ``manifest.json`` beside ``path`` (what ``graphloc simulate`` writes), or None."""
    m = Path(path).parent / "manifest.json"
    if not m.is_file():
        return None
    try:
        d = json.loads(m.read_text()).get("datum")
    except (json.JSONDecodeError, AttributeError) as exc:
        raise ValueError(f"{m}: not a readable manifest ({exc})") from None
    if not d:
        return None
    try:
        return Datum.from_dict(d)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{m}: datum {d!r} unreadable ({exc})") from None


def with_reference_datum(ref: Trajectory, path: str | Path, given: Optional[Datum] = None) -> tuple[Trajectory, Optional[str]]:
    """The reference with the datum its coordinates are in, and where that datum was found.

    In order: the file's own record (TUM/CSV comment, KITTI ``.datum.json`` sidecar, GeoJSON), the
    simulator's ``manifest.json`` beside it, ``given`` (``--gt-datum``). A ``given`` datum that
    disagrees with a recorded one is an error, not a silent choice.
    """
    recorded, source = (ref.datum, "file") if ref.datum is not None else (datum_near(path), "manifest.json")
    if recorded is not None:
        if given is not None and not same_datum(given, recorded):  # type: ignore[arg-type]
            raise FrameError(f"{path}: its {source} records datum {_fmt(recorded)}, but --gt-datum says {_fmt(given)}")
        out = ref if ref.datum is not None else Trajectory(ref.timestamps, ref.poses, ref.covariances, recorded, ref.frame)
        return out, source
    if given is not None:
        return Trajectory(ref.timestamps, ref.poses, ref.covariances, given, ref.frame), "--gt-datum"
    return ref, None


def _fmt(d: Any) -> str:
    return "none" if d is None else f"{d.lat0:.7f},{d.lon0:.7f},{d.h0:.3f}"


@dataclass
class FrameRelation:
    """How an estimate was put into its reference's frame, and whether an unaligned comparison means anything.

    ``world_anchored``: the estimate has a datum (it claims a place on the globe), so its unaligned error is
    the figure that counts; ``absolute`` False: the unaligned error is withheld (``reason`` says why).
    """

    estimate_datum: Optional[Datum]
    reference_datum: Optional[Datum]
    re_expressed: bool
    absolute: bool
    world_anchored: bool
    reason: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {"estimate_datum": self.estimate_datum.to_dict() if self.estimate_datum else None,
                "reference_datum": self.reference_datum.to_dict() if self.reference_datum else None,
                "estimate_re_expressed_in_reference_datum": self.re_expressed,
                "absolute_comparable": self.absolute, "world_anchored": self.world_anchored, "reason": self.reason}


def relate(est: Trajectory, ref: Trajectory) -> tuple[Trajectory, FrameRelation]:
    """``est`` in ``ref``'s frame, and what that relation allows.

    * both at datums: ``est`` re-expressed at ``ref``'s datum (a no-op when they are the same);
    * neither at a datum: both taken to be in one local frame (a SLAM run and a KITTI ground truth, both
      starting at their first pose): compared as they are, but not world-anchored;
    * the reference at a datum, the estimate not: the estimate's frame is its own; the absolute error is
      withheld, an alignment relates the two;
    * the estimate at a datum, the reference not: a ValueError (the reference's datum is needed).
    """
    de, dr = est.datum, ref.datum
    if de is not None and dr is None:
        raise FrameError(f"cannot relate the frames: the estimate is in ENU at datum {_fmt(de)}, the reference "
                         "records no datum (no datum comment or sidecar, no manifest.json beside it); "
                         "give --gt-datum LAT,LON,ALT")
    if de is not None and dr is not None:
        out = express_in(est, dr)  # type: ignore[arg-type]
        return out, FrameRelation(de, dr, not same_datum(de, dr), True, True)  # type: ignore[arg-type]
    if de is None and dr is not None:
        return est, FrameRelation(None, dr, False, False, False,  # type: ignore[arg-type]
                                  "the estimate has no datum (no world frame): only an aligned error relates it "
                                  f"to a reference at datum {_fmt(dr)}")
    return est, FrameRelation(None, None, False, True, False,
                              "neither trajectory has a datum: both taken to be in one local frame")
