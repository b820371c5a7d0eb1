//! Small convex QPs through Clarabel, `min ½ zᵀPz + qᵀz` subject to `Az + s = b`,
//! `s ∈ K`: the designer's projections and Gauss–Newton steps and the safety filter all
//! solve one. Here once: the constraint rows, the settings, the status read after every
//! solve.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, SolverError, SolverStatus,
    SupportedConeT,
};

/// Constraint rows `a_iᵀz + s_i = b_i` gathered one at a time, as sparse triplets.
#[derive(Default)]
pub(crate) struct Rows {
    rows: Vec<usize>,
    cols: Vec<usize>,
    vals: Vec<f64>,
    b: Vec<f64>,
}

impl Rows {
    /// Add the row `Σ v_k z_k + s = rhs`.
    pub(crate) fn push(&mut self, entries: impl IntoIterator<Item = (usize, f64)>, rhs: f64) {
        let m = self.b.len();
        for (k, v) in entries {
            self.rows.push(m);
            self.cols.push(k);
            self.vals.push(v);
        }
        self.b.push(rhs);
    }

    /// Rows so far.
    pub(crate) fn len(&self) -> usize {
        self.b.len()
    }

    /// `A` (with `columns` variables) and `b`.
    pub(crate) fn into_matrix(self, columns: usize) -> (CscMatrix<f64>, Vec<f64>) {
        let m = self.b.len();
        (
            CscMatrix::new_from_triplets(m, columns, self.rows, self.cols, self.vals),
            self.b,
        )
    }
}

/// Why a QP gave no solution.
#[derive(Debug)]
pub(crate) enum Failure {
    /// Clarabel refused the data.
    Setup(SolverError),
    /// Clarabel ran and ended with this status (infeasible, iteration limit, …).
    Unsolved(SolverStatus),
}

/// Clarabel's settings, quiet: its defaults, or, for the many small QPs of the safety
/// filter, `max_iter` iterations without iterative refinement.
pub(crate) fn settings(max_iter: Option<u32>) -> DefaultSettings<f64> {
    let mut s = DefaultSettingsBuilder::default();
    s.verbose(false);
    if let Some(max_iter) = max_iter {
        // Iterative refinement of the KKT solves costs a third of the time of these small
        // QPs and is not needed: a `Solved` status is judged on the true residuals anyway.
        s.iterative_refinement_enable(false).max_iter(max_iter);
    }
    s.build().expect("constant settings are valid")
}

/// Solve the QP; `Solved` and `AlmostSolved` give the primal solution `z`.
pub(crate) fn solve(
    p: &CscMatrix<f64>,
    q: &[f64],
    a: &CscMatrix<f64>,
    b: &[f64],
    cones: &[SupportedConeT<f64>],
    settings: DefaultSettings<f64>,
) -> Result<Vec<f64>, Failure> {
    let mut solver = DefaultSolver::new(p, q, a, b, cones, settings).map_err(Failure::Setup)?;
    solver.solve();
    match solver.solution.status {
        SolverStatus::Solved | SolverStatus::AlmostSolved => Ok(solver.solution.x),
        status => Err(Failure::Unsolved(status)),
    }
}
