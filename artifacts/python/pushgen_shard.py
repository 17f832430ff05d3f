"""Open a pushgen shard as dense numpy arrays, whatever its format version.

    from pushgen_shard import load_shard
    t = load_shard("campaigns/ID/shards/6x14/000000-000010.safetensors")

``t`` maps the seven tensor names of the dense layout to arrays: ``observations`` float32
[N, 2, 100, 100] (channel-major depth image, metres), ``actions`` [N, 2], ``states`` [N, 5],
``q_values`` [N, 8] (float32), and ``state_index``, ``sequence_ids``, ``step_ids`` [N] (int64).
Version 2 shards (what pushgen writes) store only each image's set pixels
(``pixel_offsets``, ``pixel_index``, ``pixel_values``); they are scattered back into the same
dense arrays a version 1 shard holds, bit for bit. ``load_shard_metadata`` gives the
``__metadata__``. The format is docs/SERVICE-CONTRACT.md, "Shard format".
"""

import numpy as np
from safetensors import safe_open
from safetensors.numpy import load_file

SIDE = 100
DENSE = ("observations", "actions", "states", "q_values", "state_index", "sequence_ids", "step_ids")


def load_shard_metadata(path):
    """The shard's ``__metadata__`` (format, version, size_cm, sequence_begin, sequence_end)."""
    with safe_open(path, framework="np") as f:
        return f.metadata()


def load_shard(path):
    """The shard's records as the dense arrays of the version 1 layout (see the module doc)."""
    meta = load_shard_metadata(path) or {}
    if meta.get("format") != "pushgen-shard":
        raise ValueError(f"{path}: not a pushgen shard (format {meta.get('format')!r})")
    tensors = load_file(path)
    version = meta.get("version")
    if version == "1":
        return {name: tensors[name] for name in DENSE}
    if version != "2":
        raise ValueError(f"{path}: shard format version {version}; this reader knows 1 and 2")
    offsets = tensors["pixel_offsets"]
    index = tensors["pixel_index"].astype(np.int64)
    values = tensors["pixel_values"]
    n = offsets.shape[0] - 1
    record = np.repeat(np.arange(n), np.diff(offsets))
    observations = np.zeros((n, 2, SIDE, SIDE), dtype=np.float32)
    row, col = index // SIDE, index % SIDE
    observations[record, 0, row, col] = values[:, 0]
    observations[record, 1, row, col] = values[:, 1]
    out = {name: tensors[name] for name in DENSE if name != "observations"}
    out["observations"] = observations
    return out
