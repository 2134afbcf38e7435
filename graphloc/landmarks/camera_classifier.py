"""Camera patch colour classifier: the KTH thesis' best network, 4 conv + 2 fully connected layers.

Input 128x128 RGB patches around a cone candidate; classes blue, yellow, orange (small and big
orange alike: the camera tells colour, the LiDAR tells size), none. Trained on simulated patches by
``scripts/train_cone_classifier.py``; weights and their training metadata live in data/models/.
torch is imported only inside these functions (the stack note: 1.6 s at import).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

__all__ = ["CAMERA_CLASSES", "PATCH", "build_cone_net", "CameraConeClassifier", "DEFAULT_CAMERA_WEIGHTS", "to_tensor"]

CAMERA_CLASSES = ("blue", "yellow", "orange", "none")
PATCH = 128
DEFAULT_CAMERA_WEIGHTS = Path(__file__).resolve().parents[2] / "data" / "models" / "cone_camera_cnn.pt"


def build_cone_net(width: int = 8):
    """4 x (conv 3x3, ReLU, max-pool 2) -> 8x8 maps -> FC 64 -> FC 4."""
    import torch.nn as nn

    c = [3, width, 2 * width, 4 * width, 4 * width]
    layers = []
    for a, b in zip(c[:-1], c[1:]):
        layers += [nn.Conv2d(a, b, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2)]
    return nn.Sequential(*layers, nn.Flatten(), nn.Linear(c[-1] * (PATCH // 16) ** 2, 64), nn.ReLU(),
                         nn.Linear(64, len(CAMERA_CLASSES)))


def to_tensor(patches: np.ndarray):
    """(n, H, W, 3) uint8 -> (n, 3, 128, 128) float in [0, 1], resized (bilinear) if needed."""
    import torch
    import torch.nn.functional as F

    x = torch.as_tensor(np.ascontiguousarray(patches), dtype=torch.float32).permute(0, 3, 1, 2) / 255.0
    if x.shape[-1] != PATCH or x.shape[-2] != PATCH:
        x = F.interpolate(x, size=(PATCH, PATCH), mode="bilinear", align_corners=False)
    return x


class CameraConeClassifier:
    def __init__(self, weights: Path | str = DEFAULT_CAMERA_WEIGHTS) -> None:
        import torch

        path = Path(weights)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no camera classifier weights (run scripts/train_cone_classifier.py)")
        meta_path = path.with_suffix(".json")
        self.meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
        self.net = build_cone_net(int(self.meta.get("width", 8)))
        self.net.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
        self.net.eval()

    def predict(self, patches: np.ndarray) -> np.ndarray:
        """Probabilities (n, 4) over CAMERA_CLASSES for (n, H, W, 3) uint8 patches."""
        import torch

        with torch.no_grad():
            return torch.softmax(self.net(to_tensor(patches)), dim=1).numpy()
