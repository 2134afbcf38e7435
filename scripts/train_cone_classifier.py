"""Train the cone colour classifiers on simulated data and write weights + metadata to data/models/.

    .venv/bin/python scripts/train_cone_classifier.py [--train small_track] [--test FSDS_Training] [--frames 150]

1. Camera: windows cut from full frames rendered by graphloc.sim's TrackCamera, the way the landmark
   frontend cuts them around LiDAR detections (graphloc.landmarks.camera_colour, centres moved by a
   LiDAR-like error), around the cones of the training layout (labels blue, yellow, orange; big
   orange counts as orange) and around random spots of tarmac at least 1 m from any cone (label
   none), resampled to --size (32); 4 conv + 2 FC network (KTH thesis). ``--only camera`` leaves the
   intensity MLP as it is.
2. LiDAR: VLP-16 sweeps of the same scene, clusters from graphloc.landmarks.detection.detect_3d,
   labelled by the nearest true cone; an MLP on the (height, intensity) histogram.
Both are scored on a held-out layout (other track, other seed): accuracy, confusion matrix,
latency per patch / per cluster; the numbers go into the JSON beside each weights file.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
LAYOUTS = REPO.parent / "shared" / "data" / "fs_cone_tracks_eufs" / "csv"
OUT = REPO / "data" / "models"


def _scene(layout: str, seed: int):
    from graphloc.config.sim import TrackSimConfig
    from graphloc.sim.track import build_track_scene

    cfg = TrackSimConfig(laps=1, seed=seed)
    cfg.camera.patch_size = 128
    sc, lay, heights = build_track_scene(LAYOUTS / f"{layout}.csv", cfg)
    return cfg, sc, lay, heights


def camera_data(layout: str, frames: int, seed: int, size: int, jitter_m: float = 0.05) -> tuple[np.ndarray, np.ndarray]:
    """Windows cut from full simulated frames (graphloc.sim.camera.TrackCamera) exactly as the landmark
    frontend cuts them (graphloc.landmarks.camera_colour): centre half a cone height above the body
    frame's ground plane at the cone's position, moved by a LiDAR-like error (``jitter_m`` sigma in x and
    y), 1.4 cone heights tall (a big cone's window as big or as small, at even odds: the frontend knows
    the size only where the returns tell it), sampled at ``size`` x ``size``. Negatives: the same windows around random
    tarmac spots at least 1 m from any cone (label none)."""
    from scipy.spatial import cKDTree

    from graphloc.landmarks.camera_classifier import CAMERA_CLASSES
    from graphloc.landmarks.camera_colour import cut_patches, project, window_boxes
    from graphloc.sim.camera import _BODY_T_OPT, TrackCamera, intrinsics

    cfg, sc, lay, heights = _scene(layout, seed)
    rng = np.random.default_rng(seed)
    z = sc.terrain.height(lay.xy)
    cam = TrackCamera(cfg.camera, sc.world, np.column_stack([lay.xy, z]), lay.tags, heights, sc.terrain.height, rng,
                      strip=False)
    K = intrinsics(cfg.camera)
    M = cfg.camera.mount.matrix()
    opt = M.copy()
    opt[:3, :3] = M[:3, :3] @ _BODY_T_OPT
    lo, hi = lay.xy.min(axis=0) - 5, lay.xy.max(axis=0) + 5
    cand = rng.uniform(lo, hi, size=(20000, 2))
    cand = cand[cKDTree(lay.xy).query(cand)[0] > 1.0][:3000]
    spots = np.vstack([lay.xy, cand])
    tags = np.concatenate([["orange" if t == "big_orange" else str(t) for t in lay.tags], ["none"] * len(cand)])
    true_h = np.concatenate([heights, np.full(len(cand), 0.325)])
    small = float(heights.min())
    X, y = [], []
    for t in rng.uniform(0, sc.drive.duration, frames):
        # the frontend cuts a big cone's window only where the LiDAR's returns told it big; where both sizes
        # fit it cuts the small cone's: big cones' windows here are either, at even odds
        h = np.where(rng.random(len(true_h)) < 0.5, true_h, small)
        W = sc.drive.poses(np.array([t]))[0]
        frame = cam.frame(W @ M)
        body = (np.linalg.inv(W)[:3, :3] @ np.column_stack([spots, np.zeros(len(spots))]).T).T + np.linalg.inv(W)[:3, 3]
        c = np.column_stack([body[:, :2] + rng.normal(0.0, jitter_m, (len(body), 2)), 0.5 * h])
        uv, zc = project(K, opt, c)
        boxes = window_boxes(uv, zc, h, K[1, 1])
        half = boxes[:, 2] / 2
        ok = ((zc > 0.3) & (zc < cfg.camera.max_range) & (boxes[:, 2] >= 8) & (boxes[:, 0] - half >= 0)
              & (boxes[:, 0] + half <= cfg.camera.width) & (boxes[:, 1] - half >= 0) & (boxes[:, 1] + half <= cfg.camera.height))
        cones = np.where(ok[:len(lay.xy)])[0]
        neg = len(lay.xy) + np.where(ok[len(lay.xy):])[0]
        pick = np.concatenate([rng.permutation(cones)[:6], rng.permutation(neg)[:3]]).astype(int)
        if not len(pick):
            continue
        X.append((cut_patches(frame, boxes[pick], size).numpy() * 255).round().astype(np.uint8))
        y += [CAMERA_CLASSES.index(tags[k]) for k in pick]
    return np.concatenate(X).transpose(0, 2, 3, 1), np.array(y, dtype=np.int64)


def lidar_data(layout: str, sweeps: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    from scipy.spatial import cKDTree

    from graphloc.config.landmarks import LandmarkConfig
    from graphloc.config.sim import Extrinsic, lidar_preset
    from graphloc.core.rejections import Rejections
    from graphloc.landmarks import CLASSES
    from graphloc.landmarks.colour import profile_features
    from graphloc.landmarks.detection import detect_3d
    from graphloc.sim.lidar import LidarModel
    from graphloc.types import LidarScan

    cfg, sc, lay, _ = _scene(layout, seed)
    lc = lidar_preset("vlp16", mount=Extrinsic(xyz=(0.0, 0.0, 1.2)))
    model, M = LidarModel(lc), lc.mount.matrix()
    lcfg = LandmarkConfig()
    rng = np.random.default_rng(seed + 1)
    tree = cKDTree(lay.xy)
    X, y = [], []
    rej = Rejections()
    for t in rng.uniform(0, sc.drive.duration - 0.2, sweeps):
        sw = model.sweep(sc.world, lambda tt: sc.drive.sensor_poses(tt, M), float(t), rng)
        scan = LidarScan(t=float(t), points=sw.points, intensity=sw.intensity, point_times=float(t) + sw.t_offset)
        for d in detect_3d(scan, lcfg.detection, lcfg.cone, rej):
            P = sc.drive.sensor_poses(np.array([d.t]), M)[0]
            w = P[:3, :3] @ d.position + P[:3, 3]
            dist, j = tree.query(w[:2])
            if dist < 0.4:
                X.append(profile_features(d.heights, d.intensity))
                y.append(CLASSES.index(str(lay.tags[j])))
    return np.array(X, dtype=np.float32), np.array(y, dtype=np.int64)


def train(net, X, y, epochs: int, lr: float, batch: int, seed: int, prep=None):
    import torch

    torch.manual_seed(seed)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    counts = np.bincount(y, minlength=net[-1].out_features).astype(np.float64)
    w = torch.as_tensor(np.where(counts > 0, len(y) / np.maximum(counts, 1) / len(counts), 0.0), dtype=torch.float32)
    loss_fn = torch.nn.CrossEntropyLoss(weight=w)
    rng = np.random.default_rng(seed)
    for _ in range(epochs):
        net.train()
        for idx in np.array_split(rng.permutation(len(y)), max(1, len(y) // batch)):
            xb = prep(X[idx]) if prep else torch.as_tensor(X[idx])
            opt.zero_grad()
            loss = loss_fn(net(xb), torch.as_tensor(y[idx]))
            loss.backward()
            opt.step()
    net.eval()
    return net


def evaluate(predict, X, y, n_classes: int, per_item_timer) -> dict:
    p = predict(X).argmax(axis=1)
    conf = np.zeros((n_classes, n_classes), dtype=int)
    for a, b in zip(y, p):
        conf[a, b] += 1
    return {"n": int(len(y)), "accuracy": float((p == y).mean()), "confusion_true_by_predicted": conf.tolist(),
            "latency_ms_per_item": per_item_timer()}


def main() -> None:
    import torch

    ap = argparse.ArgumentParser()
    ap.add_argument("--train", default="small_track")
    ap.add_argument("--test", default="FSDS_Training")
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--sweeps", type=int, default=150)
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", type=int, default=32, help="camera CNN input size (windows are resampled to it)")
    ap.add_argument("--only", choices=["both", "camera", "lidar"], default="both")
    ap.add_argument("--out", type=Path, default=OUT)
    a = ap.parse_args()
    torch.set_num_threads(2)
    a.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    if a.only != "lidar":
        train_camera(a, t0)
    if a.only != "camera":
        train_lidar(a)
    print(f"total {time.perf_counter() - t0:.1f} s")


def train_camera(a, t0: float) -> None:
    import torch

    from graphloc.landmarks.camera_classifier import CAMERA_CLASSES, build_cone_net, to_tensor

    Xc, yc = camera_data(a.train, a.frames, a.seed, a.size)
    Xct, yct = camera_data(a.test, a.frames // 2, a.seed + 100, a.size)
    print(f"camera patches: train {len(yc)} {np.bincount(yc, minlength=4).tolist()}, test {len(yct)} "
          f"{np.bincount(yct, minlength=4).tolist()} ({time.perf_counter() - t0:.1f} s)", flush=True)
    width = 8
    net = train(build_cone_net(width, a.size), Xc, yc, a.epochs, 2e-3, 32, a.seed, prep=lambda x: to_tensor(x, a.size))

    def cam_pred(X):
        with torch.no_grad():
            return torch.softmax(net(to_tensor(X, a.size)), dim=1).numpy()

    def cam_latency():
        one = Xct[:1]
        cam_pred(one)
        ts = []
        for _ in range(50):
            s = time.perf_counter()
            cam_pred(one)
            ts.append((time.perf_counter() - s) * 1e3)
        return {"p50": float(np.median(ts)), "p99": float(np.percentile(ts, 99))}

    ev = evaluate(cam_pred, Xct, yct, 4, cam_latency)
    torch.save(net.state_dict(), a.out / "cone_camera_cnn.pt")
    meta = {"model": f"4 conv (3x3, ReLU, max-pool) + 2 FC, {a.size}x{a.size} RGB windows cut from full frames",
            "width": width, "input_size": a.size, "classes": list(CAMERA_CLASSES),
            "train": {"layout": a.train, "seed": a.seed, "frames": a.frames, "n": int(len(yc)),
                      "per_class": np.bincount(yc, minlength=4).tolist(), "epochs": a.epochs},
            "held_out": {"layout": a.test, "seed": a.seed + 100, **ev}, "torch": torch.__version__,
            "camera": "TrackSimConfig default (640x360, fx 450), window centres moved by 0.05 m sigma",
            "command": "scripts/train_cone_classifier.py " + " ".join(f"--{k} {v}" for k, v in vars(a).items() if k != "out")}
    (a.out / "cone_camera_cnn.json").write_text(json.dumps(meta, indent=1))
    print(f"camera CNN: held-out accuracy {ev['accuracy']:.3f} on {ev['n']}; confusion {ev['confusion_true_by_predicted']}; "
          f"latency {ev['latency_ms_per_item']}", flush=True)


def train_lidar(a) -> None:
    import torch

    from graphloc.landmarks import CLASSES
    from graphloc.landmarks.colour import IntensityClassifier

    Xl, yl = lidar_data(a.train, a.sweeps, a.seed)
    Xlt, ylt = lidar_data(a.test, a.sweeps, a.seed + 100)
    print(f"lidar clusters: train {len(yl)} {np.bincount(yl, minlength=4).tolist()}, test {len(ylt)} "
          f"{np.bincount(ylt, minlength=4).tolist()}", flush=True)
    hidden = 32
    mlp = train(IntensityClassifier.build(hidden), Xl, yl, 200, 3e-3, 64, a.seed)

    def li_pred(X):
        with torch.no_grad():
            return torch.softmax(mlp(torch.as_tensor(X)), dim=1).numpy()

    def li_latency():
        ts = []
        for _ in range(200):
            s = time.perf_counter()
            li_pred(Xlt[:1])
            ts.append((time.perf_counter() - s) * 1e3)
        return {"p50": float(np.median(ts)), "p99": float(np.percentile(ts, 99))}

    evl = evaluate(li_pred, Xlt, ylt, 4, li_latency)
    torch.save(mlp.state_dict(), a.out / "cone_intensity_mlp.pt")
    meta = {"model": "MLP 66-32-32-4 on the 8x8 (height above ground, intensity) histogram + top height + log n",
            "hidden": hidden, "classes": list(CLASSES), "lidar": "vlp16 at 1.2 m (TrackSimConfig default)",
            "train": {"layout": a.train, "seed": a.seed, "sweeps": a.sweeps, "n": int(len(yl)),
                      "per_class": np.bincount(yl, minlength=4).tolist(), "epochs": 200},
            "held_out": {"layout": a.test, "seed": a.seed + 100, **evl}, "torch": torch.__version__}
    (a.out / "cone_intensity_mlp.json").write_text(json.dumps(meta, indent=1))
    print(f"intensity MLP: held-out accuracy {evl['accuracy']:.3f} on {evl['n']}; confusion "
          f"{evl['confusion_true_by_predicted']}; latency {evl['latency_ms_per_item']}", flush=True)


if __name__ == "__main__":
    main()
