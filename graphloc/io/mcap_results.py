"""A run's results as MCAP with Foxglove's own schemas, so the file opens in Foxglove (or Lichtblick) as it is.

Why MCAP with the ``foxglove.*`` protobuf schemas: those are the types Foxglove's 3D and Map panels draw
without any plugin or converter, and the ``mcap`` library (or any MCAP reader) lists and decodes them.
The same message builders serve the daemon's live view (``graphloc.online.foxglove_view``), so a live run
and its saved results look the same in one layout (``docs/foxglove_layout.json``).

Everything is in the run's world frame (``world``: local ENU at the run's datum, z up); the vehicle is
``body``. Topics (:data:`TOPICS`):

* ``/graphloc/pose`` (PoseInFrame) and ``/tf`` (FrameTransform world -> body): a pose for every scan or
  odometry message (``trajectory.tum``), each stamped with its log time;
* ``/graphloc/keyframes`` (PosesInFrame): the graph's keyframe poses, one message;
* ``/graphloc/route_fix`` (LocationFix): the same poses in WGS84 through the run's datum, for the Map panel;
* ``/graphloc/gnss`` and ``/graphloc/gnss_rejected`` (LocationFix): the fixes the graph kept, and those it
  accepted at first and gated out later, each at its own time with its ENU covariance;
* ``/graphloc/map`` (PointCloud), ``/graphloc/buildings`` (the prior's outlines), ``/graphloc/matched_lines``
  (scan segments and the prior edges they matched) and ``/graphloc/cones`` (SceneUpdate): one message each;
* ``/graphloc/rejections`` (JSON): the run's rejection counts by source and reason.

The layers that hold for the whole run (map, outlines, lines, cones, keyframes, rejections) are stamped at
the run's first pose, so a viewer shows them from the start. Each sink gets its own ``foxglove.Context``:
the SDK's default context is global, and a writer bound to it would also record whatever else the process
logs (the live view's channels).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable, Optional, Sequence

import numpy as np

from ..geo import Datum
from ..rotations import quat_xyzw

__all__ = ["TOPICS", "WORLD", "BODY", "RunScene", "scene_from_run", "write_results_mcap", "read_results_mcap",
           "protobuf_decoder", "pose_in_frame", "frame_transform", "poses_in_frame", "location_fix", "point_cloud",
           "poses_in_frame_rows", "lines_update", "outlines_update", "cones_update", "stamp", "fix_rows",
           "matched_lines_enu", "rejections_json", "REJECTIONS_SCHEMA", "geodetic", "stamp_ns",
           "CONE_RGBA", "SCAN_RGBA", "EDGE_RGBA", "FIX_RGBA", "REJECTED_RGBA"]

WORLD, BODY = "world", "body"

TOPICS = {
    "pose": "/graphloc/pose",
    "pose_imu": "/graphloc/pose_imu",
    "tf": "/tf",
    "keyframes": "/graphloc/keyframes",
    "route_fix": "/graphloc/route_fix",
    "gnss": "/graphloc/gnss",
    "gnss_rejected": "/graphloc/gnss_rejected",
    "map": "/graphloc/map",
    "buildings": "/graphloc/buildings",
    "matched_lines": "/graphloc/matched_lines",
    "cones": "/graphloc/cones",
    "rejections": "/graphloc/rejections",
}

# cone colours as Foxglove draws them (r, g, b, a), by graphloc.landmarks.CLASSES, "unknown" grey
CONE_RGBA = {"blue": (0.1, 0.3, 1.0, 1.0), "yellow": (1.0, 0.85, 0.0, 1.0), "orange": (1.0, 0.5, 0.0, 1.0),
             "big_orange": (1.0, 0.35, 0.0, 1.0), "unknown": (0.6, 0.6, 0.6, 1.0)}
SCAN_RGBA = (0.1, 0.8, 0.2, 1.0)  # matched scan segments
EDGE_RGBA = (1.0, 0.2, 0.6, 1.0)  # the prior edges they matched
_OUTLINE_RGBA = (0.55, 0.55, 0.6, 1.0)
FIX_RGBA = (0.1, 0.5, 1.0, 1.0)
REJECTED_RGBA = (1.0, 0.1, 0.1, 1.0)


@dataclass
class RunScene:
    """What a run shows: world-frame numbers only (ENU metres at ``datum``), times in the log's seconds.

    ``poses`` (N, 4, 4) world_T_body at ``times``; ``fixes_*`` rows ``t, e, n, u`` with their 3x3 ENU
    covariances; ``segments`` / ``edges`` (L, 2, 3) matched scan segments and prior edges; ``outlines`` the
    prior's footprint rings (K, 2); ``cones`` (C, 3) with a colour name each (``CONE_RGBA``'s keys).
    """

    times: np.ndarray
    poses: np.ndarray
    datum: Optional[Datum] = None
    keyframe_times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    keyframe_poses: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    fixes_used: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    fixes_used_cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    fixes_rejected: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    fixes_rejected_cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 3, 3)))
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    segments: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 3)))
    edges: np.ndarray = field(default_factory=lambda: np.zeros((0, 2, 3)))
    outlines: list = field(default_factory=list)
    cones: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    cone_colours: list = field(default_factory=list)
    rejections: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)  # layers left out, and why (no datum, unreadable file)


# -- message builders (shared with the live view) ---------------------------------------------------------

_FM = None


def _fm():
    """``foxglove.messages``, imported on first use (the package loads a compiled module; graphloc's other commands
    never need it) and then held: the live view builds a few hundred messages a second."""
    global _FM
    if _FM is None:
        import foxglove.messages as fm

        _FM = fm
    return _FM

def stamp(t: float):
    """A foxglove Timestamp of log time ``t`` (seconds), split before scaling: an epoch stamp times 1e9 in
    float64 would lose ~100 ns."""
    fm = _fm()
    Timestamp = fm.Timestamp

    if not math.isfinite(t) or t < 0:
        raise ValueError(f"time {t!r} cannot be an MCAP timestamp (finite, >= 0 seconds)")
    sec = int(math.floor(t))
    nsec = int(round((t - sec) * 1e9))
    if nsec >= 1_000_000_000:
        sec, nsec = sec + 1, nsec - 1_000_000_000
    return Timestamp(sec=sec, nsec=nsec)


def stamp_ns(t: float) -> int:
    """Log time ``t`` (seconds) as MCAP's unsigned nanoseconds, split as :func:`stamp` splits it."""
    ts = stamp(t)
    return ts.sec * 1_000_000_000 + ts.nsec


def _pose(T: np.ndarray):
    return _pose_q(T[:3, 3], quat_xyzw(np.asarray(T[:3, :3], float)))


def _vector3(p: Sequence[float]):
    return _fm().Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _quaternion(q: Sequence[float]):
    return _fm().Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


def _pose_q(p: Sequence[float], q: Sequence[float]):
    return _fm().Pose(position=_vector3(p), orientation=_quaternion(q))


def _identity_pose():
    return _pose_q((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))


def _color(rgba: Sequence[float]):
    fm = _fm()
    Color = fm.Color

    return Color(r=float(rgba[0]), g=float(rgba[1]), b=float(rgba[2]), a=float(rgba[3]))


def pose_in_frame(t: float, T: np.ndarray, frame: str = WORLD):
    fm = _fm()
    PoseInFrame = fm.PoseInFrame

    return PoseInFrame(timestamp=stamp(t), frame_id=frame, pose=_pose(T))


def frame_transform(t: float, T: np.ndarray, parent: str = WORLD, child: str = BODY):
    return _fm().FrameTransform(timestamp=stamp(t), parent_frame_id=parent, child_frame_id=child,
                                translation=_vector3(T[:3, 3]),
                                rotation=_quaternion(quat_xyzw(np.asarray(T[:3, :3], float))))


def poses_in_frame(t: float, poses: np.ndarray, frame: str = WORLD):
    fm = _fm()
    PosesInFrame = fm.PosesInFrame

    return PosesInFrame(timestamp=stamp(t), frame_id=frame, poses=[_pose(T) for T in poses])


def poses_in_frame_rows(t: float, rows: np.ndarray, frame: str = WORLD):
    """The same from rows ``x y z qx qy qz qw`` (the daemon's TrajectoryLog keeps them so): no rotation
    matrix per pose, which is most of the cost when a live view sends hundreds of poses a second."""
    fm = _fm()
    PosesInFrame = fm.PosesInFrame

    r = np.asarray(rows, float).reshape(-1, 7).tolist()
    return PosesInFrame(timestamp=stamp(t), frame_id=frame, poses=[_pose_q(v[:3], v[3:]) for v in r])


def location_fix(t: float, lat: float, lon: float, h: float, cov_enu: Optional[np.ndarray] = None,
                 frame: str = BODY, rgba: Sequence[float] = FIX_RGBA):
    """A WGS84 fix; the covariance is ENU (m^2), the order LocationFix (like NavSatFix) takes it in."""
    fm = _fm()
    LocationFix = fm.LocationFix
    Cov = fm.LocationFixPositionCovarianceType

    kw: dict[str, Any] = {}
    if cov_enu is not None and np.all(np.isfinite(cov_enu)):
        kw = {"position_covariance": [float(v) for v in np.asarray(cov_enu, float).reshape(9)],
              "position_covariance_type": Cov.Known}
    return LocationFix(timestamp=stamp(t), frame_id=frame, latitude=float(lat), longitude=float(lon),
                       altitude=float(h), color=_color(rgba), **kw)


def point_cloud(t: float, points: np.ndarray, frame: str = WORLD):
    """x, y, z as float32 (the map's voxel grid is centimetres, float32 holds them 10 km out)."""
    fm = _fm()
    PackedElementField = fm.PackedElementField
    PointCloud = fm.PointCloud
    Num = fm.PackedElementFieldNumericType

    pts = np.ascontiguousarray(np.asarray(points, float).reshape(-1, 3), dtype="<f4")
    fields = [PackedElementField(name=n, offset=4 * i, type=Num.Float32) for i, n in enumerate("xyz")]
    return PointCloud(timestamp=stamp(t), frame_id=frame, pose=_identity_pose(), point_stride=12, fields=fields,
                      data=pts.tobytes())


def _points3(xyz: np.ndarray) -> list:
    fm = _fm()
    Point3 = fm.Point3

    return [Point3(x=float(a), y=float(b), z=float(c)) for a, b, c in np.asarray(xyz, float).reshape(-1, 3)]


def _line(kind: str, xyz: np.ndarray, thickness: float, rgba: Sequence[float]):
    """One line primitive (``kind`` a LinePrimitiveLineType name) in its entity's frame."""
    fm = _fm()
    return fm.LinePrimitive(type=getattr(fm.LinePrimitiveLineType, kind), pose=_identity_pose(), thickness=thickness,
                            points=_points3(xyz), color=_color(rgba))


def _entity_update(t: float, frame: str, entities: Sequence[tuple[str, list]]):
    """A SceneUpdate of line entities (``id``, primitives), all stamped ``t``."""
    fm = _fm()
    return fm.SceneUpdate(entities=[fm.SceneEntity(timestamp=stamp(t), frame_id=frame, id=name, lines=prims)
                                    for name, prims in entities])


def lines_update(t: float, layers: Sequence[tuple[str, np.ndarray, Sequence[float]]], frame: str = WORLD):
    """One entity per layer (``id``, (L, 2, 3) segments, colour), drawn as line lists."""
    ents = []
    for name, segs, rgba in layers:
        s = np.asarray(segs, float).reshape(-1, 2, 3)
        ents.append((name, [_line("LineList", s.reshape(-1, 3), 0.15, rgba)] if len(s) else []))
    return _entity_update(t, frame, ents)


def outlines_update(t: float, rings: Iterable[np.ndarray], z: float = 0.0, frame: str = WORLD):
    """The prior's footprints as closed line loops at height ``z``, one entity."""
    prims = []
    for r in rings:
        r = np.asarray(r, float).reshape(-1, 2)
        if len(r) < 2:
            continue
        prims.append(_line("LineLoop", np.column_stack([r, np.full(len(r), z)]), 0.2, _OUTLINE_RGBA))
    return _entity_update(t, frame, [("prior_outlines", prims)])


def cones_update(t: float, xyz: np.ndarray, colours: Sequence[str], frame: str = WORLD):
    """Cones as cylinders (0.23 m base, 0.33 m tall: the small cone of the track rules), coloured by class."""
    fm = _fm()
    CylinderPrimitive = fm.CylinderPrimitive
    KeyValuePair = fm.KeyValuePair
    SceneEntity = fm.SceneEntity
    SceneUpdate = fm.SceneUpdate
    Vector3 = fm.Vector3

    prims = []
    for p, c in zip(np.asarray(xyz, float).reshape(-1, 3), colours):
        prims.append(CylinderPrimitive(pose=_pose_q(p + [0.0, 0.0, 0.165], (0.0, 0.0, 0.0, 1.0)),
                                       size=Vector3(x=0.23, y=0.23, z=0.33), bottom_scale=1.0, top_scale=0.2,
                                       color=_color(CONE_RGBA.get(c, CONE_RGBA["unknown"]))))
    meta = [KeyValuePair(key=c, value=str(sum(1 for x in colours if x == c))) for c in sorted(set(colours))]
    return SceneUpdate(entities=[SceneEntity(timestamp=stamp(t), frame_id=frame, id="cones", cylinders=prims,
                                             metadata=meta)])


_COUNTS = {"type": "object", "additionalProperties": {"type": "integer"}}  # reason -> count
REJECTIONS_SCHEMA = {"type": "object", "title": "graphloc.Rejections",
                     "properties": {"t": {"type": "number"}, "total": {"type": "integer"},
                                    "by_source": {"type": "object", "additionalProperties": _COUNTS}}}


def rejections_json(t: float, rejected: dict) -> dict:
    by = {str(s): {str(r): int(n) for r, n in d.items()} for s, d in rejected.items()}
    return {"t": float(t), "total": int(sum(n for d in by.values() for n in d.values())), "by_source": by}


# -- gathering a batch run's scene ------------------------------------------------------------------------

def fix_rows(fixes: Sequence) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``t, e, n, u`` and the ENU covariances of absolute fixes (``frontend.base.AnchorFix``)."""
    rows = np.array([[f.t, *np.asarray(f.enu, float)] for f in fixes]).reshape(-1, 4)
    cov = np.array([np.asarray(f.cov, float) for f in fixes]).reshape(-1, 3, 3)
    return rows, cov


def matched_lines_enu(doc: dict, datum: Datum) -> tuple[np.ndarray, np.ndarray]:
    """Scan segments and prior edges of a matched-lines FeatureCollection (WGS84, ``lines.export``) back in the
    world frame, at z = 0 (the lines are a plan view); one geodesy call for all of them."""
    feats = [f for f in doc.get("features", []) if len(f["geometry"]["coordinates"]) == 2]
    if not feats:
        return np.zeros((0, 2, 3)), np.zeros((0, 2, 3))
    c = np.asarray([f["geometry"]["coordinates"] for f in feats], float).reshape(-1, 2)
    enu = datum.to_enu(c[:, 1], c[:, 0], np.zeros(len(c))).reshape(-1, 2, 3)
    enu[:, :, 2] = 0.0
    scan = np.array([f.get("properties", {}).get("kind") == "scan_segment" for f in feats])
    return enu[scan], enu[~scan]


def scene_from_run(result, folder: Path, buildings: Sequence[np.ndarray] = (), traj=None) -> RunScene:
    """A batch run's scene: its trajectories and fixes from ``result`` (a PipelineResult), its map, matched
    lines and cones from the files its frontends exported into ``folder`` (the run's folder, before or after
    commit), the prior's outlines from ``buildings``. Reading the exports rather than the frontends keeps
    this writer on the far side of the one-way flow: it knows files, not frontends. ``traj``: the run's
    ``result.dense_trajectory()`` when the caller has it already (it is computed again otherwise)."""
    from ..core.rejections import LogReadError

    traj = result.dense_trajectory() if traj is None else traj
    kf = result.trajectory
    sc = RunScene(np.asarray(traj.timestamps, float), np.asarray(traj.poses, float), datum=traj.datum,
                  keyframe_times=np.asarray(kf.timestamps, float), keyframe_poses=np.asarray(kf.poses, float),
                  outlines=[np.asarray(r, float) for r in buildings], rejections=result.rejected())
    for fe in result.frontends.values():
        anchor = fe.world_anchor()
        if anchor is None:
            continue
        used = list(anchor.attached())
        every = list(getattr(anchor, "fixes", used))  # accepted when read; the gate may have removed some since
        sc.fixes_used, sc.fixes_used_cov = fix_rows(used)
        sc.fixes_rejected, sc.fixes_rejected_cov = fix_rows([f for f in every if f.factor is None])
    folder = Path(folder)
    if (folder / "map.ply").is_file():
        from .map_files import read_point_map

        try:
            sc.points = read_point_map(folder / "map.ply")
        except LogReadError as exc:
            sc.notes.append(f"map.ply left out: {exc}")
    if (folder / "building_matches.geojson").is_file() and sc.datum is not None:
        sc.segments, sc.edges = matched_lines_enu(json.loads((folder / "building_matches.geojson").read_text()),
                                                  sc.datum)
    if (folder / "cone_map.csv").is_file():
        from .cone_map_files import read_cone_map

        try:
            cm = read_cone_map(folder / "cone_map.csv")
            sc.cones, sc.cone_colours = np.asarray(cm.xyz, float).reshape(-1, 3), list(cm.colours)
        except LogReadError as exc:
            sc.notes.append(f"cone_map.csv left out: {exc}")
    return sc


# -- writing and reading ----------------------------------------------------------------------------------

def geodetic(datum: Datum, enu: np.ndarray) -> np.ndarray:
    """(N, 3) lat, lon, h of (N, 3) ENU points."""
    enu = np.asarray(enu, float).reshape(-1, 3)
    return datum.to_geodetic(enu[:, 0], enu[:, 1], enu[:, 2]).reshape(-1, 3)


def write_results_mcap(scene: RunScene, path: Path | str) -> dict[str, int]:
    """Write ``scene`` to ``path`` (replaced if there); messages per topic written.

    Layers a scene cannot give are left out and said so in the file's ``graphloc`` metadata (``notes``):
    no datum, no LocationFix (a fix is WGS84 only through a datum)."""
    import foxglove
    from foxglove import channels as ch

    times = np.asarray(scene.times, float)
    if len(times) == 0:
        raise ValueError("a run with no poses has nothing to write as MCAP")
    bad = ~np.isfinite(times) | (times < 0)
    if bad.any():
        raise ValueError(f"{int(bad.sum())} pose times are negative or not finite (first {times[bad][0]!r}); "
                         "MCAP log times are unsigned nanoseconds")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    t0 = float(times.min())
    notes = list(scene.notes)
    ctx = foxglove.Context()  # this file's own: nothing else the process logs can land in it
    writer = foxglove.open_mcap(path, allow_overwrite=True, context=ctx)
    counts: dict[str, int] = {}
    try:
        chans = {"pose": ch.PoseInFrameChannel(TOPICS["pose"], context=ctx),
                 "tf": ch.FrameTransformChannel(TOPICS["tf"], context=ctx),
                 "keyframes": ch.PosesInFrameChannel(TOPICS["keyframes"], context=ctx),
                 "rejections": foxglove.Channel(TOPICS["rejections"], schema=REJECTIONS_SCHEMA, context=ctx)}
        items: list[tuple[float, int, str, Any]] = []  # (time, order, channel, message), logged in time order

        def put(t: float, name: str, msg: Any) -> None:
            items.append((float(t), len(items), name, msg))

        # the whole-run layers first, at the first pose's time
        if len(scene.keyframe_times):
            put(t0, "keyframes", poses_in_frame(t0, scene.keyframe_poses))
        put(t0, "rejections", rejections_json(t0, scene.rejections))
        if len(scene.points):
            chans["map"] = ch.PointCloudChannel(TOPICS["map"], context=ctx)
            put(t0, "map", point_cloud(t0, scene.points))
        if scene.outlines:
            chans["buildings"] = ch.SceneUpdateChannel(TOPICS["buildings"], context=ctx)
            put(t0, "buildings", outlines_update(t0, scene.outlines))
        if len(scene.segments) or len(scene.edges):
            chans["matched_lines"] = ch.SceneUpdateChannel(TOPICS["matched_lines"], context=ctx)
            put(t0, "matched_lines", lines_update(t0, [("scan_segments", scene.segments, SCAN_RGBA),
                                                       ("prior_edges", scene.edges, EDGE_RGBA)]))
        if len(scene.cones):
            chans["cones"] = ch.SceneUpdateChannel(TOPICS["cones"], context=ctx)
            put(t0, "cones", cones_update(t0, scene.cones, scene.cone_colours))
        for t, T in zip(times, scene.poses):
            put(t, "pose", pose_in_frame(t, T))
            put(t, "tf", frame_transform(t, T))
        if scene.datum is not None:
            chans["route_fix"] = ch.LocationFixChannel(TOPICS["route_fix"], context=ctx)
            lla = geodetic(scene.datum, np.asarray(scene.poses)[:, :3, 3])
            for t, g in zip(times, lla):
                put(t, "route_fix", location_fix(t, g[0], g[1], g[2], rgba=(0.0, 0.8, 0.3, 1.0)))
            for name, rows, cov, rgba in (("gnss", scene.fixes_used, scene.fixes_used_cov, FIX_RGBA),
                                          ("gnss_rejected", scene.fixes_rejected, scene.fixes_rejected_cov,
                                           REJECTED_RGBA)):
                if not len(rows):
                    continue
                chans[name] = ch.LocationFixChannel(TOPICS[name], context=ctx)
                ok = np.isfinite(rows[:, 0]) & (rows[:, 0] >= 0)
                if not ok.all():
                    notes.append(f"{name}: {int((~ok).sum())} fixes with a time MCAP cannot hold left out")
                lla = geodetic(scene.datum, rows[ok, 1:4])
                covs = cov[ok] if len(cov) == len(rows) else [None] * int(ok.sum())  # a scene may carry none
                for r, g, c in zip(rows[ok], lla, covs):
                    put(r[0], name, location_fix(r[0], g[0], g[1], g[2], c, rgba=rgba))
        elif len(scene.fixes_used) or len(scene.fixes_rejected):
            notes.append("no datum: the GNSS fixes and the route are not written as LocationFix")
        items.sort(key=lambda it: (it[0], it[1]))
        for t, _, name, msg in items:
            chans[name].log(msg, log_time=stamp_ns(t))
            counts[TOPICS[name]] = counts.get(TOPICS[name], 0) + 1
        meta = {"frame": WORLD, "body_frame": BODY, "notes": json.dumps(notes)}
        if scene.datum is not None:
            d = scene.datum.to_dict()
            meta.update({k: repr(float(v)) for k, v in d.items() if isinstance(v, (int, float))})
            meta["datum"] = json.dumps(d)
        writer.write_metadata("graphloc", meta)
    finally:
        writer.close()
    return counts


def protobuf_decoder(schema_name: str, schema_data: bytes) -> Callable[[bytes], Any]:
    """A function bytes -> protobuf message for one ``foxglove.*`` schema (a FileDescriptorSet, as MCAP and the
    Foxglove WebSocket protocol both carry it), built with protobuf's own descriptor pool."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
    pool = descriptor_pool.DescriptorPool()
    for fd in fds.file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))
    return cls.FromString


def read_results_mcap(path: Path | str) -> tuple[dict[str, list[tuple[int, Any]]], dict[str, dict[str, str]]]:
    """Every message of an MCAP file decoded, by topic: ``(log_time_ns, message)`` in log-time order
    (protobuf messages for protobuf channels, dicts for JSON ones); and the file's metadata records."""
    from mcap.reader import make_reader

    out: dict[str, list[tuple[int, Any]]] = {}
    decoders: dict[int, Callable[[bytes], Any]] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            dec = decoders.get(channel.id)
            if dec is None:
                if channel.message_encoding == "protobuf":
                    dec = protobuf_decoder(schema.name, schema.data)
                elif channel.message_encoding == "json":
                    dec = json.loads
                else:
                    raise ValueError(f"{path}: channel {channel.topic} has encoding {channel.message_encoding!r}")
                decoders[channel.id] = dec
            out.setdefault(channel.topic, []).append((message.log_time, dec(message.data)))
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}  # the summary the reader has read
    return out, meta
