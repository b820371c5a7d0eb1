"""Type stubs of spectral_design."""

import os
from typing import Any, Literal, Optional, Union

import numpy as np
import numpy.typing as npt

Target = Union[str, "os.PathLike[str]", dict[str, Any]]
"""A target file's path, or a dict in the target schema (docs/target.schema.json)."""

__version__: str

def spectrum(
    formation: npt.ArrayLike,
    c: float = 1.0,
    metric: Literal["l1", "l2"] = "l2",
    matrix: Literal["adjacency", "laplacian"] = "adjacency",
) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """The eigenvalues (ascending) and the moments m_1..m_n of a formation's network
    (the moments up to the first beyond the double range, as the CLI lists them: a
    300-robot Laplacian's m_k overflows for large k).

    ``formation`` is an (n, d) array of positions, d = 1, 2 or 3. The network has the
    weights a_ij = exp(-c * ||x_i - x_j||) in the ``metric`` (a_ii = 0); ``matrix`` is A
    itself or its Laplacian L = D - A. m_k = tr(M^k) / n.
    """

def check(target: Target) -> dict[str, Any]:
    """The realizability check: ``verdict`` ("realizable", "unrealizable" or "unknown";
    "feasible" or "infeasible" for an objective target) and the necessary conditions
    (``checks``), each with its name, whether it passed, its margin and why."""

def optimize(
    target: Target, starts: Optional[int] = None, seed: int = 1
) -> dict[str, Any]:
    """The offline design: the formation nearest to the target spectrum under the
    target's spacing and workspace. ``formation`` is an (n, d) array, ``max_error`` the
    largest eigenvalue (or moment) error, ``violation`` the constraint violation.

    ``starts`` random starts (default 16; for a connectivity objective, 4 besides the
    start from the best lattice patch), drawn from ``seed``."""

def flow(
    target: Target,
    start: Optional[npt.ArrayLike] = None,
    seed: int = 1,
    moments: Optional[int] = None,
    cost: Literal["moments", "eigen", "weighted"] = "moments",
    horizon: float = 2000.0,
    max_steps: Optional[int] = None,
    safety_radius: Optional[float] = None,
) -> dict[str, Any]:
    """The paper's gradient controller u = -grad(f_s + b_s) from ``start`` (an (n, d)
    array; default a random start from ``seed``, uniform in the workspace, else in the unit
    square or cube in units of ``1/c``), matching
    the first ``moments`` moments (default min(4, the target's moments_to_match)) or the
    eigenvalues (``cost="eigen"``), up to ``horizon``.

    ``max_steps`` bounds the integrator's steps (default 1 000 000): a run that reaches
    it ends with ``ended_by == "step_limit"``. ``safety_radius`` turns on the safety
    filter, as ``flow --safety-radius``: no two robots closer than it (Euclidean), and
    the robots kept in the target's workspace; the random start then keeps the radius.

    The report (``final_formation``, ``max_eigenvalue_error``, ``ended_by``, ...) with
    the trajectory as ``t`` (T,) and ``x`` (T, n, d)."""

def pipeline(
    target: Target, seed: int = 1, max_steps: Optional[int] = None
) -> dict[str, Any]:
    """The whole job of ``spectral-design TARGET``: check, design, then the gradient flow
    and design-then-go from one random start (``seed``), with the safety filter on when
    the target has a spacing; ``max_steps`` bounds each motion's steps. ``["flow"]`` and ``["direct"]`` carry each motion's report
    and its trajectory as ``t`` (T,) and ``x`` (T, n, d); ``["comparison"]`` compares
    them."""
