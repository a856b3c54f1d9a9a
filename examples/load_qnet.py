"""Load an rdattack learner's Q-network with numpy and safetensors alone.

A checkpoint folder (`runs/<run>/checkpoint`) holds `tensors.safetensors` (online and target
weights, Adam moments; f32) and `probe.safetensors` (an observation the learner saw, `obs`,
its Q-values for it, `q`, and the input divisor). This script rebuilds the online network's
forward pass in numpy, runs it on the probe observation and prints both sets of Q-values.

    python examples/load_qnet.py runs/<run>/checkpoint [--tolerance 1e-5]

Exit status 1 when any Q-value differs from the learner's by more than the tolerance.

The network (learner/src/net.rs): a dueling head, Q = V + A - mean(A), on either the Nature
CNN (conv 32x8x8 stride 4, 64x4x4 stride 2, 64x3x3 stride 1, each with ReLU; then a hidden
layer of 512 units per stream) or an MLP (two hidden layers with ReLU; linear heads).
"""

import argparse
import sys
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file


def conv2d(x, w, b, stride):
    """x: [C, H, W]; w: [O, C, kh, kw]; no padding."""
    _, kh, kw = w.shape[1:]
    win = np.lib.stride_tricks.sliding_window_view(x, (kh, kw), axis=(1, 2))[:, ::stride, ::stride]
    # win: [C, Ho, Wo, kh, kw] -> [O, Ho, Wo]
    return np.einsum("chwij,ocij->ohw", win, w, optimize=True) + b[:, None, None]


def linear(x, net, name):
    return net[f"{name}.weight"] @ x + net[f"{name}.bias"]


def relu(x):
    return np.maximum(x, 0.0)


def q_values(net, obs):
    """Q-values of one observation `obs` ([C, H, W], already divided)."""
    if "c1.weight" in net:
        x = obs
        for name, stride in (("c1", 4), ("c2", 2), ("c3", 1)):
            x = relu(conv2d(x, net[f"{name}.weight"], net[f"{name}.bias"], stride))
        features = x.reshape(-1)
    else:
        x = obs.reshape(-1)
        for name in ("l1", "l2"):
            x = relu(linear(x, net, name))
        features = x

    def head(name):
        if f"{name}_h.weight" in net:
            return linear(relu(linear(features, net, f"{name}_h")), net, f"{name}_o")
        return linear(features, net, f"{name}_o")

    v, a = head("value"), head("adv")
    return v + a - a.mean()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkpoint", type=Path, help="a learner checkpoint folder")
    ap.add_argument("--tolerance", type=float, default=1e-5, help="largest allowed |difference| (default 1e-5)")
    args = ap.parse_args()
    tensors = args.checkpoint / "tensors.safetensors"
    probe_file = args.checkpoint / "probe.safetensors"
    if not tensors.exists():
        if (args.checkpoint / "tensors.ot").exists():
            sys.exit(f"{args.checkpoint} is a checkpoint of format 1 (libtorch's tensors.ot); rewrite it in "
                     f"safetensors with: rdattack checkpoint upgrade {args.checkpoint}")
        sys.exit(f"{tensors} is missing: {args.checkpoint} is not a learner checkpoint")
    if not probe_file.exists():
        sys.exit(f"{probe_file} is missing: only the learner's own saves keep a probe observation "
                 f"(a checkpoint written by `rdattack checkpoint upgrade` has none to compare against)")
    weights = load_file(str(tensors))
    online = {k[len("online."):]: v.astype(np.float64) for k, v in weights.items() if k.startswith("online.")}
    probe = load_file(str(probe_file))
    obs = probe["obs"][0].astype(np.float64) / float(probe["divisor"][0])
    mine = q_values(online, obs)
    theirs = probe["q"][0].astype(np.float64)
    diff = float(np.max(np.abs(mine - theirs)))
    arch = "nature-cnn" if "c1.weight" in online else "mlp"
    print(f"network: {arch}, {sum(v.size for v in online.values())} parameters, observation {list(probe['obs'].shape[1:])}")
    print("numpy   Q:", " ".join(f"{x:+.7f}" for x in mine))
    print("learner Q:", " ".join(f"{x:+.7f}" for x in theirs))
    print(f"max |difference|: {diff:.3e} (tolerance {args.tolerance:g})")
    if not diff <= args.tolerance:
        sys.exit(1)


if __name__ == "__main__":
    main()
