"""Rebuild a pushgen-trainer checkpoint's CNN in PyTorch.

A checkpoint is `step-XXXXXXXX.json` (metadata) plus `step-XXXXXXXX.safetensors` (weights).
The metadata's `architecture` is an ordered list of layers; each layer's `type` is one of
conv2d, avg_pool2d, relu, flatten, linear, and conv2d/linear name their `weight` and `bias`
tensors in the safetensors file. `normalisation` holds the input (per channel) and output
(per component) mean and standard deviation the network was trained with.

The last layer's width names the head. 2: the paper's regression, the normalised push. 10:
the classification head, eight action logits (in pushgen's action order) and a normalised
direction; the push is the most likely action's displacement, and for the perpendicular push
(the last action) the direction, denormalised, at 3 cm.

    model, meta = load_checkpoint("checkpoints/step-00003000.json")
    pushes = predict(model, meta, images)   # images: float32 [N, 2, 100, 100] -> [N, 2], m

Needs torch, numpy and safetensors (scripts/setup-torch.sh installs them into .venv).
"""

from __future__ import annotations

import json
import os
from typing import Any

import numpy as np
import torch
from safetensors.numpy import load_file

SUPPORTED_FORMAT = "pushgen-checkpoint"
SUPPORTED_VERSION = 1


# The fixed actions' displacements (m) in pushgen's order (`PushAction::ALL`); the last
# action, the perpendicular push, depends on the cuboid's pose.
FIXED_PUSHES = [(0.0, 0.01), (0.0, 0.02), (0.0, 0.03), (-0.01, 0.0), (-0.02, 0.0), (0.01, 0.0), (0.02, 0.0)]
PERPENDICULAR_LENGTH_M = 0.03
CLASSIFICATION_OUTPUTS = len(FIXED_PUSHES) + 1 + 2


class PushNet(torch.nn.Module):
    """The network of an architecture list, with its normalisation as buffers."""

    def __init__(self, architecture: list[dict[str, Any]], normalisation: dict[str, Any]):
        super().__init__()
        self.architecture = architecture
        self.layers = torch.nn.ModuleList()
        # Which safetensors names feed which module parameter.
        self.tensor_names: list[tuple[str, str, str]] = []
        for i, layer in enumerate(architecture):
            kind = layer["type"]
            if kind == "conv2d":
                m = torch.nn.Conv2d(
                    layer["in_channels"],
                    layer["out_channels"],
                    layer["kernel_size"],
                    stride=layer["stride"],
                    padding=layer["padding"],
                )
                self.tensor_names += [(str(i), "weight", layer["weight"]), (str(i), "bias", layer["bias"])]
            elif kind == "avg_pool2d":
                m = torch.nn.AvgPool2d(layer["kernel_size"], stride=layer["stride"])
            elif kind == "relu":
                m = torch.nn.ReLU()
            elif kind == "flatten":
                m = torch.nn.Flatten()
            elif kind == "linear":
                m = torch.nn.Linear(layer["in_features"], layer["out_features"])
                self.tensor_names += [(str(i), "weight", layer["weight"]), (str(i), "bias", layer["bias"])]
            else:
                raise ValueError(f"layer {i}: unknown type {kind!r}")
            self.layers.append(m)
        n = normalisation
        f = lambda v, shape: torch.tensor(v, dtype=torch.float32).reshape(shape)
        self.register_buffer("input_mean", f(n["input_mean"], (1, 2, 1, 1)))
        self.register_buffer("input_std", f(n["input_std"], (1, 2, 1, 1)))
        self.register_buffer("output_mean", f(n["output_mean"], (1, 2)))
        self.register_buffer("output_std", f(n["output_std"], (1, 2)))

    def forward_normalised(self, x: torch.Tensor) -> torch.Tensor:
        """Normalised images -> normalised pushes (what training fits)."""
        for m in self.layers:
            x = m(x)
        return x

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Raw images [N, 2, 100, 100] (m) -> pushes [N, 2] (m)."""
        x = (images - self.input_mean) / self.input_std
        out = self.forward_normalised(x)
        if out.shape[1] != CLASSIFICATION_OUTPUTS:
            return out * self.output_std + self.output_mean
        logits, direction = out[:, :-2], out[:, -2:] * self.output_std + self.output_mean
        chosen = logits.argmax(dim=1)
        fixed = torch.tensor(FIXED_PUSHES, dtype=torch.float32)
        length = direction.double().norm(dim=1, keepdim=True)
        perpendicular = torch.where(
            length > 1e-9, direction.double() * (PERPENDICULAR_LENGTH_M / length.clamp_min(1e-9)), direction.double()
        ).float()
        is_fixed = (chosen < len(FIXED_PUSHES)).unsqueeze(1)
        return torch.where(is_fixed, fixed[chosen.clamp_max(len(FIXED_PUSHES) - 1)], perpendicular)

    def load_weights(self, tensors: dict[str, np.ndarray]) -> None:
        """Copies the named tensors into the modules; every name must be present."""
        with torch.no_grad():
            for idx, attr, name in self.tensor_names:
                if name not in tensors:
                    raise KeyError(f"weights file has no tensor {name}")
                param = getattr(self.layers[int(idx)], attr)
                value = torch.from_numpy(np.ascontiguousarray(tensors[name]))
                if tuple(value.shape) != tuple(param.shape):
                    raise ValueError(f"tensor {name} has shape {tuple(value.shape)}, expected {tuple(param.shape)}")
                param.copy_(value)


def load_checkpoint(meta_path: str) -> tuple[PushNet, dict[str, Any]]:
    """Reads the metadata JSON and the weights beside it; returns (model in eval mode, metadata)."""
    with open(meta_path) as f:
        meta = json.load(f)
    if meta.get("format") != SUPPORTED_FORMAT or meta.get("version") != SUPPORTED_VERSION:
        raise ValueError(f"{meta_path}: not a {SUPPORTED_FORMAT} version {SUPPORTED_VERSION} checkpoint")
    model = PushNet(meta["architecture"], meta["normalisation"])
    weights = os.path.join(os.path.dirname(meta_path), meta["weights_file"])
    model.load_weights(load_file(weights))
    model.eval()
    return model, meta


def predict(model: PushNet, meta: dict[str, Any], images: np.ndarray) -> np.ndarray:
    """float32 images [N, 2, 100, 100] -> pushes [N, 2] in m."""
    with torch.no_grad():
        return model(torch.from_numpy(np.ascontiguousarray(images, dtype=np.float32))).numpy()


def main() -> None:
    import argparse

    from safetensors.numpy import save_file

    p = argparse.ArgumentParser(description="Run a checkpoint's model on images from a safetensors file.")
    p.add_argument("checkpoint", help="step-XXXXXXXX.json")
    p.add_argument("images", help="safetensors file with a float32 tensor 'images' [N, 2, 100, 100]")
    p.add_argument("out", help="safetensors file to write the tensor 'pushes' [N, 2] to")
    a = p.parse_args()
    model, meta = load_checkpoint(a.checkpoint)
    images = load_file(a.images)["images"]
    save_file({"pushes": predict(model, meta, images).astype(np.float32)}, a.out)


if __name__ == "__main__":
    main()
