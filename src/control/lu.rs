//! The Newton matrices' LU for the implicit integrators: faer's partial pivoting.
//!
//! diffsol's `FaerLU` factors by complete pivoting, which searches the whole trailing
//! matrix for every pivot and so cannot block its updates: 17 ms for a 400 × 400 Newton
//! matrix (200 robots in the plane) and 55 ms at 600 × 600 (in space), against 5 and
//! 14 ms by partial pivoting, LAPACK's `dgesv` choice. A 200-robot flow factors a few
//! hundred of them. The matrices are `I − hγJ` for the flow's Jacobian `J`, near the
//! identity at the step sizes BDF takes through the fast transients, where row pivoting
//! is as stable as LAPACK's solvers rely on.

use diffsol::{FaerContext, FaerMat, LaError, Matrix, MatrixCommon, Vector};
use diffsol_la::{LinearOp, LinearSolver};
use faer::Par;
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::lu::partial_pivoting::{factor, solve};
use faer::perm::Perm;
use faer::reborrow::Reborrow;
use faer::{Conj, Mat};

type V = <FaerMat<f64> as MatrixCommon>::V;

/// An LU factorization with row pivoting of each Newton matrix, one thread (the flows run
/// side by side in a sweep, one per thread, and a 400 × 400 factorization does not gain
/// from a second).
#[derive(Default)]
pub(crate) struct PartialPivotingLu {
    matrix: Option<FaerMat<f64>>,
    factors: Option<(Mat<f64>, Perm<usize>)>,
}

impl LinearSolver<FaerMat<f64>> for PartialPivotingLu {
    fn set_linearisation<C: LinearOp<T = f64, V = V, M = FaerMat<f64>, C = FaerContext>>(
        &mut self,
        op: &C,
    ) {
        let matrix = self
            .matrix
            .as_mut()
            .expect("diffsol sets the sparsity before the linearisation");
        op.matrix_inplace(matrix);
        let n = matrix.nrows();
        let mut lu = Mat::from_fn(n, n, |i, j| matrix[(i, j)]);
        let (mut fwd, mut inv) = (vec![0usize; n], vec![0usize; n]);
        factor::lu_in_place(
            lu.as_mut(),
            &mut fwd,
            &mut inv,
            Par::Seq,
            MemStack::new(&mut MemBuffer::new(
                factor::lu_in_place_scratch::<usize, f64>(n, n, Par::Seq, Default::default()),
            )),
            Default::default(),
        );
        let perm = Perm::new_checked(fwd.into_boxed_slice(), inv.into_boxed_slice(), n);
        self.factors = Some((lu, perm));
    }

    fn solve_in_place(&self, x: &mut V) -> Result<(), LaError> {
        self.solve(x, false)
    }

    fn solve_transpose_in_place(&self, x: &mut V) -> Result<(), LaError> {
        self.solve(x, true)
    }

    fn set_sparsity<C: LinearOp<T = f64, V = V, M = FaerMat<f64>, C = FaerContext>>(
        &mut self,
        op: &C,
    ) {
        self.matrix = Some(FaerMat::new_from_sparsity(
            op.nrows(),
            op.ncols(),
            op.sparsity(),
            *op.context(),
        ));
        self.factors = None;
    }
}

impl PartialPivotingLu {
    fn solve(&self, x: &mut V, transpose: bool) -> Result<(), LaError> {
        let Some((lu, perm)) = &self.factors else {
            return Err(LaError::Other("the LU is not factored yet".into()));
        };
        let n = lu.nrows();
        if x.len() != n {
            return Err(LaError::Other(format!(
                "a right-hand side of {} entries for an LU of order {n}",
                x.len()
            )));
        }
        let mut rhs = Mat::from_fn(n, 1, |i, _| x[i]);
        let mut scratch = MemBuffer::new(if transpose {
            solve::solve_transpose_in_place_scratch::<usize, f64>(n, 1, Par::Seq)
        } else {
            solve::solve_in_place_scratch::<usize, f64>(n, 1, Par::Seq)
        });
        let stack = MemStack::new(&mut scratch);
        // The two solves take the same arguments.
        let solve_with = if transpose {
            solve::solve_transpose_in_place_with_conj::<usize, f64>
        } else {
            solve::solve_in_place_with_conj::<usize, f64>
        };
        solve_with(
            lu.rb(),
            lu.rb(),
            perm.rb(),
            Conj::No,
            rhs.as_mut(),
            Par::Seq,
            stack,
        );
        for i in 0..n {
            x[i] = rhs[(i, 0)];
        }
        Ok(())
    }
}
