"""Benchmark the exact layered DP (jaxseq._layered_dp) on synthetic IK-like layers.

Prints compile and warm times for n = 15 layers with
  * K = 48    (the initial-configuration DP: all IK solutions of one entry point), and
  * K = 3,300 (the grid DP's default grid: 24 k x 3 x 3 x 2 orientations x IK solutions),
closed tours (no home) and home-anchored paths, with the synchronous-PTP time cost.
Nodes are built like IK solution sets: per task a smooth joint-space path over the grid,
shifted by 8 branch offsets (2 pi on A1/A4/A6, wrist flips); ~10 % invalid.

    /tmp/venv/bin/python scripts/bench_dp.py [--x32] [--check-k 160]
"""

import argparse
import os
import time

import jax
import numpy as np

parser = argparse.ArgumentParser()
parser.add_argument("--x32", action="store_true", help="float32 instead of float64")
parser.add_argument("--check-k", type=int, default=160, help="K for the prune == all_starts check")
args = parser.parse_args()
jax.config.update("jax_enable_x64", not args.x32)

import jax.numpy as jnp  # noqa: E402

from jaxseq import _layered_dp as dp  # noqa: E402

DT = np.float32 if args.x32 else np.float64
V_MAX = np.deg2rad([100.0, 80.0, 80.0, 230.0, 165.0, 249.0])
A_MAX = V_MAX / 0.1
THR = V_MAX**2 / A_MAX  # below this distance a joint's profile is a triangle


def time_cost_6sqrt(q_from, q_to):
    """Synchronous PTP time, one sqrt per joint (DESIGN.md section 1)."""
    out = None
    for j in range(6):
        d = jnp.abs(q_to[..., j] - q_from[..., j])
        t = jnp.where(d < THR[j], (2.0 / np.sqrt(A_MAX[j])) * jnp.sqrt(d), d * (1.0 / V_MAX[j]) + V_MAX[j] / A_MAX[j])
        out = t if out is None else jnp.maximum(out, t)
    return out


def time_cost_1sqrt(q_from, q_to):
    """The same time, one sqrt per pair: max_j 2 sqrt(d_j / a_j) = 2 sqrt(max_j d_j / a_j)."""
    trap = tri = None
    for j in range(6):
        d = jnp.abs(q_to[..., j] - q_from[..., j])
        is_tri = d < THR[j]
        tr = jnp.where(is_tri, 0.0, d * (1.0 / V_MAX[j]) + V_MAX[j] / A_MAX[j])
        ti = jnp.where(is_tri, d * (1.0 / A_MAX[j]), 0.0)
        trap = tr if trap is None else jnp.maximum(trap, tr)
        tri = ti if tri is None else jnp.maximum(tri, ti)
    return jnp.maximum(trap, 2.0 * jnp.sqrt(tri))


def ik_like_layers(rng, n, K):
    grid = np.stack(np.meshgrid(np.linspace(0, 1, 24, endpoint=False), *[np.linspace(-1, 1, 3)] * 2,
                                [-1.0, 1.0], indexing="ij"), -1).reshape(-1, 4)  # (432, 4)
    two_pi = 2 * np.pi
    branches = np.array([[0, 0, 0, 0, 0, 0], [two_pi, 0, 0, 0, 0, 0], [0, 0, 0, two_pi, 0, 0],
                         [0, 0, 0, 0, 0, two_pi], [0, 0, 0, np.pi, -1.2, np.pi],
                         [0, 0.4, -0.8, 0, 0, 0], [-two_pi, 0, 0, 0, 0, -two_pi],
                         [0, 0, 0, -np.pi, 1.2, 0]])
    feats = np.empty((n, K, 6))
    for i in range(n):
        base = rng.uniform(-1.5, 1.5, 6)
        amp = rng.uniform(0.05, 0.4, (4, 6))
        phase = 2 * np.pi * grid[:, :1]
        smooth = (np.sin(phase) * amp[0] + np.cos(phase) * amp[1] + grid[:, 1:2] * amp[2] * 0.3
                  + grid[:, 2:3] * amp[3] * 0.3 + grid[:, 3:4] * 0.05)
        nodes = (base + smooth[:, None, :] + branches[None, :, :]).reshape(-1, 6)
        feats[i] = nodes[rng.permutation(nodes.shape[0])[:K]]
    valid = rng.uniform(size=(n, K)) < 0.9
    valid[:, 0] = True
    return feats.astype(DT), valid


def _bounds(pair_cost, feats, valid):
    """(LB (n, K), UB tour (n,), UB) of the prune method (both relaxed passes)."""
    n = feats.shape[0]
    feats, valid, real = dp._pad_layers(np.asarray(feats), np.asarray(valid))  # as the DP runs it
    F, F_close, _, choice, ub = dp._jit_forward_bound(pair_cost, feats, valid, real)
    LB = dp._jit_lower_bounds(pair_cost, feats, valid, F, F_close, real)
    return np.asarray(LB)[:n], np.asarray(choice)[:n], ub


def timed(fn, reps=3):
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    warm = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        warm.append(time.perf_counter() - t0)
    return out, first, min(warm)


def bench(label, n, K, cost, home, method, reps=3):
    rng = np.random.default_rng(0)
    feats, valid = ik_like_layers(rng, n, K)
    h = None if not home else feats[0, 0] * 0 + 0.1
    res, first, warm = timed(lambda: dp.cyclic_layered_dp(feats, valid, cost, home=h, method=method), reps)
    pairs = float(np.sum(valid.sum(1)[:-1] * valid.sum(1)[1:]))
    print(f"{label:<44s} first call {first:7.3f} s (compile + run)   warm {warm:7.3f} s   "
          f"cost {float(res.cost):9.4f}   ({warm / pairs * 1e9:5.1f} ns per pair of the open chain)")
    return feats, valid


def prune_details(n, K, cost):
    """How much the relaxed bounds prune, and the bound pass alone."""
    rng = np.random.default_rng(0)
    feats, valid = ik_like_layers(rng, n, K)
    perm = dp._rotation(valid.sum(1))
    f, v = jnp.asarray(feats[perm]), jnp.asarray(valid[perm])
    (LB, ch, ub), first, warm = timed(lambda: _bounds(cost, f, v), 2)
    LB = np.asarray(LB)
    kept = (LB <= float(ub) * (1 + 1e-12)).sum(1)
    print(f"  bounds pass (relaxed fwd + bwd + UB): first {first:.3f} s, warm {warm:.3f} s; "
          f"cut-layer LB {LB[0].min():.4f}, UB {float(ub):.4f}; nodes kept per layer {kept.tolist()}")


print(f"jax {jax.__version__}, {jax.devices()[0].device_kind}, dtype {np.dtype(DT).name}, "
      f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
for K in (48,):
    bench(f"n=15 K={K} closed  all_starts  time(6 sqrt)", 15, K, time_cost_6sqrt, False, "all_starts")
    bench(f"n=15 K={K} closed  prune       time(6 sqrt)", 15, K, time_cost_6sqrt, False, "prune")
    bench(f"n=15 K={K} home    open        time(6 sqrt)", 15, K, time_cost_6sqrt, True, "auto")



def library_row_kernel(K, reps=3):
    """The library's own pair cost (the jaxseq pipeline's: time + 0.01 C-space, the DP's 9
    features) in the DP's one-row kernel: ns per pair, warm, against K destinations."""
    from jaxseq import Objective
    from jaxseq._initial import FeatureCost

    cost = FeatureCost(Objective("time", cspace_weight=0.01).static_pair_cost(V_MAX, A_MAX))
    rng = np.random.default_rng(4)
    x_src, x_dst = (jnp.asarray(rng.uniform(-3, 3, (K, 9)).astype(DT)) for _ in range(2))
    V = jnp.asarray(rng.uniform(0, 1, K).astype(DT))
    row = jax.jit(lambda V, a, b: dp._minplus_row(cost, V, a, b, True))
    _, first, warm = timed(lambda: row(V, x_src, x_dst), reps)
    print(f"library pair cost, one-row min-plus, K={K:5d}: first {first:6.3f} s, warm {warm:6.3f} s "
          f"({warm / K / K * 1e9:5.2f} ns a pair, wall)")


for K in (4096, 8448):
    library_row_kernel(K)

qa, qb = jnp.asarray(np.random.default_rng(2).uniform(-3, 3, (2, 100000, 6)).astype(DT))
print(f"time(1 sqrt) - time(6 sqrt), max |diff| over 1e5 random moves: "
      f"{float(jnp.max(jnp.abs(time_cost_1sqrt(qa, qb) - time_cost_6sqrt(qa, qb)))):.2e} s")

# exactness of prune at a size all_starts can still do
rng = np.random.default_rng(1)
f, v = ik_like_layers(rng, 15, args.check_k)
a = dp.cyclic_layered_dp(f, v, time_cost_1sqrt, method="all_starts")
b = dp.cyclic_layered_dp(f, v, time_cost_1sqrt, method="prune")
print(f"check n=15 K={args.check_k}: all_starts {float(a.cost):.9f}  prune {float(b.cost):.9f}  "
      f"same choice {bool(np.all(np.asarray(a.choice) == np.asarray(b.choice)))}")

K = 3300
bench(f"n=15 K={K} closed  prune       time(6 sqrt)", 15, K, time_cost_6sqrt, False, "prune", reps=2)
prune_details(15, K, time_cost_6sqrt)
bench(f"n=15 K={K} home    open        time(6 sqrt)", 15, K, time_cost_6sqrt, True, "auto", reps=2)
bench(f"n=15 K={K} home    open        time(1 sqrt)", 15, K, time_cost_1sqrt, True, "auto", reps=2)
