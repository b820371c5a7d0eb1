#!/usr/bin/env python3
"""SciPy/NumPy reference for the scaling benchmark: four work items at one n.

    gradient  one gradient of F = 1/2 sum (lambda_i - lambda*_i)^2 at the start: eigh,
              V diag(h) V^T, chain rule (flow_scipy.evaluate, as gradient_scipy.py);
              median of 5 timed calls after one warm-up.
    design    one start of least_squares TRF on the sorted eigenvalue residuals with the
              analytic Jacobian (design_scipy.Eigenproblem, design_scipy.py's settings),
              stopped by a callback after the first iteration that ends past the cap.
    flow      the paper's closed loop u = -grad(f_s + b_s), s = 4, with LSODA over
              [0, 2000], rtol 1e-6, atol 1e-8, epsilon 1e-12 and the Rust stopping rule
              (flow_scipy.run_method); past the cap the next right-hand side call stops
              the run, and the last accepted state is reported.
    qp        one safety-filter QP at the start, as SafetyFilter::filter in
              src/control/safety.rs: pairs within the binding distance D from
              scipy.spatial.cKDTree.query_pairs, the rows that can bind, the QP in
              u / ||u_hat||_inf, solved with Clarabel's Python package. r = 0.28 (the
              crowd's radius, benches/common/crowd.rs), gamma = 100 with the pair rate
              gamma r^2 (h/r^2)^3, v = 1, u_hat = every robot heading to
              the centroid at speed 2 (benches/safety.rs).

stdout: one JSON object; diagnostics on stderr. See README.md beside this file.
"""

from __future__ import annotations

import os
import sys

# BLAS threads must be fixed before NumPy loads. design_scipy does that from the same
# --blas-threads flag (and OPENBLAS_NUM_THREADS) when it is imported, so it is imported
# first.
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import design_scipy  # noqa: E402,F401

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import statistics  # noqa: E402
import time  # noqa: E402
import traceback  # noqa: E402
from types import SimpleNamespace  # noqa: E402

import numpy as np  # noqa: E402
import scipy  # noqa: E402
from scipy.optimize import least_squares  # noqa: E402

import flow_scipy  # noqa: E402
from design_scipy import Eigenproblem, default_side, random_box  # noqa: E402
from flow_scipy import (EigenvalueCost, Field, MomentCost, Target, contract_into_F,  # noqa: E402
                        evaluate, load_start, log, moment_scale, moments_of)
from gradient_scipy import time_calls  # noqa: E402

WORK = ("gradient", "design", "flow", "qp")

# --------------------------------------------------------------------------------------
# gradient
# --------------------------------------------------------------------------------------


def work_gradient(target: Target, x0: np.ndarray) -> dict:
    model, cost = target.model, EigenvalueCost(target.eigenvalues)
    f, g, _ = evaluate(model, x0, cost)
    # min_time = 0: one warm-up, then 5 timings of one call each.
    ts = time_calls(lambda: evaluate(model, x0, cost), 5, 0.0)
    return {
        "wall_time_s": statistics.median(ts),
        "wall_times_s": ts,
        "value": f,
        "gradient_norm": float(np.linalg.norm(g)),
    }


# --------------------------------------------------------------------------------------
# design
# --------------------------------------------------------------------------------------


def work_design(target: Target, x0: np.ndarray, max_seconds: float) -> dict:
    model, lam_star = target.model, target.eigenvalues
    prob = Eigenproblem(model, lam_star)
    t0 = time.perf_counter()
    deadline = t0 + max_seconds

    def cap(intermediate_result):  # this parameter name selects the OptimizeResult form
        if time.perf_counter() > deadline:
            raise StopIteration  # least_squares returns the current iterate, status -2

    # design_scipy.py's defaults: ftol = xtol = gtol = 1e-12, exact trust region, x_scale 1.
    res = least_squares(prob.residuals, x0, jac=prob.jacobian, method="trf",
                        ftol=1e-12, xtol=1e-12, gtol=1e-12, tr_solver="exact",
                        x_scale=1.0, callback=cap)
    wall = time.perf_counter() - t0
    lam = np.linalg.eigvalsh(model.adjacency(res.x))
    lam0 = np.linalg.eigvalsh(model.adjacency(x0))
    log(f"design: {wall:.3f} s, nfev {res.nfev}, njev {res.njev}, status {res.status}")
    return {
        "wall_time_s": wall,
        "max_eigenvalue_error": float(np.max(np.abs(lam - lam_star))),
        "initial_max_eigenvalue_error": float(np.max(np.abs(lam0 - lam_star))),
        "hit_cap": bool(res.status == -2),
        "status": int(res.status),
        "message": res.message,
        "nfev": int(res.nfev),
        "njev": int(res.njev) if res.njev is not None else None,
        "eigendecompositions": prob.nfun,
        "final_cost": float(res.cost),
        "optimality": float(res.optimality),
    }


# --------------------------------------------------------------------------------------
# flow
# --------------------------------------------------------------------------------------

# flow_scipy.py's defaults (its argparse), and what its run_method reads from `args`.
FLOW_ARGS = dict(horizon=2000.0, rtol=1e-6, atol=1e-8, stop_rule=True, cost_tolerance=1e-14,
                 gradient_tolerance=1e-9, max_steps=1_000_000)
FLOW_MOMENTS, FLOW_EPSILON = 4, 1e-12


class TimeUp(Exception):
    pass


class CappedField(Field):
    """flow_scipy.Field that raises TimeUp at its first call past the deadline."""

    def __init__(self, model, cost, outside, deadline):
        super().__init__(model, cost, outside)
        self.deadline = deadline

    def __call__(self, t, y):
        if time.perf_counter() > self.deadline:
            raise TimeUp
        return super().__call__(t, y)


def _run_method_locals(tb) -> dict | None:
    """The locals of flow_scipy.run_method's frame in a traceback: its last accepted
    state (t_prev, y_prev), step counts and the solver, at the moment TimeUp went by."""
    while tb is not None:
        if tb.tb_frame.f_code is flow_scipy.run_method.__code__:
            return dict(tb.tb_frame.f_locals)
        tb = tb.tb_next
    return None


def work_flow(target: Target, x0: np.ndarray, max_seconds: float) -> dict:
    model, n, d = target.model, target.n, target.model.dim
    s = min(FLOW_MOMENTS, n)
    sigma = moment_scale(n, s)
    cost = MomentCost(target.moments[:s], epsilon=FLOW_EPSILON, sigma=sigma)
    # A start outside F gets the Rust remedy (contraction about the centroid by 0.95^j):
    # the barrier is infinite outside F. flow_scipy.py does this with --contract-into-F.
    tc = time.perf_counter()
    inside = lambda x: cost.inside(np.linalg.eigvalsh(model.adjacency(x)))  # noqa: E731
    xs, phi, j = contract_into_F(x0, d, inside)
    contraction_s = time.perf_counter() - tc
    if j < 0:
        raise RuntimeError("no contraction brings the start into F")
    if j > 0:
        log(f"flow: start outside F, contracted about the centroid by {phi:.6f} = 0.95^{j}")
    args = SimpleNamespace(**FLOW_ARGS)
    t0 = time.perf_counter()
    # Outside F the velocity is 1e30, as src/motion.rs (LSODA accepts NaN steps).
    field = CappedField(model, cost, "big", t0 + max_seconds)
    try:
        res = flow_scipy.run_method("LSODA", field, xs, args)
        hit_cap = False
    except TimeUp as e:
        loc = _run_method_locals(e.__traceback__)
        if loc is None:
            raise RuntimeError("TimeUp did not pass through flow_scipy.run_method") from e
        res = {"solver": loc["solver"], "t_final": float(loc["t_prev"]),
               "y_final": loc["y_prev"], "steps": loc["steps"], "ending": "time_cap",
               "message": f"wall-clock cap of {max_seconds} s reached"}
        hit_cap = True
    wall = time.perf_counter() - t0
    solver, y = res["solver"], res["y_final"]
    lam = np.linalg.eigvalsh(model.adjacency(y))
    m = moments_of(lam, s)
    log(f"flow: {wall:.3f} s, t = {res['t_final']:.6g}, {res['steps']} steps, "
        f"{field.calls} evaluations, {res['ending']}")
    return {
        "wall_time_s": wall,
        "t_final": res["t_final"],
        "horizon": args.horizon,
        "max_eigenvalue_error": float(np.max(np.abs(lam - target.eigenvalues))),
        "max_moment_error": float(np.max(np.abs(m - target.moments[:s]))),
        "final_cost": cost.value(lam),
        "rhs_evaluations": field.calls,
        "outside_F_evaluations": field.outside_calls,
        "nfev": int(solver.nfev),
        "njev": int(getattr(solver, "njev", 0) or 0),
        "steps": res["steps"],
        "hit_cap": hit_cap,
        "ended_by": res["ending"],
        "message": res["message"],
        "moments_matched": s,
        "moment_scale": sigma,
        "rtol": args.rtol,
        "atol": args.atol,
        "barrier_epsilon": FLOW_EPSILON,
        "outside_velocity": "big",
        "contraction_factor": phi,
        "contraction_steps": j,
        "contraction_s": contraction_s,
    }


# --------------------------------------------------------------------------------------
# qp: SafetyFilter::filter (src/control/safety.rs), without a workspace
# --------------------------------------------------------------------------------------

QP_GAIN, QP_MAX_SPEED, QP_RADIUS, QP_ASKED_SPEED = 100.0, 1.0, 0.28, 2.0


def pair_rate(h, r: float, gamma: float):
    """SafetyFilter::pair_rate: the barrier gamma h^3 with h in units of r^2."""
    r2 = r * r
    return gamma * r2 * (h / r2) ** 3


def binding_distance(r: float, gamma: float, v: float) -> float:
    """SafetyFilter::binding_distance: the root beyond r of pair_rate(D^2 - r^2) = 4 v D,
    by the same doubling and 100 bisections, times 1 + 1e-9."""
    f = lambda dd: pair_rate(dd * dd - r * r, r, gamma) - 4.0 * v * dd  # noqa: E731
    hi = 2.0 * r
    while f(hi) < 0.0:
        hi *= 2.0
        if not math.isfinite(hi):
            return math.inf
    lo = r
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if f(mid) < 0.0:
            lo = mid
        else:
            hi = mid
    return hi * (1.0 + 1e-9)


def build_qp(X: np.ndarray, u_hat: np.ndarray, r: float, gamma: float, v: float):
    """SafetyFilter::rows then the assembly of SafetyFilter::solve, vectorised:
    the QP min 1/2 z^T z + q^T z s.t. A z + s = b, s in K, for z = u / sigma."""
    import scipy.sparse as sp
    from scipy.spatial import cKDTree

    n, d = X.shape
    nd = n * d
    r2 = r * r
    D = binding_distance(r, gamma, v)
    # query_pairs: every i < j with ||x_i - x_j|| <= D (Euclidean), sorted into index order
    # as for_each_pair_within visits them.
    pairs = cKDTree(X).query_pairs(D, output_type="ndarray")
    pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))] if len(pairs) else \
        np.zeros((0, 2), dtype=np.intp)
    i, j = pairs[:, 0], pairs[:, 1]
    xij = X[i] - X[j]
    dist2 = (xij * xij).sum(axis=1)
    if dist2.size and dist2.min() < r2:
        k = int(np.argmin(dist2))
        raise RuntimeError(f"robots {i[k]} and {j[k]} are {math.sqrt(dist2[k]):.4g} apart, "
                           f"closer than the safety radius {r}")
    h = dist2 - r2
    bound = pair_rate(h, r, gamma)
    # rows(): a pair can bind only if its rate is below 4 v ||x_ij|| (Cauchy-Schwarz).
    can_bind = bound < 4.0 * v * np.sqrt(dist2)
    i, j, xij, dist2, bound = i[can_bind], j[can_bind], xij[can_bind], dist2[can_bind], \
        bound[can_bind]
    lhs = (-2.0 * xij * (u_hat[i] - u_hat[j])).sum(axis=1)
    satisfied = bool(np.all(np.linalg.norm(u_hat, axis=1) <= v) and np.all(lhs <= bound))
    # solve(): scale by sigma = ||u_hat||_inf (no workspace, so no push), and drop rows
    # a.u <= b with b >= ||a|| reach, reach = 2 ||u_hat||, which cannot bind.
    u_flat = u_hat.reshape(-1)
    sigma = max(float(np.max(np.abs(u_flat))) if nd else 0.0, 1e-300)
    reach = 2.0 * float(np.linalg.norm(u_flat))
    norm = 2.0 * math.sqrt(2.0) * np.sqrt(dist2)
    keep = bound < norm * reach
    i, j, xij, bound, norm = i[keep], j[keep], xij[keep], bound[keep], norm[keep]
    m_pairs = i.size
    # Pair row p, normalised: -2 x_ij on u_i, +2 x_ij on u_j, right-hand side its rate,
    # all divided by the row's norm 2 sqrt(2) ||x_ij|| (and the bound by sigma).
    cols = np.arange(d)
    ri = np.repeat(np.arange(m_pairs), 2 * d)
    ci = np.concatenate([i[:, None] * d + cols, j[:, None] * d + cols], axis=1).reshape(-1)
    vals = (np.concatenate([-2.0 * xij, 2.0 * xij], axis=1) / norm[:, None]).reshape(-1)
    b = [bound / norm / sigma]
    cones_spec = [("nonnegative", m_pairs)] if m_pairs else []
    m = m_pairs
    soc = v < reach
    if soc:
        # Speed limits as second-order cones, robot by robot: s = (v/sigma, u_i) = b - A u,
        # i.e. an empty row with b = v/sigma, then -I on u_i with b = 0.
        k = np.arange(n)
        soc_rows = m + k[:, None] * (d + 1) + 1 + cols  # the d rows after each v row
        ri = np.concatenate([ri, soc_rows.reshape(-1)])
        ci = np.concatenate([ci, (k[:, None] * d + cols).reshape(-1)])
        vals = np.concatenate([vals, -np.ones(nd)])
        block = np.zeros((n, d + 1))
        block[:, 0] = v / sigma
        b.append(block.reshape(-1))
        cones_spec += [("soc", d + 1)] * n
        m += n * (d + 1)
    A = sp.csc_matrix((vals, (ri, ci)), shape=(m, nd))
    P = sp.identity(nd, format="csc")
    q = -u_flat / sigma
    return {"P": P, "q": q, "A": A, "b": np.concatenate(b) if b else np.zeros(0),
            "cones": cones_spec, "sigma": sigma, "binding_distance": D,
            "pairs_within_D": int(pairs.shape[0]), "pair_rows_can_bind": int(can_bind.sum()),
            "pair_rows": m_pairs, "speed_cones": n if soc else 0, "satisfied": satisfied,
            "pair_data": (i, j, xij, bound)}


def qp_settings():
    """qp::settings(Some(200)): quiet, 200 iterations, no iterative refinement."""
    import clarabel
    s = clarabel.DefaultSettings()
    s.verbose = False
    s.iterative_refinement_enable = False
    s.max_iter = 200
    return s


def work_qp(rows: np.ndarray) -> dict:
    import clarabel
    from scipy.spatial import cKDTree

    X = np.asarray(rows, dtype=float)
    n, d = X.shape
    dmin = float(cKDTree(X).query(X, k=2)[0][:, 1].min())  # closest Euclidean pair
    r, gamma, v = QP_RADIUS, QP_GAIN, QP_MAX_SPEED
    to_centre = X.mean(axis=0) - X
    norm = np.maximum(np.linalg.norm(to_centre, axis=1), 1e-9)
    u_hat = QP_ASKED_SPEED * to_centre / norm[:, None]

    t0 = time.perf_counter()
    qp = build_qp(X, u_hat, r, gamma, v)
    cones = [clarabel.NonnegativeConeT(k) if kind == "nonnegative"
             else clarabel.SecondOrderConeT(k) for kind, k in qp["cones"]]
    t1 = time.perf_counter()
    solver = clarabel.DefaultSolver(qp["P"], qp["q"], qp["A"], qp["b"], cones, qp_settings())
    t2 = time.perf_counter()
    sol = solver.solve()
    t3 = time.perf_counter()
    status = str(sol.status)
    solved = sol.status in (clarabel.SolverStatus.Solved, clarabel.SolverStatus.AlmostSolved)
    out = {
        "wall_time_s": t3 - t0,
        "build_s": t1 - t0,
        "setup_s": t2 - t1,
        "solve_s": t3 - t2,
        "solve_and_setup_s": t3 - t1,
        "clarabel_total_time_s": float(sol.solve_time),  # its own timer: setup + solve
        "status": status,
        "iterations": int(sol.iterations),
        "pair_rows": qp["pair_rows"],
        "pairs_within_D": qp["pairs_within_D"],
        "pair_rows_can_bind": qp["pair_rows_can_bind"],
        "speed_cones": qp["speed_cones"],
        "constraint_rows": int(qp["A"].shape[0]),
        "variables": int(qp["A"].shape[1]),
        "nnz_A": int(qp["A"].nnz),
        "u_hat_satisfies_all_rows": qp["satisfied"],
        "radius": r,
        "min_distance": dmin,
        "gain": gamma,
        "max_speed": v,
        "asked_speed": QP_ASKED_SPEED,
        "binding_distance": qp["binding_distance"],
        "sigma": qp["sigma"],
    }
    if solved:
        u = np.asarray(sol.x).reshape(n, d) * qp["sigma"]
        i, j, xij, bound = qp["pair_data"]
        lhs = (-2.0 * xij * (u[i] - u[j])).sum(axis=1)
        out.update({
            "max_pair_violation": float(np.max(lhs - bound)) if lhs.size else None,
            "active_pair_rows": int(np.sum(lhs >= bound - 1e-6 * (1.0 + np.abs(bound)))),
            "max_robot_speed": float(np.max(np.linalg.norm(u, axis=1))),
            "distance_to_u_hat": float(np.linalg.norm(u - u_hat)),
        })
    log(f"qp: {out['pair_rows']} pair rows, build {out['build_s'] * 1e3:.3f} ms, setup "
        f"{out['setup_s'] * 1e3:.3f} ms, solve {out['solve_s'] * 1e3:.3f} ms, {status}")
    return out


# --------------------------------------------------------------------------------------


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--target", required=True,
                   help="TARGET.json with dim, c, metric and `eigenvalues` or `formation`")
    p.add_argument("--start", help="START.json: array of rows or {\"formation\": rows}; "
                                   "default: uniform in a box of side sqrt(n/10), --seed")
    p.add_argument("--seed", type=int, default=1, help="random start seed without --start")
    p.add_argument("--work", default=",".join(WORK),
                   help="comma-separated subset of " + ",".join(WORK))
    p.add_argument("--max-seconds", type=float, default=120.0,
                   help="wall-clock cap for design and for flow, each")
    p.add_argument("--blas-threads", help="OpenBLAS threads (default 1, or the environment's "
                   "OPENBLAS_NUM_THREADS); read before NumPy loads")
    args = p.parse_args(argv)

    work = [w.strip() for w in args.work.split(",") if w.strip()]
    for w in work:
        if w not in WORK:
            log(f"error: unknown work item {w!r} (choose from {', '.join(WORK)})")
            return 2
    try:
        # All n moments are computed for an eigenvalue target: the high ones overflow
        # at large n and are never used here (s = 4).
        with np.errstate(over="ignore", invalid="ignore"):
            target = Target(args.target)
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as e:
        log(f"error: {args.target}: {e}")
        return 2
    if target.eigenvalues is None:
        log("error: the target needs `eigenvalues` or `formation`")
        return 2
    n, d = target.n, target.model.dim
    if args.start:
        rows, side = load_start(args.start), None
    else:
        side = default_side(n, d)
        rows = random_box(n, d, args.seed, side)
    if rows.shape != (n, d):
        log(f"error: start has shape {rows.shape}, the target needs ({n}, {d})")
        return 2
    x0 = rows.reshape(-1)

    out = {
        "target": target.name,
        "n": n,
        "dim": d,
        "c": target.model.c,
        "metric": target.model.metric,
        "start": args.start or f"uniform, box side {side:.6g}, seed {args.seed}",
        "max_seconds": args.max_seconds,
        "openblas_num_threads": os.environ.get("OPENBLAS_NUM_THREADS"),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
    }
    if "qp" in work:
        try:
            import clarabel
            out["clarabel"] = clarabel.__version__
        except ImportError:
            pass
    for w in work:
        try:
            if w == "gradient":
                out[w] = work_gradient(target, x0)
            elif w == "design":
                out[w] = work_design(target, x0, args.max_seconds)
            elif w == "flow":
                out[w] = work_flow(target, x0, args.max_seconds)
            else:
                out[w] = work_qp(rows)
        except Exception as e:  # report, do not die: the other items still run
            log(f"{w}: raised {type(e).__name__}: {e}")
            log("".join(traceback.format_exc().splitlines(True)[-6:]))
            out[w] = {"error": f"{type(e).__name__}: {e}"}
    print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
