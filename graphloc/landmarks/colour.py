"""Cone colour from the LiDAR alone: the intensity of the stripes.

FSG cones carry a stripe of another material (graphloc.sim.cones): blue and orange a white one
(bright returns over a dark or medium body), yellow a black one (dark band over a bright body), the
big orange cone two white ones on a taller body. A 2D scanner sees one height: at 0.18 m it cuts the
stripe band, so dark means yellow and bright means blue or orange (the rule below). A 3D LiDAR sees
intensity against height above the ground; a small MLP (torch) classifies the normalised
(height, intensity) histogram of a cluster, trained by ``scripts/train_cone_classifier.py``.
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path
from typing import Optional

import numpy as np

from . import CLASSES

__all__ = ["planar_probs", "profile_features", "profile_features_all", "IntensityClassifier", "DEFAULT_INTENSITY_WEIGHTS", "N_FEATURES",
           "combine"]

MODELS = Path(__file__).resolve().parents[2] / "data" / "models"
DEFAULT_INTENSITY_WEIGHTS = MODELS / "cone_intensity_mlp.pt"
H_EDGES = np.linspace(0.0, 0.56, 9)
I_EDGES = np.linspace(0.0, 256.0, 9)
N_FEATURES = (len(H_EDGES) - 1) * (len(I_EDGES) - 1) + 2


def planar_probs(intensity: Optional[np.ndarray], dark: float, bright: float) -> Optional[np.ndarray]:
    """2D scan at stripe height: mean intensity below ``dark`` -> yellow, above ``bright`` -> blue or
    orange (equal odds), in between -> unknown (None)."""
    if intensity is None or len(intensity) == 0:
        return None
    m = float(np.mean(intensity))
    if m < dark:
        return np.array([0.05, 0.85, 0.05, 0.05])
    if m > bright:
        return np.array([0.45, 0.05, 0.40, 0.10])
    return None


def profile_features(heights: np.ndarray, intensity: np.ndarray) -> np.ndarray:
    """Normalised 8x8 (height above ground, intensity) histogram, the top height and log point count."""
    return profile_features_all([heights], [intensity])[0]


def profile_features_all(heights: list[np.ndarray], intensity: list[np.ndarray]) -> np.ndarray:
    """:func:`profile_features` of each cluster, (C, N_FEATURES): one pass over all their returns.

    Why together: np.histogram2d costs 0.2 ms a cluster in per-call overhead, and even binned by hand
    each cluster paid ~60 us of numpy calls; a sweep has a dozen clusters."""
    C = len(heights)
    n = np.array([len(h) for h in heights], dtype=np.int64)
    out = np.zeros((C, N_FEATURES), dtype=np.float64)
    if C == 0:
        return out.astype(np.float32)
    hgt = np.concatenate([np.asarray(h, dtype=np.float64).ravel() for h in heights])
    inten = np.concatenate([np.asarray(i, dtype=np.float64).ravel() for i in intensity])
    if len(inten) != len(hgt):
        raise ValueError(f"{len(hgt)} heights but {len(inten)} intensities")
    nh, ni = len(H_EDGES) - 1, len(I_EDGES) - 1
    ih = np.searchsorted(H_EDGES, np.clip(hgt, 0, H_EDGES[-1] - 1e-6), side="right") - 1
    ii = np.searchsorted(I_EDGES, np.clip(inten, 0, 255.9), side="right") - 1
    owner = np.repeat(np.arange(C), n)
    hist = np.bincount(owner * (nh * ni) + ih * ni + ii, minlength=C * nh * ni).reshape(C, nh * ni)
    out[:, :nh * ni] = hist / np.maximum(1, n)[:, None]
    has = n > 0
    if has.any():
        starts = np.cumsum(n) - n
        out[has, nh * ni] = np.maximum.reduceat(hgt, starts[has])
    out[:, nh * ni + 1] = np.log1p(n)
    return out.astype(np.float32)


def _mlp(n_in: int, n_hidden: int, n_out: int):
    import torch.nn as nn

    return nn.Sequential(nn.Linear(n_in, n_hidden), nn.ReLU(), nn.Linear(n_hidden, n_hidden), nn.ReLU(),
                         nn.Linear(n_hidden, n_out))


class IntensityClassifier:
    """The 3D intensity-profile MLP: features of :func:`profile_features` -> probabilities over CLASSES."""

    def __init__(self, weights: Path | str = DEFAULT_INTENSITY_WEIGHTS) -> None:
        import torch

        path = Path(weights)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no intensity classifier weights (run scripts/train_cone_classifier.py)")
        state = torch.load(path, map_location="cpu", weights_only=True)
        meta = json.loads(path.with_suffix(".json").read_text()) if path.with_suffix(".json").is_file() else {}
        self.hidden = int(meta.get("hidden", 32))
        self.net = _mlp(N_FEATURES, self.hidden, len(CLASSES))
        self.net.load_state_dict(state)
        self.net.eval()
        self.meta = meta

    @staticmethod
    def build(hidden: int = 32):
        return _mlp(N_FEATURES, hidden, len(CLASSES))

    def predict(self, feats: np.ndarray) -> np.ndarray:
        import torch

        with torch.no_grad():
            x = torch.as_tensor(np.atleast_2d(feats), dtype=torch.float32)
            return torch.softmax(self.net(x), dim=1).numpy()


@lru_cache(maxsize=4)
def load_intensity_classifier(path: str) -> IntensityClassifier:
    return IntensityClassifier(path)


def combine(log_evidence: np.ndarray) -> np.ndarray:
    """Probabilities from summed log-probabilities (independent sightings of one landmark)."""
    e = log_evidence - np.max(log_evidence)
    p = np.exp(e)
    return p / p.sum()
