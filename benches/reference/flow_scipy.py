#!/usr/bin/env python3
"""SciPy reference for the paper's gradient controller, u = -grad_x (f_s + b_s).

A deliberately plain NumPy/SciPy implementation of the law in src/costs.rs and
src/network.rs (derivation: docs/controller.md), integrated with SciPy's LSODA,
Radau, BDF or RK45 so the Rust integrator can be compared side by side.

    a_ij = exp(-c ||x_i - x_j||)   (l1 or l2), a_ii = 0
    m_k  = tr(A^k)/n = mean(lambda^k)                      k = 1..s
    f_s  = sum_{k=1..s} (1/4k) (m_k - m*_k)^2
    b_s  = sum_{k=2..s} (eps/4k) (m_k - m*_k)^-2, +inf if some m_k <= m*_k (outside F)
    eigen cost: F = 1/2 sum_i (lambda_i - lambda*_i)^2 (sorted), no barrier

Gradient: dF/dA = V diag(dF/dlambda) V^T (numpy.linalg.eigh), then
dF/dx_i = sum_j 2 G_ij (-c a_ij) d||x_i - x_j||/dx_i, zero subgradient where the
norm is not differentiable (exactly NetworkModel::pull_back).

Outside F the velocity is NaN (default) or 1e30 (--outside big, what src/motion.rs
returns). SciPy 1.17 with NaN: RK45 rejects the step (NaN error norm is never < 1,
step x 0.2); Radau takes it as a Newton failure (isfinite check, step x 0.5); LSODA
ACCEPTS it (its error test passes on NaN) and the run ends "non_finite"; BDF raises
ValueError in lu_factor, as it re-evaluates the Jacobian at the predicted point, which
is outside F. With 1e30 all four reject correctly. Every accepted state is checked
(in F, finite, the Rust stopping rule), so a wrong acceptance is reported, not hidden.

The core (Model, costs, evaluate) is imported by design_scipy.py and
gradient_scipy.py. stdout carries only JSON (one object per line, one per method);
diagnostics go to stderr. See README.md beside this file.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np
from scipy.integrate import BDF, LSODA, RK45, Radau

# --------------------------------------------------------------------------------------
# The model: positions -> adjacency, and the chain rule back (src/network.rs)
# --------------------------------------------------------------------------------------


class Model:
    """dim, decay constant c and metric ("l1" | "l2"), as NetworkModel."""

    def __init__(self, dim: int, c: float, metric: str):
        if dim not in (1, 2, 3):
            raise ValueError(f"dim must be 1..3, got {dim}")
        if not (math.isfinite(c) and c > 0):
            raise ValueError(f"c must be finite and > 0, got {c}")
        if metric not in ("l1", "l2"):
            raise ValueError(f'metric must be "l1" or "l2", got {metric!r}')
        self.dim, self.c, self.metric = dim, float(c), metric

    def geometry(self, x: np.ndarray):
        """(A, diff, dist) for stacked positions x (length n*dim)."""
        X = np.asarray(x, dtype=float).reshape(-1, self.dim)
        diff = X[:, None, :] - X[None, :, :]  # diff[i, j] = x_i - x_j
        if self.metric == "l1":
            dist = np.abs(diff).sum(axis=-1)
        else:
            dist = np.sqrt((diff * diff).sum(axis=-1))
        A = np.exp(-self.c * dist)
        np.fill_diagonal(A, 0.0)
        return A, diff, dist

    def adjacency(self, x: np.ndarray) -> np.ndarray:
        return self.geometry(x)[0]

    def distance_gradient(self, diff: np.ndarray, dist: np.ndarray) -> np.ndarray:
        """D[i, j] = d||x_i - x_j|| / dx_i, zero where not differentiable."""
        if self.metric == "l1":
            return np.sign(diff)  # sign(0) = 0: the zero subgradient
        safe = np.where(dist > 0.0, dist, 1.0)
        return np.where((dist > 0.0)[..., None], diff / safe[..., None], 0.0)

    def pull_back(self, A, diff, dist, G) -> np.ndarray:
        """grad_x F from G = dF/dA (n x n, entries taken as independent):
        dF/dx_i = sum_j S_ij D_ij with S_ij = -c a_ij (G_ij + G_ji) (= 2 G_ij (-c a_ij)
        for symmetric G) and D_ij = d||x_i - x_j||/dx_i; S_ii = 0 as a_ii = 0."""
        S = -self.c * A * (G + G.T)
        if self.metric == "l1":
            # sum_j S_ij sign(x_ir - x_jr), sign(0) = 0
            return np.einsum("ij,ijr->ir", S, np.sign(diff)).reshape(-1)
        # sum_j S_ij (x_i - x_j)/||x_i - x_j||, zero for coincident robots
        W = np.divide(S, dist, out=np.zeros_like(S), where=dist > 0.0)
        return np.einsum("ij,ijr->ir", W, diff).reshape(-1)


# --------------------------------------------------------------------------------------
# Spectral costs as functions of the ascending eigenvalues (src/costs.rs)
# --------------------------------------------------------------------------------------


def moment_scale(n: int, s: int) -> float:
    """costs::moment_scale: 1 unless some moment up to order s could exceed 1e100."""
    bound = float(max(n, 2) - 1)
    return 1.0 if s * math.log10(bound) <= 100.0 else bound


def _powers(t: np.ndarray, s: int) -> np.ndarray:
    """P[i, k] = t_i^k, k = 0..s, by repeated multiplication (as the Rust loops)."""
    return np.vander(t, s + 1, increasing=True)


def moments_of(lam: np.ndarray, s: int, sigma: float = 1.0) -> np.ndarray:
    """m_k(A/sigma) = mean((lambda/sigma)^k), k = 1..s."""
    t = np.asarray(lam, dtype=float) / sigma
    return _powers(t, s)[:, 1:].mean(axis=0)


class MomentCost:
    """f_s (+ b_s when epsilon is given) on target moments m*_1..m*_s (unscaled).

    sigma != 1 matches the moments of A/sigma (costs::MomentCost::with_scale); the
    barrier uses the same scaled moments (costs::Barrier::with_scale)."""

    def __init__(self, target_moments, epsilon: float | None = 1e-12, sigma: float = 1.0):
        self.target = np.asarray(target_moments, dtype=float)
        self.s = self.target.size
        self.k = np.arange(1, self.s + 1, dtype=float)
        self.w = 1.0 / (4.0 * self.k)
        self.sigma = float(sigma)
        with np.errstate(over="ignore", invalid="ignore"):
            self.scaled_target = self.target / self.sigma ** self.k
        # The barrier needs s >= 2 (k = 1 is left out: m_1 = 0 = m*_1 always).
        self.epsilon = epsilon if (epsilon is not None and self.s >= 2) else None
        if self.epsilon is not None and not (math.isfinite(self.epsilon) and self.epsilon > 0):
            raise ValueError(f"barrier constant must be finite and > 0, got {epsilon}")
        if self.epsilon is not None:
            self.wb = self.epsilon / (4.0 * self.k[1:])

    @classmethod
    def from_eigenvalues(cls, target_eigenvalues, s: int, epsilon: float | None = 1e-12,
                         sigma: float = 1.0) -> "MomentCost":
        """The same cost with the target moments taken from a spectrum, already scaled
        (m~*_k = mean((lambda*/sigma)^k)), so they stay finite where the unscaled
        m*_k = sigma^k m~*_k would overflow (n = 1000, s = n)."""
        scaled = moments_of(target_eigenvalues, s, sigma)
        with np.errstate(over="ignore", invalid="ignore"):
            cost = cls(scaled * sigma ** np.arange(1, s + 1, dtype=float), epsilon, sigma)
        cost.scaled_target = scaled
        return cost

    def residuals(self, lam) -> np.ndarray:
        """e_k = m~_k - m~*_k."""
        return moments_of(lam, self.s, self.sigma) - self.scaled_target

    def inside(self, lam) -> bool:
        """x in F: m_k > m*_k for k = 2..s (always true without a barrier)."""
        if self.epsilon is None:
            return True
        return bool(np.all(self.residuals(lam)[1:] > 0.0))

    def value(self, lam) -> float:
        return self.value_and_derivative(lam, derivative=False)[0]

    def value_and_derivative(self, lam, derivative: bool = True):
        lam = np.asarray(lam, dtype=float)
        n = lam.size
        P = _powers(lam / self.sigma, self.s)
        e = P[:, 1:].sum(axis=0) / n - self.scaled_target
        f = float(self.w @ (e * e))
        ck = 2.0 * self.w * e  # dF/dm~_k
        if self.epsilon is not None:
            eb = e[1:]
            if eb.min() <= 0.0:
                # Outside F: +inf (the mirror image of 1/e^2 is no barrier).
                return math.inf, (np.zeros(n) if derivative else None)
            f += float(self.wb @ (1.0 / (eb * eb)))
            ck[1:] -= 2.0 * self.wb / (eb * eb * eb)
        if not derivative:
            return f, None
        # dF/dlambda_i = sum_k ck (k/(n sigma)) (lambda_i/sigma)^(k-1)
        return f, P[:, :-1] @ (ck * self.k) / (n * self.sigma)


class EigenvalueCost:
    """1/2 sum_i (lambda_i - lambda*_i)^2 over sorted eigenvalues; no barrier."""

    def __init__(self, target_eigenvalues):
        self.target = np.sort(np.asarray(target_eigenvalues, dtype=float))
        self.epsilon = None

    def inside(self, lam) -> bool:
        return True

    def value(self, lam) -> float:
        e = np.asarray(lam) - self.target
        return float(0.5 * e @ e)

    def value_and_derivative(self, lam, derivative: bool = True):
        e = np.asarray(lam) - self.target
        return float(0.5 * e @ e), (e if derivative else None)


def evaluate(model: Model, x, cost):
    """(F, grad_x F, eigenvalues) through one eigh: G = V diag(dF/dlambda) V^T."""
    A, diff, dist = model.geometry(x)
    lam, V = np.linalg.eigh(A)  # ascending
    f, h = cost.value_and_derivative(lam)
    G = (V * h) @ V.T
    return f, model.pull_back(A, diff, dist, G), lam


# --------------------------------------------------------------------------------------
# Targets and starts (docs/targets.md)
# --------------------------------------------------------------------------------------


class Target:
    def __init__(self, path: str):
        with open(path) as fh:
            raw = json.load(fh)
        self.name = raw.get("name", path)
        self.model = Model(int(raw["dim"]), float(raw["c"]), raw["metric"])
        given = [k for k in ("formation", "eigenvalues", "moments") if k in raw]
        if len(given) != 1:
            raise ValueError("give exactly one of `formation`, `eigenvalues` or `moments`")
        self.kind = given[0]
        self.formation = None
        if self.kind == "formation":
            rows = np.asarray(raw["formation"], dtype=float)
            if rows.ndim != 2 or rows.shape[1] != self.model.dim:
                raise ValueError("formation rows must have `dim` numbers each")
            self.formation = rows.reshape(-1)
            self.eigenvalues = np.linalg.eigvalsh(self.model.adjacency(self.formation))
            self.n = rows.shape[0]
            self.moments = moments_of(self.eigenvalues, self.n)
        elif self.kind == "eigenvalues":
            self.eigenvalues = np.sort(np.asarray(raw["eigenvalues"], dtype=float))
            self.n = self.eigenvalues.size
            self.moments = moments_of(self.eigenvalues, self.n)
        else:
            # Moments only: no spectrum (the Rust code recovers one when s = n; not here).
            self.eigenvalues = None
            self.moments = np.asarray(raw["moments"], dtype=float)
            if "n" not in raw:
                raise ValueError("a `moments` target needs `n`")
            self.n = int(raw["n"])
            if self.moments.size > self.n:
                raise ValueError("more moments than robots")
        if "n" in raw and int(raw["n"]) != self.n:
            raise ValueError(f"`n` = {raw['n']} disagrees with the data ({self.n})")
        self.moments_to_match = int(raw.get("moments_to_match", self.moments.size))


def load_start(path: str) -> np.ndarray:
    """A bare array of rows, or an object with a "formation" field."""
    with open(path) as fh:
        raw = json.load(fh)
    rows = raw["formation"] if isinstance(raw, dict) else raw
    return np.asarray(rows, dtype=float)


def contract_into_F(x0: np.ndarray, dim: int, inside) -> tuple[np.ndarray, float, int]:
    """The controller's remedy (Controller::enter_feasible_set): contract about the
    centroid by phi = 0.95^j, j = 1..400, until `inside`. Returns (x, phi, j); phi = 1
    when x0 is already inside, phi = nan when no contraction enters F."""
    if inside(x0):
        return x0, 1.0, 0
    X = x0.reshape(-1, dim)
    centroid = X.mean(axis=0)
    phi = 1.0
    for j in range(1, 401):
        phi *= 0.95
        xs = (centroid + phi * (X - centroid)).reshape(-1)
        if inside(xs):
            return xs, phi, j
    return x0, math.nan, -1


def check_gradient(model: Model, x, cost, steps=(1e-4, 1e-5, 1e-6, 1e-7)) -> dict:
    """The analytic gradient against central differences of 2nd and 4th order, for
    several steps h (each capped at gap/100: the sorted-eigenvalue cost is smooth only
    between eigenvalue crossings, as in tests/costs.rs). Near the barrier the cost is
    steep (b ~ eps/e^2 with e ~ eps^(1/4)), so large steps are inaccurate there and the
    best step is reported too."""
    x = np.asarray(x, dtype=float)
    f, g, lam = evaluate(model, x, cost)
    gap = float(np.min(np.diff(lam)))
    scale = float(np.max(np.abs(g)))
    rows = []
    for h in sorted({min(h, gap / 100.0) for h in steps}, reverse=True):
        fd2, fd4 = np.zeros_like(x), np.zeros_like(x)
        for i in range(x.size):
            e = np.zeros_like(x)
            e[i] = h
            fp, fm = evaluate(model, x + e, cost)[0], evaluate(model, x - e, cost)[0]
            fp2 = evaluate(model, x + 2 * e, cost)[0]
            fm2 = evaluate(model, x - 2 * e, cost)[0]
            fd2[i] = (fp - fm) / (2 * h)
            fd4[i] = (-fp2 + 8 * fp - 8 * fm + fm2) / (12 * h)
        rows.append({"step": h,
                     "max_rel_error_central2": float(np.max(np.abs(fd2 - g)) / scale),
                     "max_rel_error_central4": float(np.max(np.abs(fd4 - g)) / scale)})
    return {
        "value": f,
        "gradient_max_abs": scale,
        "min_eigenvalue_gap": gap,
        "by_step": rows,
        "best_rel_error_central2": min(r["max_rel_error_central2"] for r in rows),
        "best_rel_error_central4": min(r["max_rel_error_central4"] for r in rows),
        "translation_residual": float(np.max(np.abs(g.reshape(-1, model.dim).sum(axis=0)))),
    }


def log(*a):
    print(*a, file=sys.stderr, flush=True)


# --------------------------------------------------------------------------------------
# The closed loop for SciPy
# --------------------------------------------------------------------------------------

REJECT_VELOCITY = 1e30  # what the Rust loop returns outside F (src/motion.rs)


class Field:
    """u(x) = -grad F with counters and a one-point cache for the step monitor."""

    def __init__(self, model: Model, cost, outside: str = "nan"):
        self.model, self.cost, self.outside = model, cost, outside
        self.calls = 0  # every evaluation of u by the integrator (incl. FD Jacobians)
        self.outside_calls = 0  # of which at points outside F or non-finite
        self.nonfinite_calls = 0  # of which at non-finite points
        self.last_x = None
        self.last = None  # (F, lam)

    def __call__(self, t, y):
        self.calls += 1
        if not np.all(np.isfinite(y)):
            # A stage built from an earlier NaN stage (explicit RK): reject as well.
            self.outside_calls += 1
            self.nonfinite_calls += 1
            fill = math.nan if self.outside == "nan" else REJECT_VELOCITY
            return np.full(y.shape, fill)
        f, g, lam = evaluate(self.model, y, self.cost)
        self.last_x = y.copy()
        self.last = (f, lam)
        if f == math.inf:
            self.outside_calls += 1
            fill = math.nan if self.outside == "nan" else REJECT_VELOCITY
            return np.full_like(g, fill)
        return -g


def run_method(method: str, field: Field, x0, args):
    """Integrate over [0, horizon] with one SciPy method, stepping the OdeSolver
    directly (what solve_ivp does, without storing the path), and check every accepted
    state as the Rust loop does: still in F, and the stopping rule."""
    cls = {"LSODA": LSODA, "Radau": Radau, "BDF": BDF, "RK45": RK45}[method]
    model, cost = field.model, field.cost
    solver = cls(field, 0.0, np.array(x0, dtype=float), args.horizon,
                 rtol=args.rtol, atol=args.atol)
    checks = 0  # accepted states not evaluated last by the integrator: one eigvalsh each
    stop_gradients = 0  # exact gradients taken for the stopping rule
    steps = 0
    ending, message = None, None
    t_prev, y_prev = solver.t, solver.y.copy()
    while solver.status == "running":
        msg = solver.step()
        if solver.status == "failed":
            ending, message = "integrator_error", msg
            break
        steps += 1
        y = solver.y
        if not np.all(np.isfinite(y)):
            ending = "non_finite"
            message = f"the integrator accepted a non-finite state at t = {solver.t}"
            break
        if field.last_x is not None and np.array_equal(field.last_x, y):
            f, lam = field.last
        else:
            checks += 1
            lam = np.linalg.eigvalsh(model.adjacency(y))
            f = cost.value(lam) if cost.inside(lam) else math.inf
        if f == math.inf:
            ending = "left_F"
            message = f"an accepted step at t = {solver.t} left F; the motion is cut there"
            break
        t_prev_step, y_prev_step = t_prev, y_prev
        t_prev, y_prev = solver.t, y.copy()
        if args.stop_rule:
            if f < args.cost_tolerance:
                ending, message = "converged", f"cost {f:.3e} below tolerance"
                break
            dt = solver.t - t_prev_step
            speed = np.linalg.norm(y - y_prev_step) / dt if dt > 0 else math.inf
            if speed < 10.0 * args.gradient_tolerance:
                stop_gradients += 1
                gnorm = float(np.linalg.norm(evaluate(model, y, cost)[1]))
                if gnorm < args.gradient_tolerance:
                    ending, message = "converged", f"gradient norm {gnorm:.3e} below tolerance"
                    break
        if steps >= args.max_steps:
            ending, message = "step_limit", f"{steps} accepted steps (--max-steps)"
            break
    if ending is None:
        ending, message = "horizon", "horizon reached"
    return {
        "solver": solver,
        "t_final": float(t_prev),
        "y_final": y_prev,
        "steps": steps,
        "ending": ending,
        "message": message,
        "checks": checks,
        "stop_gradients": stop_gradients,
    }


JACOBIAN = {
    "LSODA": "LSODA's own finite differences (stiff mode), calls counted in nfev; njev = LU count",
    "Radau": "scipy num_jac through fun_vectorized, NOT counted in nfev: ~nd calls per njev",
    "BDF": "scipy num_jac through fun_vectorized, NOT counted in nfev: ~nd calls per njev",
    "RK45": "none (explicit)",
}


def summarize(method, res, field, target, cost, s, best, times, extra):
    solver = res["solver"]
    model = field.model
    nd = res["y_final"].size
    y = res["y_final"]
    lam = np.linalg.eigvalsh(model.adjacency(y))
    m = moments_of(lam, s)
    f, g, _ = evaluate(model, y, cost)
    nfev, njev = int(solver.nfev), int(getattr(solver, "njev", 0) or 0)
    if method in ("Radau", "BDF"):
        nfev_total = nfev + njev * nd
    else:
        nfev_total = nfev
    out = {
        "method": method,
        "success": res["ending"] in ("horizon", "converged"),
        "message": res["message"],
        "ended_by": res["ending"],
        "t_final": res["t_final"],
        "steps": res["steps"],
        "nfev": nfev,
        "njev": njev,
        "nlu": int(getattr(solver, "nlu", 0) or 0),
        "nfev_total": nfev_total,
        "nfev_total_rule": {
            "LSODA": "nfev (LSODA's FD Jacobian calls are already in it)",
            "Radau": "nfev + njev*nd",
            "BDF": "nfev + njev*nd",
            "RK45": "nfev",
        }[method],
        "gradient_evaluations": field.calls,
        "outside_F_evaluations": field.outside_calls,
        "nonfinite_state_evaluations": field.nonfinite_calls,
        "monitor_eigvalsh": res["checks"],
        "monitor_gradients": res["stop_gradients"],
        "jacobian": JACOBIAN[method],
        "wall_time_s": best,
        "wall_times_s": times,
        "final_cost": f,
        "final_gradient_norm": float(np.linalg.norm(g)),
        "final_formation": y.reshape(-1, model.dim).tolist(),
        "final_eigenvalues": lam.tolist(),
        "final_moments": m.tolist(),
        "moment_errors": (m - target.moments[:s]).tolist(),
        "max_moment_error": float(np.max(np.abs(m - target.moments[:s]))),
    }
    if target.eigenvalues is not None:
        out["max_eigenvalue_error"] = float(np.max(np.abs(lam - target.eigenvalues)))
    out.update(extra)
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--target", required=True, help="TARGET.json (docs/targets.md)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--start", help="START.json: array of rows or {\"formation\": rows}")
    src.add_argument("--seed", type=int,
                     help="random start uniform in the unit box (numpy default_rng(seed); "
                          "NOT the Rust ChaCha8 stream: use --save-start and the Rust --from)")
    p.add_argument("--save-start", metavar="FILE",
                   help="write the start (before any contraction) as {\"formation\": rows}")
    p.add_argument("--moments", type=int, help="s, moments matched (default min(4, n))")
    p.add_argument("--cost", choices=["moments", "eigen"], default="moments")
    p.add_argument("--method", default="LSODA",
                   help="LSODA|Radau|BDF|RK45|all, or a comma-separated list")
    p.add_argument("--horizon", type=float, default=2000.0)
    p.add_argument("--rtol", type=float, default=1e-6)
    p.add_argument("--atol", type=float, default=1e-8)
    p.add_argument("--epsilon", type=float, default=1e-12, help="barrier constant")
    p.add_argument("--repeat", type=int, default=1, help="time the best of R runs")
    p.add_argument("--contract-into-F", dest="contract", action="store_true",
                   help="contract a start outside F about its centroid by 0.95^j until "
                        "m_k > m*_k, k = 2..s (the Rust controller's remedy)")
    p.add_argument("--outside", choices=["nan", "big"], default="nan",
                   help="velocity returned outside F: NaN (default; LSODA and BDF cannot handle "
                        "it, see the module docstring) or 1e30 as the Rust loop")
    p.add_argument("--max-steps", type=int, default=1_000_000,
                   help="accepted-step limit (the Rust default)")
    p.add_argument("--no-stop-rule", dest="stop_rule", action="store_false",
                   help="do not stop at cost < 1e-14 or |grad| < 1e-9 (the Rust rule)")
    p.add_argument("--cost-tolerance", type=float, default=1e-14)
    p.add_argument("--gradient-tolerance", type=float, default=1e-9)
    p.add_argument("--check-gradient", action="store_true",
                   help="only compare the gradient at the (contracted) start with central "
                        "differences; print one JSON object and exit")
    args = p.parse_args(argv)

    try:
        target = Target(args.target)
    except (OSError, ValueError, KeyError, json.JSONDecodeError) as e:
        log(f"error: {args.target}: {e}")
        return 2
    model, n, d = target.model, target.n, target.model.dim
    if args.start is not None:
        rows = load_start(args.start)
    else:
        rows = np.random.default_rng(args.seed).random((n, d))
    if rows.shape != (n, d):
        log(f"error: start has shape {rows.shape}, the target needs ({n}, {d})")
        return 2
    if args.save_start:
        with open(args.save_start, "w") as fh:
            json.dump({"formation": rows.tolist()}, fh)
    s = args.moments if args.moments is not None else min(4, n)
    if not 1 <= s <= target.moments.size:
        log(f"error: --moments {s} is outside 1..={target.moments.size} (n = {n})")
        return 2
    if args.cost == "eigen":
        if target.eigenvalues is None:
            log("error: the eigenvalue cost needs the full target spectrum")
            return 2
        cost = EigenvalueCost(target.eigenvalues)
    else:
        cost = MomentCost(target.moments[:s], epsilon=args.epsilon, sigma=moment_scale(n, s))
    methods = ["LSODA", "Radau", "BDF", "RK45"] if args.method == "all" else \
        [m.strip() for m in args.method.split(",")]
    for m in methods:
        if m not in JACOBIAN:
            log(f"error: unknown method {m!r}")
            return 2

    x_given = rows.reshape(-1)
    inside = lambda x: cost.inside(np.linalg.eigvalsh(model.adjacency(x)))  # noqa: E731
    x0, phi, j = x_given, 1.0, 0
    if not inside(x_given):
        if not args.contract:
            log("error: the start is outside F = {m_k > m*_k, k = 2..s}; the barrier is "
                "infinite there (use --contract-into-F)")
            return 2
        x0, phi, j = contract_into_F(x_given, d, inside)
        if j < 0:
            log("error: no contraction brings the start into F")
            return 2
        log(f"start outside F: contracted about the centroid by {phi:.6f} = 0.95^{j}")
    if args.check_gradient:
        out = check_gradient(model, x0, cost)
        out.update({"target": target.name, "metric": model.metric, "cost": args.cost,
                    "moments_matched": s, "contraction_factor": phi})
        print(json.dumps(out))
        return 0
    sigma = moment_scale(n, s) if args.cost == "moments" else 1.0
    extra = {
        "target": target.name,
        "n": n,
        "dim": d,
        "cost": args.cost,
        "moments_matched": s,
        "moment_scale": sigma,
        "barrier_epsilon": cost.epsilon,
        "rtol": args.rtol,
        "atol": args.atol,
        "horizon": args.horizon,
        "outside_velocity": args.outside,
        "stop_rule": args.stop_rule,
        "start_formation": rows.tolist(),
        "contraction_factor": phi,
        "contraction_steps": j,
        "target_moments": target.moments[:s].tolist(),
        "target_eigenvalues": None if target.eigenvalues is None
        else target.eigenvalues.tolist(),
    }
    for method in methods:
        times, res, field = [], None, None
        for r in range(max(1, args.repeat)):
            field = Field(model, cost, args.outside)
            t0 = time.perf_counter()
            try:
                res = run_method(method, field, x0, args)
            except Exception as e:  # report, do not die: the other methods still run
                import traceback
                log(f"{method}: raised {type(e).__name__}: {e}")
                log("".join(traceback.format_exc().splitlines(True)[-6:]))
                message = f"raised {type(e).__name__}: {e}"
                res = None
                break
            times.append(time.perf_counter() - t0)
            log(f"{method} run {r + 1}: {times[-1]:.3f} s, {res['steps']} steps, "
                f"{field.calls} evaluations, {res['ending']}")
        if res is None:
            print(json.dumps({"method": method, "success": False, "ended_by": "exception",
                              "message": message, **extra}), flush=True)
            continue
        out = summarize(method, res, field, target, cost, s, min(times), times, extra)
        print(json.dumps(out), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
