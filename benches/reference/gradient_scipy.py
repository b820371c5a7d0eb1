#!/usr/bin/env python3
"""Time one eigh-based gradient evaluation, the NumPy counterpart of benches/gradient.rs.

For each n: a random formation uniform in a square of side sqrt(n/10) (d = 2, c = 1,
l2), and as target the spectrum of a second such formation. Costs:
  eigen        1/2 sum (lambda_i - lambda*_i)^2
  moments:S    f_s + b_s (eps = 1e-12) on the target's first S moments ("n" = all),
               always through the eigen route, with costs::moment_scale
               (sigma = 1 if S log10(n-1) <= 100, else n - 1: moments of A/sigma).
One evaluation = adjacency, eigh, dF/dlambda, V diag(h) V^T, chain rule: exactly
flow_scipy.evaluate. Prints one JSON line per (n, cost) with the median of the
repeated timings. OpenBLAS runs single-threaded unless --blas-threads says otherwise,
as the Rust bench does.
"""

from __future__ import annotations

import os
import sys

# BLAS threads must be fixed before NumPy loads: 1 by default (the Rust benches are
# single-threaded), --blas-threads N or an explicit OPENBLAS_NUM_THREADS to change it.
_argv = sys.argv[1:]
_threads = next((a.split("=", 1)[1] for a in _argv if a.startswith("--blas-threads=")), None)
if _threads is None and "--blas-threads" in _argv[:-1]:
    _threads = _argv[_argv.index("--blas-threads") + 1]
if _threads is not None:
    os.environ["OPENBLAS_NUM_THREADS"] = os.environ["OMP_NUM_THREADS"] = _threads
else:
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from flow_scipy import EigenvalueCost, Model, MomentCost, evaluate, log, moment_scale  # noqa: E402,E501


def formation(n: int, seed: int, side: float) -> np.ndarray:
    return (np.random.default_rng(seed).random((n, 2)) * side).reshape(-1)


def time_calls(fn, repeat: int, min_time: float) -> list[float]:
    """`repeat` timings, each of a batch long enough (>= min_time) to time reliably;
    every timing is per call."""
    fn()  # warm-up
    batch = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(batch):
            fn()
        dt = time.perf_counter() - t0
        if dt >= min_time or batch >= 1 << 20:
            break
        batch *= 2
    out = [dt / batch]
    for _ in range(repeat - 1):
        t0 = time.perf_counter()
        for _ in range(batch):
            fn()
        out.append((time.perf_counter() - t0) / batch)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--n", default="7,100,1000", help="comma-separated robot counts")
    p.add_argument("--costs", default="eigen,moments:n",
                   help='comma-separated: eigen, moments:S (S a number or "n")')
    p.add_argument("--repeat", type=int, default=15, help="timings per case (median reported)")
    p.add_argument("--min-time", type=float, default=0.05,
                   help="seconds per timing batch (small n are timed in batches)")
    p.add_argument("--seed", type=int, default=1, help="formation seed; the target uses seed+1")
    p.add_argument("--box", choices=["sqrt_n_over_10", "sqrt_n"], default="sqrt_n_over_10",
                   help="square side: sqrt(n/10) (default) or sqrt(n) as benches/gradient.rs")
    p.add_argument("--epsilon", type=float, default=1e-12)
    p.add_argument("--no-barrier", action="store_true",
                   help="time f_s alone (default f_s + b_s, as benches/gradient.rs)")
    p.add_argument("--blas-threads", help="OpenBLAS threads (default 1, or the environment's "
                   "OPENBLAS_NUM_THREADS); read before NumPy loads")
    args = p.parse_args(argv)

    model = Model(2, 1.0, "l2")
    threads = os.environ.get("OPENBLAS_NUM_THREADS")
    for n in [int(v) for v in args.n.split(",")]:
        side = np.sqrt(n / 10.0) if args.box == "sqrt_n_over_10" else np.sqrt(n)
        x = formation(n, args.seed, side)
        lam_star = np.linalg.eigvalsh(model.adjacency(formation(n, args.seed + 1, side)))
        A = model.adjacency(x)
        eigh_times = time_calls(lambda: np.linalg.eigh(A), args.repeat, args.min_time)
        for spec in args.costs.split(","):
            spec = spec.strip()
            if spec == "eigen":
                cost, s, sigma = EigenvalueCost(lam_star), None, 1.0
            elif spec.startswith("moments:"):
                sv = spec.split(":", 1)[1]
                s = n if sv == "n" else int(sv)
                sigma = moment_scale(n, s)
                # Target moments scaled from the spectrum: the unscaled m*_k overflow
                # for n = 1000, s = n (benches/gradient.rs passes them unscaled).
                cost = MomentCost.from_eigenvalues(
                    lam_star, s, epsilon=None if args.no_barrier else args.epsilon, sigma=sigma)
            else:
                log(f"error: unknown cost {spec!r}")
                return 2
            f, g, _ = evaluate(model, x, cost)
            ts = time_calls(lambda: evaluate(model, x, cost), args.repeat, args.min_time)
            out = {
                "n": n,
                "cost": "eigen" if s is None else "moments",
                "s": s,
                "moment_scale": sigma,
                "box_side": float(side),
                "value": f,
                "barrier": bool(s is not None and cost.epsilon is not None),
                "inside_F": bool(np.isfinite(f)),
                "gradient_finite": bool(np.all(np.isfinite(g))),
                "median_s": statistics.median(ts),
                "min_s": min(ts),
                "max_s": max(ts),
                "repeats": len(ts),
                "eigh_median_s": statistics.median(eigh_times),
                "openblas_num_threads": threads,
                "numpy": np.__version__,
            }
            print(json.dumps(out), flush=True)
            log(f"n = {n:5d} {spec:12s} median {out['median_s'] * 1e3:10.4f} ms "
                f"(eigh alone {out['eigh_median_s'] * 1e3:.4f} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
