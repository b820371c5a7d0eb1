#!/usr/bin/env python3
"""SciPy reference for the offline design: min_x ||lambda(x) - lambda*||^2.

scipy.optimize.least_squares(method="trf") on the sorted-eigenvalue residuals
r_i(x) = lambda_i(x) - lambda*_i with the analytic Jacobian: row i is the chain rule
(NetworkModel::pull_back) of dlambda_i/dA = v_i v_i^T,

    dlambda_i/dx_pr = sum_q -2c a_pq v_pi v_qi D_pqr,  D_pq = d||x_p - x_q||/dx_p,

i.e. J[i, p*d + r] = -2c V[p, i] (B_r V)[p, i] with B_r = A o D[:, :, r]: d matrix
products per Jacobian, O(d n^3). One eigh per point serves both the residual and
the Jacobian. This is the unconstrained problem (no spacing, no workspace) and a
single start: a timing and accuracy reference, not the Rust designer
(src/optimize.rs), which adds constraints, multi-start and basin hops.

stdout: one JSON object; diagnostics on stderr.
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
import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from flow_scipy import Model, Target, load_start, log  # noqa: E402


class Eigenproblem:
    """Residuals and their Jacobian, sharing one eigh per point."""

    def __init__(self, model: Model, target_eigenvalues):
        self.model = model
        self.target = np.sort(np.asarray(target_eigenvalues, dtype=float))
        self._x = None
        self.nfun = 0  # eigendecompositions
        self.nres = 0
        self.njac = 0

    def _at(self, x):
        if self._x is None or not np.array_equal(self._x, x):
            A, diff, dist = self.model.geometry(x)
            lam, V = np.linalg.eigh(A)
            self._x = np.array(x, copy=True)
            self._cache = (A, diff, dist, lam, V)
            self.nfun += 1
        return self._cache

    def residuals(self, x):
        self.nres += 1
        return self._at(x)[3] - self.target

    def jacobian(self, x):
        self.njac += 1
        A, diff, dist, lam, V = self._at(x)
        m = self.model
        n, d = A.shape[0], m.dim
        D = m.distance_gradient(diff, dist)  # n x n x d
        J = np.empty((n, n * d))
        for r in range(d):
            M = (A * D[:, :, r]) @ V  # M[p, i] = sum_q a_pq D_pqr v_qi
            J[:, r::d] = (-2.0 * m.c * V * M).T
        return J


def random_box(n: int, d: int, seed: int, side: float) -> np.ndarray:
    return np.random.default_rng(seed).random((n, d)) * side


def default_side(n: int, d: int) -> float:
    """sqrt(n/10) for d = 2, (n/10)^(1/d) in general."""
    return (n / 10.0) ** (1.0 / d)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    tg = p.add_mutually_exclusive_group(required=True)
    tg.add_argument("--target", help="TARGET.json with `formation` or `eigenvalues`")
    tg.add_argument("--random-target", type=int, metavar="N",
                    help="no file: the spectrum of N robots uniform in the start box "
                         "(d = 2, c = 1, l2; seed --target-seed), for large-n timing")
    p.add_argument("--target-seed", type=int, default=2)
    st = p.add_mutually_exclusive_group(required=True)
    st.add_argument("--start", help="START.json: array of rows or {\"formation\": rows}")
    st.add_argument("--seed", type=int, help="random start uniform in a box of side "
                                             "sqrt(n/10) (d = 2; (n/10)^(1/d) otherwise)")
    p.add_argument("--side", type=float, help="override the box side")
    p.add_argument("--ftol", type=float, default=1e-12)
    p.add_argument("--xtol", type=float, default=1e-12)
    p.add_argument("--gtol", type=float, default=1e-12)
    p.add_argument("--max-nfev", type=int, default=None, help="least_squares' max_nfev")
    p.add_argument("--tr-solver", choices=["exact", "lsmr"], default="exact")
    p.add_argument("--x-scale", default="1", help='"1" (default) or "jac"')
    p.add_argument("--repeat", type=int, default=1, help="time the best of R runs")
    p.add_argument("--omit-formation", action="store_true")
    p.add_argument("--blas-threads", help="OpenBLAS threads (default 1, or the environment's "
                   "OPENBLAS_NUM_THREADS); read before NumPy loads")
    args = p.parse_args(argv)

    if args.target:
        try:
            target = Target(args.target)
        except (OSError, ValueError, KeyError, json.JSONDecodeError) as e:
            log(f"error: {args.target}: {e}")
            return 2
        if target.eigenvalues is None:
            log("error: the design needs the full target spectrum (formation or eigenvalues)")
            return 2
        model, n, lam_star, name = target.model, target.n, target.eigenvalues, target.name
    else:
        n = args.random_target
        model = Model(2, 1.0, "l2")
        side = args.side if args.side else default_side(n, 2)
        xt = random_box(n, 2, args.target_seed, side).reshape(-1)
        lam_star = np.linalg.eigvalsh(model.adjacency(xt))
        name = f"random formation, n = {n}, box side {side:.4g}, seed {args.target_seed}"
    d = model.dim
    if args.start:
        rows = load_start(args.start)
        side = None
    else:
        side = args.side if args.side else default_side(n, d)
        rows = random_box(n, d, args.seed, side)
    if rows.shape != (n, d):
        log(f"error: start has shape {rows.shape}, the target needs ({n}, {d})")
        return 2
    x0 = rows.reshape(-1)
    x_scale = "jac" if args.x_scale == "jac" else float(args.x_scale)

    times, res, prob = [], None, None
    for r in range(max(1, args.repeat)):
        prob = Eigenproblem(model, lam_star)
        t0 = time.perf_counter()
        res = least_squares(prob.residuals, x0, jac=prob.jacobian, method="trf",
                            ftol=args.ftol, xtol=args.xtol, gtol=args.gtol,
                            max_nfev=args.max_nfev, tr_solver=args.tr_solver,
                            x_scale=x_scale)
        times.append(time.perf_counter() - t0)
        log(f"run {r + 1}: {times[-1]:.3f} s, nfev {res.nfev}, njev {res.njev}, "
            f"status {res.status}")
    lam = np.linalg.eigvalsh(model.adjacency(res.x))
    lam0 = np.linalg.eigvalsh(model.adjacency(x0))
    out = {
        "method": "least_squares trf",
        "target": name,
        "n": n,
        "dim": d,
        "metric": model.metric,
        "c": model.c,
        "start_box_side": side,
        "tr_solver": args.tr_solver,
        "openblas_num_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        "ftol": args.ftol, "xtol": args.xtol, "gtol": args.gtol,
        "success": bool(res.success),
        "status": int(res.status),
        "message": res.message,
        "nfev": int(res.nfev),
        "njev": int(res.njev) if res.njev is not None else None,
        "eigendecompositions": prob.nfun,
        "wall_time_s": min(times),
        "wall_times_s": times,
        "initial_max_eigenvalue_error": float(np.max(np.abs(lam0 - lam_star))),
        "max_eigenvalue_error": float(np.max(np.abs(lam - lam_star))),
        "final_cost": float(res.cost),  # 1/2 ||r||^2
        "optimality": float(res.optimality),
    }
    if not args.omit_formation:
        out["final_formation"] = res.x.reshape(-1, d).tolist()
        out["final_eigenvalues"] = lam.tolist()
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
