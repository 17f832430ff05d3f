"""torch.optim.Adam on given parameters and per-step gradients: the reference that
trainer/tests/adam_matches_torch.rs compares the Rust Adam (trainer/src/adam.rs) with.

Reads JSON on stdin:
    {"lr": float, "beta1": float, "beta2": float, "eps": float,
     "params": [{"name": str, "shape": [int], "values": [float]}],
     "grads": [[[float] for each parameter] for each step]}
Writes JSON on stdout:
    {"torch": version,
     "steps": [{name: {"param": [float], "exp_avg": [float], "exp_avg_sq": [float]}}
               for each step]}
Every tensor is float32, flattened in row-major order. Each step sets the gradients given for
it and calls `Adam.step()` once.
"""

import json
import sys

import torch


def flat(t: torch.Tensor) -> list[float]:
    # float32 -> Python float is exact, and json writes the shortest repr that reads back
    # to the same double, so the Rust side gets the very float32 torch computed.
    return t.detach().reshape(-1).tolist()


def main() -> None:
    spec = json.load(sys.stdin)
    names = [p["name"] for p in spec["params"]]
    params = [
        torch.tensor(p["values"], dtype=torch.float32).reshape(p["shape"]).requires_grad_()
        for p in spec["params"]
    ]
    # foreach=False: the per-tensor implementation (`_single_tensor_adam`), which
    # trainer/src/adam.rs transcribes op for op; it is also what torch picks on CPU.
    adam = torch.optim.Adam(
        params,
        lr=spec["lr"],
        betas=(spec["beta1"], spec["beta2"]),
        eps=spec["eps"],
        foreach=False,
    )
    steps = []
    for grads in spec["grads"]:
        for p, g in zip(params, grads, strict=True):
            p.grad = torch.tensor(g, dtype=torch.float32).reshape(p.shape)
        adam.step()
        steps.append(
            {
                name: {
                    "param": flat(p),
                    "exp_avg": flat(adam.state[p]["exp_avg"]),
                    "exp_avg_sq": flat(adam.state[p]["exp_avg_sq"]),
                }
                for name, p in zip(names, params, strict=True)
            }
        )
    json.dump({"torch": torch.__version__, "steps": steps}, sys.stdout)


if __name__ == "__main__":
    main()
