"""Design mobile-robot formations whose communication network has a chosen spectrum.

The functions are the commands of the ``spectral-design`` CLI and return what the CLI
prints with ``--json``, as dicts, with numeric vectors and matrices as NumPy arrays:

- ``spectrum(formation, c=1.0, metric="l2")`` -> (eigenvalues, moments)
- ``check(target)`` -> dict with ``verdict`` and the necessary ``checks``
- ``optimize(target, starts=16, seed=1)`` -> dict with ``formation`` as an (n, d) array
- ``flow(target, start=None, seed=1, moments=None, cost="moments", horizon=2000.0,
  max_steps=None, safety_radius=None)`` -> dict with the trajectory as ``t`` (T,) and
  ``x`` (T, n, d)
- ``pipeline(target, seed=1, max_steps=None)`` -> dict; ``["flow"]`` and ``["direct"]``
  carry ``t``, ``x``

A target is a path (``str`` or ``os.PathLike``) to a target file, or a dict in the same
schema (docs/target.schema.json); NumPy arrays and scalars may stand for its lists and
numbers. Bad input raises ``ValueError`` with the CLI's one-line message. The
computations release the GIL, so threads can run several at once.
"""

from typing import Any

import numpy as np

from . import _native

__all__ = ["spectrum", "check", "optimize", "flow", "pipeline"]
__version__ = "0.1.0"


def _plain(value: Any) -> Any:
    """A target dict with NumPy arrays and scalars turned into lists and numbers."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, (np.ndarray, np.generic)):
        return value.tolist()
    return value


def _target(target: Any) -> Any:
    return _plain(target) if isinstance(target, dict) else target


def _positions(x: Any, what: str) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim != 2:
        raise ValueError(f"{what}: expected an (n, d) array of positions, got shape {a.shape}")
    return np.ascontiguousarray(a)


def _whole(name: str, value: Any, least: int) -> Any:
    """An integer setting, refused with the CLI's kind of message when out of range."""
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < least or value >= 2**64:
        raise ValueError(f"{name} must be an integer from {least} up, got {value}")
    return int(value)


def spectrum(formation, c=1.0, metric="l2", matrix="adjacency"):
    """The eigenvalues (ascending) and the moments m_1..m_n of a formation's network.

    The moments stop before the first beyond the double range (as the CLI lists them):
    for a large Laplacian, m_k overflows for large k.

    ``formation`` is an (n, d) array of positions, d = 1, 2 or 3. The network has the
    weights a_ij = exp(-c * ||x_i - x_j||) in the ``metric`` ("l1" or "l2"), a_ii = 0;
    ``matrix`` is "adjacency" (A) or "laplacian" (L = D - A). m_k = tr(M^k) / n.
    """
    return _native.spectrum(_positions(formation, "formation"), c, metric, matrix)


def check(target):
    """The realizability check (``spectral-design check --json``).

    ``verdict`` is "realizable", "unrealizable" or "unknown" ("feasible" or "infeasible"
    for a connectivity objective); ``checks`` lists the necessary conditions, each with
    its ``name``, whether it ``passed``, its ``margin`` and its reasoning.
    """
    return _native.check(_target(target))


def optimize(target, starts=None, seed=1):
    """The offline design (``spectral-design optimize --json``).

    The formation nearest to the target spectrum under its spacing and workspace:
    ``formation`` (an (n, d) array), ``eigenvalues``, ``max_error``, ``violation``,
    ``verdict``. ``starts`` random starts (default 16; for a connectivity objective, 4
    besides the start from the best lattice patch), drawn from ``seed``.
    """
    return _native.optimize(_target(target), _whole("starts", starts, 1), _whole("seed", seed, 0))


def flow(
    target,
    start=None,
    seed=1,
    moments=None,
    cost="moments",
    horizon=2000.0,
    max_steps=None,
    safety_radius=None,
):
    """The paper's gradient controller u = -grad(f_s + b_s) (``spectral-design flow --json``).

    From ``start`` (an (n, d) array; default a random start from ``seed``, uniform in
    the workspace, else in the unit square or cube in units of ``1/c``), matching the first ``moments`` moments (default min(4, the target's
    ``moments_to_match``)), or the eigenvalues with ``cost="eigen"`` ("weighted" weighs
    the moments), up to ``horizon``. The report (``final_formation``,
    ``max_eigenvalue_error``, ``ended_by``, ...) with the trajectory as ``t`` (T,) and
    ``x`` (T, n, d).

    ``max_steps`` bounds the integrator's steps (default 1 000 000; a run that reaches it
    ends with ``ended_by == "step_limit"``). ``safety_radius`` turns on the safety
    filter, as ``flow --safety-radius``: no two robots come closer than it (Euclidean),
    and the robots stay in the target's workspace; the random start then keeps the
    radius, inside the workspace.
    """
    if start is not None:
        start = _positions(start, "start")
    return _native.flow(
        _target(target),
        start,
        _whole("seed", seed, 0),
        _whole("moments", moments, 1),
        cost,
        float(horizon),
        _whole("max_steps", max_steps, 1),
        None if safety_radius is None else float(safety_radius),
    )


def pipeline(target, seed=1, max_steps=None):
    """The whole job of ``spectral-design TARGET --json``.

    Check, design, then the gradient flow and design-then-go from one random start
    (``seed``), with the safety filter on when the target has a spacing; ``max_steps``
    bounds each motion's integrator steps (default 1 000 000). ``["flow"]`` and
    ``["direct"]`` hold each motion's report and its trajectory as ``t`` (T,) and ``x``
    (T, n, d); ``["comparison"]`` compares them. On a connectivity objective there is no
    gradient flow: ``["design"]`` and ``["direct"]``.
    """
    return _native.pipeline(
        _target(target), _whole("seed", seed, 0), _whole("max_steps", max_steps, 1)
    )
