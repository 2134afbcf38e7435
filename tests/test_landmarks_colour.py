"""Colour classifiers: the 2D stripe rule, the shipped camera CNN and intensity MLP (weights + metadata)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from graphloc.landmarks import CLASSES
from graphloc.landmarks.colour import N_FEATURES, planar_probs, profile_features

MODELS = Path(__file__).resolve().parents[1] / "data" / "models"
LAYOUT = Path(__file__).resolve().parents[1] / "data" / "sim" / "small_track.csv"


def test_planar_rule():
    assert CLASSES[int(np.argmax(planar_probs(np.array([12.0, 15.0]), 30, 100)))] == "yellow"
    p = planar_probs(np.array([210.0]), 30, 100)
    assert p[CLASSES.index("yellow")] < 0.1 and p.sum() == pytest.approx(1.0)
    assert planar_probs(np.array([60.0]), 30, 100) is None and planar_probs(None, 30, 100) is None


def test_profile_features_shape_and_normalisation():
    f = profile_features(np.array([0.05, 0.15, 0.25]), np.array([50.0, 220.0, 50.0]))
    assert f.shape == (N_FEATURES,) and f[:-2].sum() == pytest.approx(1.0)
    assert f[-2] == pytest.approx(0.25) and f[-1] == pytest.approx(np.log1p(3))


@pytest.mark.parametrize("name", ["cone_camera_cnn", "cone_intensity_mlp"])
def test_shipped_weights_metadata(name):
    meta = json.loads((MODELS / f"{name}.json").read_text())
    conf = np.array(meta["held_out"]["confusion_true_by_predicted"])
    assert conf.sum() == meta["held_out"]["n"] > 100
    assert meta["held_out"]["accuracy"] == pytest.approx(np.trace(conf) / conf.sum())
    assert meta["held_out"]["layout"] != meta["train"]["layout"]
    assert (MODELS / f"{name}.pt").stat().st_size < 1_000_000


def test_camera_cnn_on_fresh_patches():
    from graphloc.config.sim import TrackSimConfig
    from graphloc.landmarks.camera_classifier import CAMERA_CLASSES, CameraConeClassifier
    from graphloc.sim.camera import ConeCamera
    from graphloc.sim.track import build_track_scene

    cfg = TrackSimConfig(laps=1, seed=7)
    cfg.camera.patch_size = 128
    sc, lay, heights = build_track_scene(LAYOUT, cfg)
    cam = ConeCamera(cfg.camera, sc.world, np.column_stack([lay.xy, sc.terrain.height(lay.xy)]), lay.tags, heights,
                     np.random.default_rng(7))
    clf = CameraConeClassifier()
    ok = n = 0
    for t in (2.0, 6.0, 10.0):
        rgb, labels = cam(t, sc.drive.sensor_poses(np.array([t]), cfg.camera.mount.matrix())[0])
        patches = np.stack([rgb[:, lab["column"]:lab["column"] + 128] for lab in labels])
        pred = clf.predict(patches).argmax(axis=1)
        truth = [CAMERA_CLASSES.index("orange" if lab["tag"] == "big_orange" else lab["tag"]) for lab in labels]
        ok += int((pred == np.array(truth)).sum())
        n += len(labels)
    assert n > 10 and ok / n > 0.85


def test_profile_features_of_many_clusters_are_each_clusters_own():
    rng = np.random.default_rng(5)
    H = [rng.uniform(-0.1, 0.7, n) for n in (1, 7, 40)] + [np.zeros(0)] + [rng.uniform(0, 0.5, 12)]
    Ii = [rng.uniform(-5, 300, len(h)) for h in H]
    from graphloc.landmarks.colour import profile_features_all
    F = profile_features_all(H, Ii)
    assert F.shape == (5, N_FEATURES)
    for f, h, i in zip(F, H, Ii):
        if len(h):
            one = profile_features(h, i)
            np.testing.assert_array_equal(f, one)
            assert f[:-2].sum() == pytest.approx(1.0) and f[-2] == pytest.approx(h.max(), rel=1e-6)
    assert F[3, :-1].sum() == 0 and F[3, -1] == 0  # an empty cluster: no histogram, no top, log1p(0)
