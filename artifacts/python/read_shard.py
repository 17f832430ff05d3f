#!/usr/bin/env python3
"""Read a pushgen shard with ``pushgen_shard.load_shard`` and print what it holds as one JSON object.

Usage: read_shard.py SHARD.safetensors

Prints the ``__metadata__``, each dense tensor's dtype, shape, sha256 of its little-endian
bytes and the float64 sum of its values, a few observation pixels by [record, channel, row,
col] index, and every record's ids, action, state and Q-values. The Rust test
``artifacts/tests/python_shard.rs`` compares this with what the Rust reader sees.
"""

import hashlib
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from pushgen_shard import load_shard, load_shard_metadata  # noqa: E402


def describe(path):
    tensors = load_shard(path)
    out = {"metadata": load_shard_metadata(path), "tensors": {}}
    for name, arr in sorted(tensors.items()):
        little = np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("<"))
        out["tensors"][name] = {
            "dtype": str(arr.dtype),
            "shape": list(arr.shape),
            "sha256": hashlib.sha256(little.tobytes()).hexdigest(),
            "sum": float(arr.astype(np.float64).sum()),
        }
    obs = tensors["observations"]
    n = obs.shape[0]
    probes = [(0, 0, 0, 0), (n - 1, 1, 37, 61), (n // 2, 0, 99, 3), (n // 3, 1, 50, 50)]
    out["probes"] = [
        {"index": list(p), "value": float(obs[p])} for p in probes if n > 0
    ]
    out["records"] = [
        {
            "sequence_id": int(tensors["sequence_ids"][i]),
            "step_id": int(tensors["step_ids"][i]),
            "state_index": int(tensors["state_index"][i]),
            "action": tensors["actions"][i].tolist(),
            "state": tensors["states"][i].tolist(),
            "q_values": tensors["q_values"][i].tolist(),
        }
        for i in range(n)
    ]
    return out


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    print(json.dumps(describe(sys.argv[1])))
