"""Camera patch colour classifier: the KTH thesis' best network, 4 conv + 2 fully connected layers.

Input square RGB patches around a cone candidate (the size is in the weights' metadata,
``input_size``: 32 for the shipped weights, trained on windows cut from full camera frames the way
``camera_colour`` cuts them; 128 when the metadata does not say); classes blue, yellow, orange (small and big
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


def build_cone_net(width: int = 8, size: int = PATCH):
    """4 x (conv 3x3, ReLU, max-pool 2) -> (size / 16)^2 maps -> FC 64 -> FC 4."""
    import torch.nn as nn

    c = [3, width, 2 * width, 4 * width, 4 * width]
    layers = []
    for a, b in zip(c[:-1], c[1:]):
        layers += [nn.Conv2d(a, b, 3, padding=1), nn.ReLU(), nn.MaxPool2d(2)]
    return nn.Sequential(*layers, nn.Flatten(), nn.Linear(c[-1] * (size // 16) ** 2, 64), nn.ReLU(),
                         nn.Linear(64, len(CAMERA_CLASSES)))


def to_tensor(patches: np.ndarray, size: int = PATCH):
    """(n, H, W, 3) uint8 -> (n, 3, size, size) float in [0, 1], resized (bilinear) if needed."""
    import torch

    x = torch.as_tensor(np.ascontiguousarray(patches), dtype=torch.float32).permute(0, 3, 1, 2) / 255.0
    return _resized(x, size)


def _resized(x, size: int):
    """An (n, 3, H, W) tensor at (n, 3, size, size): antialiased bilinear, unchanged when already that size."""
    import torch.nn.functional as F

    if x.shape[-1] != size or x.shape[-2] != size:
        x = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)
    return x


class CameraConeClassifier:
    def __init__(self, weights: Path | str = DEFAULT_CAMERA_WEIGHTS) -> None:
        import torch

        path = Path(weights)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no camera classifier weights (run scripts/train_cone_classifier.py)")
        meta_path = path.with_suffix(".json")
        self.meta = json.loads(meta_path.read_text()) if meta_path.is_file() else {}
        self.size = int(self.meta.get("input_size", PATCH))
        self.net = build_cone_net(int(self.meta.get("width", 8)), self.size)
        self.net.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
        self.net.eval()

    def predict(self, patches: np.ndarray) -> np.ndarray:
        """Probabilities (n, 4) over CAMERA_CLASSES for (n, H, W, 3) uint8 patches."""
        return self.predict_tensor(to_tensor(patches, self.size))

    def predict_tensor(self, x) -> np.ndarray:
        """Probabilities (n, 4) for an (n, 3, S, S) float tensor in [0, 1] (resized to the input size if needed)."""
        import torch

        with torch.no_grad():
            return torch.softmax(self.net(_resized(x, self.size)), dim=1).numpy()
