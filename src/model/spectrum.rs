//! Eigenvalues and spectral moments of the adjacency matrix, and the inverse map from
//! moments back to eigenvalues.
//!
//! The spectral moments are `m_k = tr(A^k)/n = (1/n) Σ_i λ_i^k` (the paper's eq. (2)).
//! The first `n` of them determine the spectrum: they are power sums, Newton's identities
//! turn them into the coefficients of the characteristic polynomial, and its roots are the
//! eigenvalues.

use nalgebra::{DMatrix, DVector, Dyn};

use crate::model::error::SpectrumError;

mod tridiagonal;

/// The eigendecomposition of a symmetric matrix, eigenvalues **ascending** with their
/// eigenvectors as the matching columns.
///
/// nalgebra returns eigenvalues unsorted; this type sorts them once, so every user sees
/// the same order.
///
/// ```
/// use nalgebra::DMatrix;
/// use spectral_design::Spectrum;
/// let a = DMatrix::from_row_slice(2, 2, &[0.0, 0.5, 0.5, 0.0]);
/// let s = Spectrum::of(&a);
/// assert!((s.values[0] + 0.5).abs() < 1e-15 && (s.values[1] - 0.5).abs() < 1e-15);
/// ```
#[derive(Debug, Clone)]
pub struct Spectrum {
    /// Eigenvalues, ascending.
    pub values: DVector<f64>,
    /// Orthonormal eigenvectors, column `i` belonging to `values[i]`.
    pub vectors: DMatrix<f64>,
}

/// From this size on, faer's self-adjoint eigendecomposition (divide and conquer) and
/// matrix product replace nalgebra's, which are faster only for small matrices
/// (docs/performance.md has the measurements).
pub(crate) const FAER_FROM: usize = 32;

/// A power of two `p` such that `a / p` has its largest entry of order one, when that
/// entry is far from one; else `None`. The QR iterations underflow to NaN on matrices
/// whose entries are all near the bottom of the double range (robots many times 1/c
/// apart have weights like 1e-200). Dividing by a power of two is exact, and the
/// eigenvectors and the scaled eigenvalues do not change.
fn rescaling(a: &DMatrix<f64>) -> Option<f64> {
    let top = a.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    if top == 0.0 || !top.is_finite() || (1e-30..=1e30).contains(&top) {
        return None;
    }
    Some(2f64.powi(top.log2().round() as i32))
}

impl Spectrum {
    /// Decompose a symmetric matrix.
    pub fn of(a: &DMatrix<f64>) -> Self {
        EigenWorkspace::with_thread_workspace(a.nrows(), true, |ws| ws.decompose(a))
    }

    /// [`Spectrum::of`] into this spectrum's buffers (see [`EigenWorkspace::decompose_into`]).
    pub(crate) fn recompute(&mut self, a: &DMatrix<f64>) {
        EigenWorkspace::with_thread_workspace(a.nrows(), true, |ws| ws.decompose_into(a, self))
    }

    /// No eigenvalues and no vectors: a buffer for [`EigenWorkspace::decompose_into`].
    pub(crate) fn empty() -> Self {
        Spectrum {
            values: DVector::zeros(0),
            vectors: DMatrix::zeros(0, 0),
        }
    }

    /// `n` values and `m × m` vectors, the buffers kept when they have the size already
    /// (their contents are then stale, to be overwritten).
    fn resize(&mut self, n: usize, m: usize) {
        if self.values.len() != n {
            self.values = DVector::zeros(n);
        }
        if self.vectors.shape() != (m, m) {
            self.vectors = DMatrix::zeros(m, m);
        }
    }

    fn sorted(values: DVector<f64>, vectors: DMatrix<f64>) -> Self {
        let n = values.len();
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|&p, &q| values[p].total_cmp(&values[q]));
        let sorted_values = DVector::from_iterator(n, order.iter().map(|&i| values[i]));
        let mut sorted_vectors = DMatrix::zeros(n, n);
        for (dst, &src) in order.iter().enumerate() {
            sorted_vectors.set_column(dst, &vectors.column(src));
        }
        Spectrum {
            values: sorted_values,
            vectors: sorted_vectors,
        }
    }

    /// The first `s` spectral moments.
    pub fn moments(&self, s: usize) -> Vec<f64> {
        moments(self.values.as_slice(), s)
    }
}

/// From this size on, [`Parallelism::Auto`] lets faer use every thread of the current
/// rayon pool for decompositions with eigenvectors (matrix products from
/// [`PRODUCT_PARALLEL_FROM`]). Measured on 2 cores (docs/performance.md): two threads
/// break even with one at n = 500 and are 10% faster at 700, 17% at 1000. Eigenvalues
/// alone stay sequential at every size (two threads were slower).
pub const PARALLEL_FROM: usize = 600;

/// From this size on, [`Parallelism::Auto`] (and [`Parallelism::Threads`]) let faer's
/// matrix products use the pool's threads, below [`PARALLEL_FROM`] too: a product splits
/// into blocks of its output, so it gains where a decomposition does not. Measured on 2
/// cores (best of 5, `n × n` times `n × n`): 1.4× at n = 100 and 200, 1.5–1.6× at 150 and
/// 300, for the full product and for its lower triangle alike. The bits are those of one
/// thread, since no sum is split.
pub const PRODUCT_PARALLEL_FROM: usize = 128;

/// From this size on, [`Parallelism::Auto`] (and [`Parallelism::Threads`]) decompose with
/// eigenvectors through LAPACK (`dsytrd`, `dstedc` and a blocked back-transformation)
/// where it is available, below [`PARALLEL_FROM`] too, where faer's sequential
/// decomposition was slower. Measured on 2 cores (best of 5, a 2-D formation's adjacency
/// matrix): faer 1.60, 4.03, 6.96, 18.0 and 36.8 ms against 1.35, 2.77, 5.18, 13.1 and
/// 26.0 ms at n = 100, 150, 200, 300 and 400.
pub const LAPACK_VECTORS_FROM: usize = 128;

/// How many threads the linear algebra of one evaluation (an eigendecomposition, a
/// matrix product) may use. The design runs its starts in parallel as well, so the two
/// kinds of parallelism share one rayon pool; the CLI's `--threads N` sizes that pool.
///
/// ```
/// use spectral_design::model::spectrum::Parallelism;
/// assert_eq!(Parallelism::Sequential.threads(5000), 1);
/// assert_eq!(Parallelism::threads_up_to(2).unwrap().threads(10), 1);
/// assert_eq!(Parallelism::threads_up_to(2).unwrap().threads(5000), 2);
/// assert!(Parallelism::threads_up_to(0).is_err());
/// assert_eq!(Parallelism::AutoFrom(300).threads(299), 1);
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Parallelism {
    /// One thread below [`PARALLEL_FROM`] (below [`PRODUCT_PARALLEL_FROM`] for matrix
    /// products), every thread of the current rayon pool from there on.
    #[default]
    Auto,
    /// Always one thread.
    Sequential,
    /// Up to this many threads, from [`PARALLEL_FROM`] on ([`PRODUCT_PARALLEL_FROM`] for
    /// matrix products).
    Threads(std::num::NonZeroUsize),
    /// As [`Parallelism::Auto`], from this many robots on instead of [`PARALLEL_FROM`]:
    /// the designer's, whose starts run one at a time where a start gets several threads
    /// (`design::optimizer::DESIGN_PARALLEL_FROM`).
    AutoFrom(usize),
}

impl Parallelism {
    /// Up to `threads` threads (≥ 1).
    pub fn threads_up_to(threads: usize) -> Result<Self, crate::model::error::SettingError> {
        let k = crate::model::error::SettingError::at_least("the number of threads", threads, 1)?;
        Ok(Parallelism::Threads(
            std::num::NonZeroUsize::new(k).expect("at least one"),
        ))
    }

    /// The threads an `n × n` problem gets.
    pub fn threads(self, n: usize) -> usize {
        self.threads_from(n, PARALLEL_FROM).unwrap_or(1)
    }

    /// The threads of an `n × n` problem for work that `Auto` and `Threads` spread from
    /// `from` robots on (`AutoFrom` from its own size, `Sequential` never): `None` below
    /// that size, the pool's threads (at most `Threads`' count) from there on, even when
    /// that is one. Every threshold of this module goes through it.
    fn threads_from(self, n: usize, from: usize) -> Option<usize> {
        let pool = rayon::current_num_threads().max(1);
        match self {
            Parallelism::Sequential => None,
            Parallelism::AutoFrom(own) => (n >= own).then_some(pool),
            Parallelism::Auto => (n >= from).then_some(pool),
            Parallelism::Threads(k) => (n >= from).then(|| k.get().min(pool)),
        }
    }

    /// faer's setting for an `n × n` problem: `Par::Seq` below the size from which it
    /// may use several threads, `Par::rayon(k)` from there on even when `k` is 1. faer
    /// runs `Par::rayon(1)` as `Par::Seq`, but the decomposition takes the LAPACK route
    /// on it ([`lapack_threads`]) as on more threads: that route's results do not depend
    /// on the thread count, and a design of 300 robots on one thread (faer's
    /// decomposition) ended at another formation than the same seed on two or more.
    pub(crate) fn par(self, n: usize) -> faer::Par {
        faer_par(self.threads_from(n, PARALLEL_FROM))
    }

    /// The threads of the LAPACK route for an `n × n` decomposition with eigenvectors
    /// ([`EigenWorkspace`]), `None` where faer decomposes: from the size from which this
    /// setting may use several threads, and under `Auto` and `Threads` from
    /// [`LAPACK_VECTORS_FROM`]. The route is taken outside rayon's workers only, and its
    /// results do not depend on the thread count.
    pub(crate) fn lapack_route(self, n: usize) -> Option<usize> {
        self.threads_from(n, LAPACK_VECTORS_FROM)
    }

    /// faer's setting for an `n × n` matrix product: as [`Parallelism::par`], and from
    /// [`PRODUCT_PARALLEL_FROM`] on with the pool's threads under `Auto` and `Threads`.
    pub(crate) fn product_par(self, n: usize) -> faer::Par {
        faer_par(self.threads_from(n, PRODUCT_PARALLEL_FROM))
    }

    /// Whether an `n × n` problem is at or above the size from which this setting may
    /// use several threads.
    pub(crate) fn large(self, n: usize) -> bool {
        self.threads_from(n, PARALLEL_FROM).is_some()
    }
}

/// `Par::rayon(k)` for `Some(k)`, `Par::Seq` for `None`.
fn faer_par(threads: Option<usize>) -> faer::Par {
    threads.map_or(faer::Par::Seq, faer::Par::rayon)
}

/// faer's decomposition settings: its defaults, except that the reduction to tridiagonal
/// form always runs on one thread. That reduction works a column at a time and is bound
/// by memory; its parallel path was slower than the sequential one on 2 cores (at
/// n = 1000: 136–140 ms for the whole decomposition on two threads this way, 157–165 ms
/// with faer's defaults, 166–170 ms on one).
fn evd_params() -> faer::Spec<faer::linalg::evd::SelfAdjointEvdParams, f64> {
    use faer::Auto;
    use faer::linalg::evd::{SelfAdjointEvdParams, tridiag::TridiagParams};
    let mut params = <SelfAdjointEvdParams as Auto<f64>>::auto();
    let mut tridiag = <TridiagParams as Auto<f64>>::auto();
    tridiag.par_threshold = usize::MAX;
    params.tridiag = tridiag;
    faer::Spec::new(params)
}

/// Scratch memory and parallelism for repeated eigendecompositions of one size: the
/// scratch is allocated once, not on every call (at n = 1000 it is tens of megabytes).
///
/// ```
/// use nalgebra::DMatrix;
/// use spectral_design::model::spectrum::{EigenWorkspace, Parallelism, Spectrum};
/// let a = DMatrix::from_fn(40, 40, |i, j| if i == j { 0.0 } else { 1.0 / (1.0 + (i + j) as f64) });
/// let mut ws = EigenWorkspace::new(40, Parallelism::Sequential);
/// let (s, t) = (ws.decompose(&a), Spectrum::of(&a));
/// assert!((&s.values - &t.values).amax() < 1e-12);
/// ```
pub struct EigenWorkspace {
    n: usize,
    par: faer::Par,
    /// The threads of the LAPACK route, where it may decompose
    /// ([`Parallelism::lapack_route`]).
    route: Option<usize>,
    with_vectors: bool,
    mem: faer::dyn_stack::MemBuffer,
    /// LAPACK's scratch, sized on first use ([`EigenWorkspace::lapack`]).
    lapack: Option<LapackScratch>,
}

impl EigenWorkspace {
    /// A workspace for `n × n` decompositions with eigenvectors.
    pub fn new(n: usize, parallelism: Parallelism) -> Self {
        Self::with_vectors(n, parallelism, true)
    }

    fn with_vectors(n: usize, parallelism: Parallelism, with_vectors: bool) -> Self {
        let par = Self::par_for(n, parallelism, with_vectors);
        // Below FAER_FROM nalgebra decomposes and faer's scratch is never used.
        let mem = if n >= FAER_FROM {
            Self::faer_scratch(n, par, with_vectors)
        } else {
            faer::dyn_stack::MemBuffer::new(faer::dyn_stack::StackReq::EMPTY)
        };
        EigenWorkspace {
            n,
            par,
            route: with_vectors.then(|| parallelism.lapack_route(n)).flatten(),
            with_vectors,
            mem,
            lapack: None,
        }
    }

    fn par_for(n: usize, parallelism: Parallelism, with_vectors: bool) -> faer::Par {
        if with_vectors {
            parallelism.par(n)
        } else {
            faer::Par::Seq
        }
    }

    /// Runs `f` on this thread's workspace for `n × n` decompositions (with or without
    /// eigenvectors, [`Parallelism::Auto`]), made anew only when the size or the thread
    /// count changed: the repeated decompositions of a flow or a design start reuse its
    /// scratch. [`Spectrum::of`] and [`eigenvalues`] go through it.
    fn with_thread_workspace<T>(n: usize, with_vectors: bool, f: impl FnOnce(&mut Self) -> T) -> T {
        thread_local! {
            static WORKSPACES: std::cell::RefCell<[Option<EigenWorkspace>; 2]> =
                const { std::cell::RefCell::new([None, None]) };
        }
        WORKSPACES.with(|cell| {
            let mut cache = cell.borrow_mut();
            let slot = &mut cache[usize::from(with_vectors)];
            let par = Self::par_for(n, Parallelism::Auto, with_vectors);
            let route = with_vectors
                .then(|| Parallelism::Auto.lapack_route(n))
                .flatten();
            if !matches!(slot, Some(ws) if ws.n == n && ws.par == par && ws.route == route) {
                *slot = Some(Self::with_vectors(n, Parallelism::Auto, with_vectors));
            }
            f(slot.as_mut().expect("just filled"))
        })
    }

    /// The decomposition, eigenvalues ascending, with this workspace's scratch and
    /// threads: nalgebra below 32 robots, faer from there on, and LAPACK's divide and
    /// conquer from the system OpenBLAS where eigenvectors are wanted on several threads
    /// outside a rayon task (its blocked tridiagonalization is faster than faer's there);
    /// on `a / 2^k` for a matrix far from unit scale (the QR iterations underflow
    /// otherwise). Without eigenvectors `vectors` is empty. Panics on a matrix of another
    /// size.
    pub fn decompose(&mut self, a: &DMatrix<f64>) -> Spectrum {
        let mut s = Spectrum::empty();
        self.decompose_into(a, &mut s);
        s
    }

    /// [`EigenWorkspace::decompose`] into `out`, whose buffers are reused when they have
    /// the size already: repeated decompositions then allocate nothing (at n = 1000 a
    /// fresh eigenvector matrix costs milliseconds of page faults).
    ///
    /// ```
    /// use nalgebra::DMatrix;
    /// use spectral_design::model::spectrum::{EigenWorkspace, Parallelism, Spectrum};
    /// let a = DMatrix::from_fn(40, 40, |i, j| (-(i as f64 - j as f64).abs()).exp() - f64::from(i == j));
    /// let mut ws = EigenWorkspace::new(40, Parallelism::Sequential);
    /// let mut s = ws.decompose(&a);
    /// ws.decompose_into(&(&a * 2.0), &mut s);
    /// assert!((&s.values - Spectrum::of(&a).values * 2.0).amax() < 1e-12);
    /// ```
    pub fn decompose_into(&mut self, a: &DMatrix<f64>, out: &mut Spectrum) {
        assert_eq!(a.nrows(), self.n, "workspace of another size");
        if let Some(p) = rescaling(a) {
            self.decompose_into(&(a / p), out);
            out.values *= p;
            return;
        }
        if self.n >= FAER_FROM
            && let Some(threads) = lapack_threads(self.route)
            && self.lapack(a, threads, out)
        {
            return;
        }
        if self.n >= FAER_FROM {
            return self.faer(a, out);
        }
        // nalgebra's implicit QR returns NaN and −∞ for some finite matrices whose graph
        // is a few disjoint edges: 12 robots of which three pairs are within a range of
        // 0.105 gave [NaN, −∞, −0.600, …, 0.600, NaN], where the spectrum is ±(the three
        // weights) and six zeros (tests/properties.rs found it). faer decomposes those.
        let finite_input = a.iter().all(|v| v.is_finite());
        if self.with_vectors {
            let eig = a.clone().symmetric_eigen();
            if !finite_input || eig.eigenvalues.iter().all(|v| v.is_finite()) {
                *out = Spectrum::sorted(eig.eigenvalues, eig.eigenvectors);
                return;
            }
            return self.faer_instead(a, out);
        }
        let mut v: Vec<f64> = a.clone().symmetric_eigenvalues().iter().copied().collect();
        if finite_input && !v.iter().all(|v| v.is_finite()) {
            return self.faer_instead(a, out);
        }
        v.sort_by(f64::total_cmp);
        *out = Spectrum {
            values: DVector::from_vec(v),
            vectors: DMatrix::zeros(0, 0),
        };
    }

    /// [`EigenWorkspace::faer`] below [`FAER_FROM`], where the workspace holds no scratch
    /// for it: sized here, on this rare path only.
    fn faer_instead(&mut self, a: &DMatrix<f64>, out: &mut Spectrum) {
        self.mem = Self::faer_scratch(self.n, self.par, self.with_vectors);
        self.faer(a, out);
    }

    /// The scratch faer's `n × n` decomposition needs on `par`.
    fn faer_scratch(n: usize, par: faer::Par, with_vectors: bool) -> faer::dyn_stack::MemBuffer {
        use faer::linalg::evd::{ComputeEigenvectors, self_adjoint_evd_scratch};
        let compute = if with_vectors {
            ComputeEigenvectors::Yes
        } else {
            ComputeEigenvectors::No
        };
        let need = self_adjoint_evd_scratch::<f64>(n, compute, par, evd_params());
        faer::dyn_stack::MemBuffer::new(need)
    }

    /// LAPACK's divide and conquer on a copy of `a` (eigenvalues ascending) into `out`,
    /// its last two steps on up to `threads` of rayon's threads ([`lapack_threads`]); if
    /// LAPACK reports a failure (`false`), faer decomposes instead. The steps are
    /// `dsyevd`'s (`dsytrd`, `dstedc`, then `Q` applied to the tridiagonal eigenvectors):
    /// `dstedc`'s top level runs its two halves and its last merge as tasks
    /// ([`tridiagonal`], the same bits), and where `dsyevd` applies `Q` through `dormtr`
    /// in blocks of 32 reflectors on OpenBLAS's threads, here it is applied in blocks of
    /// [`BACK_BLOCK`] reflectors to blocks of [`COLUMN_BLOCK`] eigenvectors, each block a
    /// task.
    fn lapack(&mut self, a: &DMatrix<f64>, threads: usize, out: &mut Spectrum) -> bool {
        let n = self.n;
        if n < 2 {
            return false;
        }
        let scratch = match &mut self.lapack {
            Some(s) => s,
            empty => match LapackScratch::new(n) {
                Some(s) => empty.insert(s),
                None => return false,
            },
        };
        single_openblas_thread();
        scratch.decompose(a, out, threads).is_some()
    }

    /// faer reads nalgebra's column-major buffer in place (only the lower triangle) and
    /// writes the eigenvectors straight into a nalgebra matrix; its eigenvalues come
    /// sorted ascending. Without eigenvectors it is about twice as fast.
    fn faer(&mut self, a: &DMatrix<f64>, out: &mut Spectrum) {
        use faer::dyn_stack::MemStack;
        use faer::linalg::evd::self_adjoint_evd;
        use faer::{MatMut, MatRef, diag::DiagMut};
        let n = a.nrows();
        let m = if self.with_vectors { n } else { 0 };
        out.resize(n, m);
        let converged = self_adjoint_evd(
            MatRef::from_column_major_slice(a.as_slice(), n, n),
            DiagMut::from_slice_mut(out.values.as_mut_slice()),
            self.with_vectors
                .then(|| MatMut::from_column_major_slice_mut(out.vectors.as_mut_slice(), n, n)),
            self.par,
            MemStack::new(&mut self.mem),
            evd_params(),
        );
        if converged.is_err() {
            // Never seen on these matrices; nalgebra's QR is the fallback, not a panic.
            let eig = a.clone().symmetric_eigen();
            *out = Spectrum::sorted(eig.eigenvalues, eig.eigenvectors);
        }
    }
}

/// Columns per task where rayon's threads share a product of `n × n` matrices: the
/// eigenvectors' back-transformation ([`LapackScratch::decompose`]) and `V diag(h) Vᵀ`
/// ([`weighted_outer_into`]). Fixed, so that the work is split the same way on any
/// number of threads and the results do not depend on it.
const COLUMN_BLOCK: usize = 64;

/// Runs `f` on every item, as rayon tasks on up to `threads` threads: one task per item
/// when the pool has no more threads than that (an idle thread takes the next item, so
/// a thread that another process keeps waiting holds back only the item it started),
/// else `threads` tasks of consecutive items.
fn for_each_task<T: Send>(items: &mut [T], threads: usize, f: impl Fn(&mut T) + Sync) {
    use rayon::prelude::*;
    if threads >= rayon::current_num_threads() {
        items.par_iter_mut().for_each(&f);
    } else {
        let per_task = items.len().div_ceil(threads.max(1)).max(1);
        items
            .par_chunks_mut(per_task)
            .for_each(|chunk| chunk.iter_mut().for_each(&f));
    }
}

/// Reflectors per block when `Q` is applied to the tridiagonal eigenvectors. Timed alone
/// at n = 1000 on two threads, 64 and 96 took 40–42 ms where `dormtr`'s 32 took 62 ms,
/// and 192 or more lost again to the larger triangular factors; inside the whole
/// decomposition the gain is smaller, 4–6% (docs/performance.md, "And three smaller
/// ones").
const BACK_BLOCK: usize = 64;

/// LAPACK's `info` after a call: `Some(())` on success, `None` on a numerical failure
/// (`info > 0`; faer decomposes instead). A rejected argument (`info < 0`) is a bug in
/// this file, not a property of the matrix, and must not hide behind the fallback.
fn lapack_ok(routine: &str, info: i32) -> Option<()> {
    assert!(
        info >= 0,
        "LAPACK's {routine} rejected its argument {}",
        -info
    );
    (info == 0).then_some(())
}

/// The arrays of [`EigenWorkspace::lapack`]'s three steps, sized once by LAPACK's own
/// workspace queries.
struct LapackScratch {
    n: usize,
    /// The copy of `A` that `dsytrd` overwrites with `T` and the reflectors.
    reduced: DMatrix<f64>,
    /// `T`'s diagonal (the eigenvalues after `dstedc`) and off-diagonal.
    diagonal: Vec<f64>,
    off_diagonal: Vec<f64>,
    tau: Vec<f64>,
    reduction_work: Vec<f64>,
    tridiagonal_work: Vec<f64>,
    tridiagonal_iwork: Vec<i32>,
    /// Every block's triangular factor (`BACK_BLOCK²` each), and `dlarfb`'s work for
    /// every block of eigenvectors (`COLUMN_BLOCK × BACK_BLOCK` each).
    factors: Vec<f64>,
    block_work: Vec<f64>,
    /// `dstedc`'s top level on rayon's threads ([`tridiagonal`]).
    top: tridiagonal::TopLevel,
}

impl LapackScratch {
    /// `None` for sizes beyond LAPACK's 32-bit indices or a failed query.
    fn new(n: usize) -> Option<Self> {
        let ni = i32::try_from(n).ok()?;
        i32::try_from(n.checked_mul(n)?).ok()?;
        let mut s = LapackScratch {
            n,
            reduced: DMatrix::zeros(n, n),
            diagonal: vec![0.0; n],
            off_diagonal: vec![0.0; n - 1],
            tau: vec![0.0; n - 1],
            reduction_work: Vec::new(),
            tridiagonal_work: Vec::new(),
            tridiagonal_iwork: Vec::new(),
            factors: vec![0.0; (n - 1).div_ceil(BACK_BLOCK) * BACK_BLOCK * BACK_BLOCK],
            block_work: vec![0.0; n.div_ceil(COLUMN_BLOCK) * COLUMN_BLOCK * BACK_BLOCK],
            top: tridiagonal::TopLevel::default(),
        };
        let (mut work, mut iwork, mut info) = ([0.0f64], [0i32], 0);
        let mut z = [0.0f64];
        // SAFETY: workspace queries (length −1): LAPACK only writes the sizes it wants into
        // the first entries of the work arrays and reads no matrix.
        unsafe {
            lapack::dsytrd(
                b'L',
                ni,
                s.reduced.as_mut_slice(),
                ni,
                &mut s.diagonal,
                &mut s.off_diagonal,
                &mut s.tau,
                &mut work,
                -1,
                &mut info,
            );
            lapack_ok("dsytrd", info)?;
            s.reduction_work = vec![0.0; work[0] as usize];
            lapack::dstedc(
                b'I',
                ni,
                &mut s.diagonal,
                &mut s.off_diagonal,
                &mut z,
                ni,
                &mut work,
                -1,
                &mut iwork,
                -1,
                &mut info,
            );
        }
        lapack_ok("dstedc", info)?;
        s.tridiagonal_work = vec![0.0; work[0] as usize];
        s.tridiagonal_iwork = vec![0; iwork[0].max(1) as usize];
        Some(s)
    }

    /// `A = Q T Qᵀ` (`dsytrd`), `T = Z Λ Zᵀ` (`dstedc`, its top level on the threads
    /// when there are two or more: [`tridiagonal`]), then `V = Q Z`, with `Q` applied
    /// from its last block of reflectors to its first (`Q = H_1 ⋯ H_{n−1}`), each block
    /// as `I − W F Wᵀ` (`dlarft`, `dlarfb`) on the rows it touches. OpenBLAS runs on one
    /// thread; the factors `F`, and then the blocks of [`COLUMN_BLOCK`] columns of `Z`,
    /// are tasks on up to `threads` of rayon's threads.
    fn decompose(&mut self, a: &DMatrix<f64>, out: &mut Spectrum, threads: usize) -> Option<()> {
        let n = self.n;
        // In range: checked by `new`.
        let ni = n as i32;
        let len = |v: &[f64]| v.len() as i32;
        let mut info = 0;
        self.reduced.copy_from(a);
        out.resize(n, n);
        // `dstedc` starts the vectors from the identity itself (COMPZ = 'I').
        let z = &mut out.vectors;
        let (lr, lt, lti) = (
            len(&self.reduction_work),
            len(&self.tridiagonal_work),
            self.tridiagonal_iwork.len() as i32,
        );
        // SAFETY: every matrix is n × n column-major with leading dimension n, the vectors
        // have the lengths LAPACK documents (n, n − 1), and the work arrays the lengths
        // passed, which its own queries gave.
        unsafe {
            lapack::dsytrd(
                b'L',
                ni,
                self.reduced.as_mut_slice(),
                ni,
                &mut self.diagonal,
                &mut self.off_diagonal,
                &mut self.tau,
                &mut self.reduction_work,
                lr,
                &mut info,
            );
            lapack_ok("dsytrd", info)?;
        }
        // With two threads or more, dstedc's own steps with its top level on them: the
        // same bits ([`tridiagonal`]).
        let top = if threads >= 2 {
            self.top.solve(
                &mut self.diagonal,
                &mut self.off_diagonal,
                z.as_mut_slice(),
                &mut self.tridiagonal_work,
                threads,
            )
        } else {
            tridiagonal::Outcome::Declined
        };
        match top {
            tridiagonal::Outcome::Solved => {}
            tridiagonal::Outcome::Failed => return None,
            tridiagonal::Outcome::Declined => {
                // SAFETY: as above; z is n × n.
                unsafe {
                    lapack::dstedc(
                        b'I',
                        ni,
                        &mut self.diagonal,
                        &mut self.off_diagonal,
                        z.as_mut_slice(),
                        ni,
                        &mut self.tridiagonal_work,
                        lt,
                        &mut self.tridiagonal_iwork,
                        lti,
                        &mut info,
                    );
                }
                lapack_ok("dstedc", info)?;
            }
        }
        // Reflector i (0-based) lives in column i of `reduced` below row i + 1 (its unit
        // entry, at row i + 1, is implied) and touches rows i + 1.. of the vectors. The
        // columns of Z are independent of one another, so each block of them takes every
        // block of reflectors in turn, and the split is the same on any number of threads.
        let reflectors = n - 1;
        let nb = BACK_BLOCK as i32;
        let reduced = self.reduced.as_slice();
        // The block of reflectors from `first`: its `rows × count` part of `reduced`
        // (leading dimension n), from its first unit entry on.
        let block = |first: usize| {
            let count = BACK_BLOCK.min(reflectors - first) as i32;
            let rows = (n - 1 - first) as i32;
            (&reduced[(first + 1) + first * n..], rows, count)
        };
        let firsts = || (0..reflectors).step_by(BACK_BLOCK);
        let mut factors: Vec<(usize, &mut [f64])> = firsts()
            .zip(self.factors.chunks_mut(BACK_BLOCK * BACK_BLOCK))
            .collect();
        for_each_task(&mut factors, threads, |(first, factor)| {
            let (w, rows, count) = block(*first);
            // SAFETY: `w` is the block's `rows × count` reflectors; `factor` is nb × nb.
            unsafe {
                lapack::dlarft(
                    b'F',
                    b'C',
                    rows,
                    count,
                    w,
                    ni,
                    &self.tau[*first..],
                    factor,
                    nb,
                );
            }
        });
        let mut columns: Vec<(&mut [f64], &mut [f64])> = z
            .as_mut_slice()
            .chunks_mut(COLUMN_BLOCK * n)
            .zip(self.block_work.chunks_mut(COLUMN_BLOCK * BACK_BLOCK))
            .collect();
        let factors = &self.factors;
        for_each_task(&mut columns, threads, |(z, work)| {
            let width = (z.len() / n) as i32;
            let blocks = firsts().zip(factors.chunks(BACK_BLOCK * BACK_BLOCK));
            for (first, factor) in blocks.rev() {
                let (w, rows, count) = block(first);
                // SAFETY: `w` and `factor` as above; rows first + 1.. of this block of Z
                // are `rows` × `width` with leading dimension n, and `work` holds
                // `width` × nb.
                unsafe {
                    lapack::dlarfb(
                        b'L',
                        b'N',
                        b'F',
                        b'C',
                        rows,
                        width,
                        count,
                        w,
                        ni,
                        factor,
                        nb,
                        &mut z[first + 1..],
                        ni,
                        work,
                        width,
                    );
                }
            }
        });
        out.values.as_mut_slice().copy_from_slice(&self.diagonal);
        self.diagonal.iter().all(|l| l.is_finite()).then_some(())
    }
}

unsafe extern "C" {
    /// OpenBLAS's own call (the system OpenBLAS, linked by build.rs); the
    /// thread count is process-wide, and it only stores the number for later calls.
    safe fn openblas_set_num_threads(threads: std::ffi::c_int);
}

/// Puts OpenBLAS on one thread for the calls that follow (the setting is process-wide).
/// Every caller makes it before its calls: the large decompositions here share their work
/// out as rayon tasks instead ([`lapack_threads`]), and Clarabel's small PSD cones are
/// too small for threads (unless `OPENBLAS_NUM_THREADS` says otherwise there).
pub(crate) fn single_openblas_thread() {
    openblas_set_num_threads(1);
}

/// The threads for work that may use `threads` (a [`Parallelism`]'s share of the pool, or
/// `None` below its size), or `None` when faer should run it: LAPACK from the system OpenBLAS (linked already for Clarabel's PSD cone) takes an
/// eigendecomposition with eigenvectors, and the product `V diag(h) Vᵀ` after it, when
/// they may use more than one thread and the call is not made from inside a rayon task
/// (there it is one of several running side by side, the designer's parallel starts,
/// which fill the threads already).
///
/// Why LAPACK: its blocked reduction to tridiagonal form is what faer lacks (at n = 1000,
/// one thread each, 54 ms against faer's 72; docs/performance.md). Why OpenBLAS on one
/// thread, with the threads given to rayon's tasks instead: OpenBLAS's threads wait for
/// one another by spinning on `sched_yield`, and `dsytrd` makes a parallel region of
/// every column. On a machine where other processes keep the cores busy each region then
/// waits for a time slice: the reduction at n = 1000 took a median of 5.6 s on two
/// OpenBLAS threads against 0.32 s on one, with two other busy processes on the two
/// cores. The work that does gain from the threads is split into fixed blocks of
/// columns ([`COLUMN_BLOCK`]), each a rayon task of single-threaded BLAS, so the results
/// do not depend on the thread count.
fn lapack_threads(threads: Option<usize>) -> Option<usize> {
    threads.filter(|_| rayon::current_thread_index().is_none() && !faer_only())
}

/// `SPECTRAL_DESIGN_LINALG=faer` keeps every decomposition and product on faer, to compare
/// the two routes (docs/performance.md); read once.
fn faer_only() -> bool {
    static FAER_ONLY: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *FAER_ONLY.get_or_init(|| {
        std::env::var("SPECTRAL_DESIGN_LINALG").is_ok_and(|v| v.eq_ignore_ascii_case("faer"))
    })
}

/// The largest of some errors, NaN when any is NaN: a failed evaluation must never read
/// as a perfect one (`f64::max` drops NaNs).
pub(crate) fn worst(errors: impl IntoIterator<Item = f64>) -> f64 {
    errors.into_iter().fold(0.0, |m: f64, e| {
        if m.is_nan() || e.is_nan() {
            f64::NAN
        } else {
            m.max(e)
        }
    })
}

/// The eigenvalues of a symmetric matrix, ascending.
///
/// ```
/// # use nalgebra::DMatrix;
/// let a = DMatrix::from_row_slice(2, 2, &[0.0, 2.0, 2.0, 0.0]);
/// assert_eq!(spectral_design::model::spectrum::eigenvalues(&a), vec![-2.0, 2.0]);
/// ```
pub fn eigenvalues(a: &DMatrix<f64>) -> Vec<f64> {
    EigenWorkspace::with_thread_workspace(a.nrows(), false, |ws| ws.decompose(a))
        .values
        .as_slice()
        .to_vec()
}

/// The moments `m_1..m_s` of a spectrum, `m_k = (1/n) Σ λ_i^k`.
///
/// ```
/// let m = spectral_design::model::spectrum::moments(&[-1.0, 1.0], 3);
/// assert_eq!(m, vec![0.0, 1.0, 0.0]);
/// ```
pub fn moments(eigenvalues: &[f64], s: usize) -> Vec<f64> {
    let n = eigenvalues.len() as f64;
    let mut m = vec![0.0; s];
    for &l in eigenvalues {
        let mut p = 1.0;
        for mk in m.iter_mut() {
            p *= l;
            *mk += p;
        }
    }
    m.iter_mut().for_each(|v| *v /= n);
    m
}

/// [`moments`] `m_1..m_s` up to the first that is beyond the double range: for a spectrum
/// of radius `ρ > 1` the power sums overflow once `k > 308/log₁₀ρ` (from `m_181` for
/// the Laplacian of 300 robots at the paper's density; docs/realizability.md, "Moments
/// beyond the double range"). What reports list.
///
/// ```
/// use spectral_design::model::spectrum::finite_moments;
/// // m_1 = (1e200 + 2)/2; m_2 would need (1e200)² = 1e400.
/// assert_eq!(finite_moments(&[1e200, 2.0], 3), vec![5e199]);
/// ```
pub fn finite_moments(eigenvalues: &[f64], s: usize) -> Vec<f64> {
    let mut m = moments(eigenvalues, s);
    m.truncate(finite_prefix(&m));
    m
}

/// How many of `m_1, m_2, …` come before the first that is beyond the double range: the
/// moments that reports list and costs may match ([`finite_moments`],
/// [`crate::design::TargetSpectrum::finite_moments`]).
///
/// ```
/// use spectral_design::model::spectrum::finite_prefix;
/// assert_eq!(finite_prefix(&[1.0, 2.0, f64::INFINITY, 3.0]), 2);
/// assert_eq!(finite_prefix(&[1.0, 2.0]), 2);
/// ```
pub fn finite_prefix(moments: &[f64]) -> usize {
    moments
        .iter()
        .position(|m| !m.is_finite())
        .unwrap_or(moments.len())
}

/// The moments `m_1..m_s` straight from the matrix, `tr(A^k)/n`, by repeated
/// multiplication. An independent route to the same numbers as [`moments`] of the
/// eigenvalues, used to cross-check them.
///
/// Only the powers up to `A^⌈s/2⌉` are formed: `tr(A^k) = Σ_ij (A^⌊k/2⌋)_ij (A^⌈k/2⌉)_ji`
/// costs `O(n²)` where one more product costs `O(n³)`, so `s = 4` takes one product, not
/// three. The identity holds for any square matrix.
///
/// ```
/// # use nalgebra::DMatrix;
/// let a = DMatrix::from_row_slice(2, 2, &[0.0, 0.5, 0.5, 0.0]);
/// let m = spectral_design::model::spectrum::moments_of_matrix(&a, 2);
/// assert!((m[1] - 0.25).abs() < 1e-15);
/// ```
pub fn moments_of_matrix(a: &DMatrix<f64>, s: usize) -> Vec<f64> {
    let n = a.nrows() as f64;
    // powers[j] = A^(j+1), j + 1 ≤ ⌈s/2⌉; every spectral matrix is symmetric.
    let symmetric = a.is_square() && *a == a.transpose();
    let powers = matrix_powers(a, s.div_ceil(2), symmetric);
    (1..=s)
        .map(|k| {
            let (low, high) = (k / 2, k - k / 2);
            let trace = if low == 0 {
                a.trace()
            } else if symmetric {
                // tr(PQ) = ⟨P, Q⟩ for symmetric P, Q: contiguous, where the general sum
                // reads Q by rows.
                powers[low - 1].dot(&powers[high - 1])
            } else {
                trace_of_product(&powers[low - 1], &powers[high - 1])
            };
            trace / n
        })
        .collect()
}

/// `A, A², …, A^top` by repeated products (none for `top = 0`). The powers of a symmetric
/// matrix are symmetric, and then each product computes one triangle of them
/// ([`symmetric_product`]), half the work.
pub(crate) fn matrix_powers(a: &DMatrix<f64>, top: usize, symmetric: bool) -> Vec<DMatrix<f64>> {
    let mut powers: Vec<DMatrix<f64>> = Vec::with_capacity(top);
    if top > 0 {
        powers.push(a.clone());
    }
    while powers.len() < top {
        let last = powers.last().expect("A");
        let next = if symmetric {
            symmetric_product(last, a)
        } else {
            product(last, a)
        };
        powers.push(next);
    }
    powers
}

/// `tr(PQ) = Σ_ij P_ij Q_ji` for square matrices of one size, without the product.
fn trace_of_product(p: &DMatrix<f64>, q: &DMatrix<f64>) -> f64 {
    let n = p.nrows();
    let (ps, qs) = (p.as_slice(), q.as_slice());
    // Column j of P (contiguous) against row j of Q (stride n).
    (0..n)
        .map(|j| {
            ps[j * n..(j + 1) * n]
                .iter()
                .enumerate()
                .map(|(i, pij)| pij * qs[i * n + j])
                .sum::<f64>()
        })
        .sum()
}

/// Elementary symmetric polynomials `e_0..e_n` from the power sums `p_k = n·m_k`,
/// by Newton's identities `k e_k = Σ_{i=1..k} (−1)^{i−1} e_{k−i} p_i`.
///
/// ```
/// // eigenvalues {1, 2}: e_1 = 3, e_2 = 2; moments m_1 = 1.5, m_2 = 2.5.
/// let e = spectral_design::model::spectrum::elementary_from_moments(&[1.5, 2.5]);
/// assert!((e[1] - 3.0).abs() < 1e-14 && (e[2] - 2.0).abs() < 1e-14);
/// ```
pub fn elementary_from_moments(m: &[f64]) -> Vec<f64> {
    let n = m.len();
    let p: Vec<f64> = m.iter().map(|v| v * n as f64).collect();
    let mut e = vec![0.0; n + 1];
    e[0] = 1.0;
    for k in 1..=n {
        let mut acc = 0.0;
        for i in 1..=k {
            let sign = if i % 2 == 1 { 1.0 } else { -1.0 };
            acc += sign * e[k - i] * p[i - 1];
        }
        e[k] = acc / k as f64;
    }
    e
}

/// The spectrum whose first `n` moments are `m` (`n = m.len()`), ascending.
///
/// Newton's identities give the characteristic polynomial; its roots are the eigenvalues
/// of the companion matrix (a Hessenberg QR, better conditioned than root polishing from
/// scratch). A double eigenvalue comes back as a pair `a ± bi` with `b ≈ √ε`, so a root
/// set is accepted as real when replacing every root by its real part reproduces the
/// moments to a relative `1e-9`: the backward error, not the size of `b`, decides.
///
/// ```
/// use spectral_design::model::spectrum::{moments, moments_to_eigenvalues};
/// let l = [-0.5, -0.5, 0.2, 0.8];
/// let back = moments_to_eigenvalues(&moments(&l, 4)).unwrap();
/// for (a, b) in back.iter().zip(&l) { assert!((a - b).abs() < 1e-6); }
/// // m_2 < m_1² is impossible for a real spectrum.
/// assert!(moments_to_eigenvalues(&[1.0, 0.5]).is_err());
/// ```
pub fn moments_to_eigenvalues(m: &[f64]) -> Result<Vec<f64>, SpectrumError> {
    let n = m.len();
    if n == 0 {
        return Err(SpectrumError::Empty);
    }
    if let Some(k) = m.iter().position(|v| !v.is_finite()) {
        return Err(SpectrumError::NonFinite { index: k + 1 });
    }
    let roots = characteristic_roots(m)?;
    let max_imag = roots.iter().map(|z| z.1.abs()).fold(0.0, f64::max);
    let mut values: Vec<f64> = roots.iter().map(|z| z.0).collect();
    values.sort_by(f64::total_cmp);
    let mut residual = moment_residual(&values, m);
    if residual > 1e-9 {
        // A cluster of k nearly equal eigenvalues splits into a ring of radius ~ε^(1/k);
        // its real parts miss the moments by more than rounding. Polishing on the
        // power-sum equations themselves recovers the real cluster when there is one.
        let scale: Vec<f64> = (1..=n as i32)
            .map(|k| 1.0 + roots.iter().map(|z| z.0.hypot(z.1).powi(k)).sum::<f64>() / n as f64)
            .collect();
        // The starts end at the first fit this test accepts.
        let (polished, _) =
            fit_real_spectrum(m, &scale, &roots, |l, _| moment_residual(l, m) <= 1e-9);
        let polished_residual = moment_residual(&polished, m);
        if polished_residual < residual {
            values = polished;
            residual = polished_residual;
        }
    }
    if residual > 1e-9 {
        return Err(SpectrumError::NoRealSpectrum { max_imag, residual });
    }
    Ok(values)
}

/// nalgebra's SVD with an iteration limit (10 000; its plain `svd()` has none), `None`
/// when it does not converge. The threshold is the `5ε` that `svd()` uses, so the limit
/// changes nothing else.
pub(crate) fn bounded_svd(m: DMatrix<f64>) -> Option<nalgebra::linalg::SVD<f64, Dyn, Dyn>> {
    m.try_svd(true, true, 5.0 * f64::EPSILON, 10_000)
}

/// Roots `(re, im)` of the characteristic polynomial with power sums `n·m`, as the
/// eigenvalues of its companion matrix.
///
/// faer's QR has an iteration limit and exceptional shifts; nalgebra's
/// `complex_eigenvalues` has no limit and was seen to spin forever on the companion
/// matrix of `t⁷(t² − 1.44)` (moments of `{−1.2, 0, …, 0, 1.2}`, n = 9). nalgebra's Schur
/// with a limit is the fallback; if neither converges the moments are reported as such.
fn characteristic_roots(m: &[f64]) -> Result<Vec<(f64, f64)>, SpectrumError> {
    let n = m.len();
    let e = elementary_from_moments(m);
    // Monic polynomial t^n + Σ_{k=1..n} (−1)^k e_k t^{n−k}; companion matrix with the
    // negated coefficients in its first row.
    let entry = |i: usize, j: usize| match (i, j) {
        (0, j) => {
            let k = j + 1;
            if k % 2 == 1 { e[k] } else { -e[k] }
        }
        (i, j) if j + 1 == i => 1.0,
        _ => 0.0,
    };
    if let Ok(roots) = faer::Mat::<f64>::from_fn(n, n, entry).eigenvalues()
        && roots.iter().all(|z| z.re.is_finite() && z.im.is_finite())
    {
        return Ok(roots.iter().map(|z| (z.re, z.im)).collect());
    }
    let companion = DMatrix::from_fn(n, n, entry);
    nalgebra::linalg::Schur::try_new(companion, f64::EPSILON, 1000 * n.max(1))
        .map(|schur| {
            schur
                .complex_eigenvalues()
                .iter()
                .map(|z| (z.re, z.im))
                .collect()
        })
        .ok_or(SpectrumError::RootsDidNotConverge { n })
}

/// Largest relative mismatch between the moments of `values` and `m`, each moment scaled
/// by `1 + (1/n)Σ|λ_i|^k` so that large high-order moments are compared relatively.
pub(crate) fn moment_residual(values: &[f64], m: &[f64]) -> f64 {
    let got = moments(values, m.len());
    let abs: Vec<f64> = values.iter().map(|v| v.abs()).collect();
    let scale = moments(&abs, m.len());
    got.iter()
        .zip(m)
        .zip(&scale)
        .map(|((g, t), s)| (g - t).abs() / (1.0 + s))
        .fold(0.0, f64::max)
}

/// The real spectrum of `n = m.len()` values whose moments come closest to `m` in the
/// weighted least-squares sense `Σ_k ((m_k(λ) − m_k)/w_k)²`.
///
/// Used when the moments are known only to a rounding tolerance `w_k`: rounding can push
/// exact power sums off the real-rooted set, yet a real spectrum within the tolerance may
/// still exist. Levenberg–Marquardt from the real parts of the characteristic roots.
/// Returns the spectrum (ascending) and the largest `|m_k(λ) − m_k| / w_k`.
///
/// ```
/// use spectral_design::model::spectrum::nearest_real_spectrum;
/// let (l, worst) = nearest_real_spectrum(&[0.0, 1.0], &[1e-3, 1e-3]);
/// assert!(worst < 1e-6);
/// assert!((l[0] + 1.0).abs() < 1e-6 && (l[1] - 1.0).abs() < 1e-6);
/// ```
pub fn nearest_real_spectrum(m: &[f64], w: &[f64]) -> (Vec<f64>, f64) {
    let n = m.len();
    // Without the roots, start from values spread like a spectrum with this m_2.
    let roots = characteristic_roots(m).unwrap_or_else(|_| {
        let r = (n as f64 * m.get(1).copied().unwrap_or(1.0).max(0.0)).sqrt();
        (0..n)
            .map(|i| {
                (
                    r * (std::f64::consts::PI * (i as f64 + 0.5) / n as f64).cos(),
                    0.0,
                )
            })
            .collect()
    });
    fit_real_spectrum(m, w, &roots, |_, worst| worst < 1e-12)
}

/// [`nearest_real_spectrum`] from the characteristic `roots` (the caller's, so that they
/// are not computed twice), ending at the first start whose fit `(values, worst)` is
/// `done`.
fn fit_real_spectrum(
    m: &[f64],
    w: &[f64],
    roots: &[(f64, f64)],
    done: impl Fn(&[f64], f64) -> bool,
) -> (Vec<f64>, f64) {
    let n = m.len();
    // A conjugate pair a ± bi starts as two real values a ± t·b: equal starting values
    // would move together forever, the Jacobian having two identical columns. The valley
    // is flat for clustered spectra, so a few spreads are tried and the best kept.
    let mut best: Option<(Vec<f64>, f64)> = None;
    for spread in [1.0, 0.5, 0.1, 2.0, 0.0] {
        let start: Vec<f64> = roots.iter().map(|z| z.0 + spread * z.1).collect();
        // The power sums of values in [0, 10] weigh the largest ones ever more with k, a
        // Vandermonde matrix far worse conditioned than on [−1, 1]; a cluster near the top
        // then settles as merged pairs short of the tolerance (a 12-robot Laplacian with
        // six eigenvalues in [9.5, 10.03] did). The same equations centred and scaled to
        // the start's range are solved first, and their solution is the start of the fit
        // the caller's weights define, which alone decides the result.
        let (lo, hi) = start
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &v| {
                (lo.min(v), hi.max(v))
            });
        let centre = (lo + hi) / 2.0;
        let half = ((hi - lo) / 2.0).max(1e-3 * (1.0 + centre.abs()));
        let q = shifted_moments(m, centre, half);
        let (scaled, _) = levenberg_marquardt(&q, &vec![1.0; n], start, (centre, half));
        let (l, worst) = levenberg_marquardt(m, w, scaled, (0.0, 1.0));
        let finished = done(&l, worst);
        // A NaN (overflowing powers) is the worst result, never kept over a number.
        if best.as_ref().is_none_or(|b| b.1.is_nan() || worst < b.1) {
            best = Some((l, worst));
        }
        if finished {
            break;
        }
    }
    best.expect("at least one start")
}

/// The moments of `(λ − a)/b` from those of `λ` (with `m_0 = 1`) by the binomial
/// theorem. Their rounding error grows like `ε((|a| + b)/b)^k`: they seed a fit, never
/// decide one.
fn shifted_moments(m: &[f64], a: f64, b: f64) -> Vec<f64> {
    (1..=m.len())
        .map(|k| {
            let mut binomial = 1.0;
            let mut sum = 0.0;
            for j in 0..=k {
                let mj = if j == 0 { 1.0 } else { m[j - 1] };
                sum += binomial * (-a).powi((k - j) as i32) * mj;
                binomial *= (k - j) as f64 / (j + 1) as f64;
            }
            sum / b.powi(k as i32)
        })
        .collect()
}

/// Levenberg–Marquardt ends when `STALL.0` iterations have lowered the residual's norm by
/// less than 1% (`STALL.1`): at the rounding floor of clustered spectra every step still
/// gains a little, and 60 full moments took all 2 000 iterations from each start to move
/// the last digit. 50 iterations and 10% ended fits that would have met the moments of
/// formations of 40 and 70 robots, which were then reported as not real.
const STALL: (usize, f64) = (100, 0.99);

/// Levenberg–Marquardt on the power-sum equations `(m_k((λ − a)/b) − m_k)/w_k = 0` in
/// the values `λ`, where `(a, b)` is the `basis`, until every residual is below `1e-13`,
/// no step lowers the residual, or the residual stalls ([`STALL`]).
fn levenberg_marquardt(
    m: &[f64],
    w: &[f64],
    mut l: Vec<f64>,
    (a, b): (f64, f64),
) -> (Vec<f64>, f64) {
    let n = m.len();
    l.sort_by(f64::total_cmp);
    for i in 1..n {
        if l[i] - l[i - 1] < 1e-6 {
            l[i] = l[i - 1] + 1e-6;
        }
    }
    let residuals = |l: &[f64]| -> DVector<f64> {
        let y: Vec<f64> = l.iter().map(|v| (v - a) / b).collect();
        let got = moments(&y, n);
        DVector::from_iterator(n, (0..n).map(|k| (got[k] - m[k]) / w[k]))
    };
    let mut r = residuals(&l);
    // Values whose powers overflow (roots of 10⁶ for 100 moments) give NaN residuals, which
    // no trial step can be compared with.
    if r.iter().any(|v| v.is_nan()) {
        l.sort_by(f64::total_cmp);
        return (l, f64::NAN);
    }
    let mut mu = 1e-6;
    let mut checkpoint = r.norm();
    for iteration in 1..=2000 {
        let mut jac = DMatrix::zeros(n, n);
        for (i, &li) in l.iter().enumerate() {
            let y = (li - a) / b;
            let mut p = 1.0 / b;
            for k in 0..n {
                jac[(k, i)] = (k + 1) as f64 * p / n as f64 / w[k];
                p *= y;
            }
        }
        // Normal equations would square the Jacobian's condition number (a Vandermonde
        // matrix, hopeless for clustered eigenvalues); an SVD of the column-scaled
        // Jacobian keeps it.
        let col: Vec<f64> = (0..n).map(|i| jac.column(i).norm().max(1e-300)).collect();
        for (i, c) in col.iter().enumerate() {
            jac.column_mut(i).scale_mut(1.0 / c);
        }
        // nalgebra's plain `svd` iterates without limit; a Jacobian it cannot decompose
        // ends the polish with the best point so far.
        let Some(svd) = bounded_svd(jac) else {
            break;
        };
        let (u, vt) = (svd.u.as_ref().unwrap(), svd.v_t.as_ref().unwrap());
        let utr = u.transpose() * &r;
        let mut improved = false;
        for _ in 0..40 {
            let mut z = DVector::zeros(n);
            for i in 0..n {
                let si = svd.singular_values[i];
                z[i] = si / (si * si + mu) * utr[i];
            }
            let step = vt.transpose() * z;
            let trial: Vec<f64> = (0..n).map(|i| l[i] - step[i] / col[i]).collect();
            let rt = residuals(&trial);
            if rt.norm() < r.norm() {
                l = trial;
                r = rt;
                mu = (mu / 10.0).max(1e-30);
                improved = true;
                break;
            }
            mu = (mu * 10.0).max(1e-16);
        }
        if !improved || r.amax() < 1e-13 {
            break;
        }
        if iteration % STALL.0 == 0 {
            if r.norm() > STALL.1 * checkpoint {
                break;
            }
            checkpoint = r.norm();
        }
    }
    l.sort_by(f64::total_cmp);
    (l, r.amax())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matrices_at_the_bottom_of_the_double_range_keep_finite_spectra() {
        // Robots 6–30 apart at c = 30: weights from 1e-84 down to 1e-287, on which the
        // unscaled QR iterations returned NaN and inf (a target at c = 30 then read as
        // solved exactly).
        let b = DMatrix::from_row_slice(3, 3, &[0.0, 0.9, 0.1, 0.9, 0.0, 0.4, 0.1, 0.4, 0.0]);
        let unit = eigenvalues(&b);
        for (n, scale) in [(3, 1e-200), (3, 1e200), (40, 1e-250)] {
            let a = if n == 3 {
                &b * scale
            } else {
                DMatrix::from_fn(n, n, |i, j| {
                    if i == j {
                        0.0
                    } else {
                        scale * (-((i as f64) - (j as f64)).abs()).exp()
                    }
                })
            };
            let l = eigenvalues(&a);
            let s = Spectrum::of(&a);
            assert!(l.iter().all(|v| v.is_finite()), "{l:?}");
            assert!(s.values.iter().all(|v| v.is_finite()));
            for (p, q) in l.iter().zip(s.values.iter()) {
                assert!((p - q).abs() <= 1e-12 * scale, "{p} vs {q}");
            }
            if n == 3 {
                for (p, q) in l.iter().zip(&unit) {
                    assert!((p / scale - q).abs() < 1e-14, "{p} vs {q}");
                }
            }
        }
    }

    #[test]
    fn the_worst_error_is_nan_when_any_is() {
        assert_eq!(worst([0.1, 0.3, 0.2]), 0.3);
        assert!(worst([0.1, f64::NAN, 0.2]).is_nan());
        assert!(worst([f64::NAN, 0.1]).is_nan());
        assert_eq!(worst(std::iter::empty()), 0.0);
    }

    #[test]
    fn spectrum_is_sorted_with_matching_vectors() {
        let a = DMatrix::from_row_slice(3, 3, &[0.0, 0.9, 0.1, 0.9, 0.0, 0.4, 0.1, 0.4, 0.0]);
        let s = Spectrum::of(&a);
        assert!(s.values.as_slice().windows(2).all(|w| w[0] <= w[1]));
        for i in 0..3 {
            let v = s.vectors.column(i);
            let av = &a * v;
            assert!((av - v * s.values[i]).norm() < 1e-12);
        }
    }

    #[test]
    fn moments_from_half_the_powers_are_the_chained_products_traces() {
        // Non-symmetric, and past FAER_FROM so the products go through faer.
        let n = FAER_FROM + 9;
        let a = DMatrix::from_fn(n, n, |i, j| {
            (((i * 13 + j * 7) % 17) as f64 - 8.0) / (4.0 * n as f64)
        });
        assert!(moments_of_matrix(&a, 0).is_empty());
        // And symmetric, through the triangle products.
        let symmetric = &a + a.transpose();
        for (name, matrix) in [("general", &a), ("symmetric", &symmetric)] {
            let m = moments_of_matrix(matrix, 7);
            let mut power = DMatrix::identity(n, n);
            for (k, mk) in m.iter().enumerate() {
                power = &power * matrix;
                let expected = power.trace() / n as f64;
                assert!(
                    (mk - expected).abs() <= 1e-13 * expected.abs().max(1e-3),
                    "{name} m_{}: {mk} vs {expected}",
                    k + 1
                );
            }
        }
    }

    #[test]
    fn matrix_and_eigenvalue_moments_agree() {
        let a = DMatrix::from_row_slice(3, 3, &[0.0, 0.9, 0.1, 0.9, 0.0, 0.4, 0.1, 0.4, 0.0]);
        let from_eigs = Spectrum::of(&a).moments(6);
        let from_matrix = moments_of_matrix(&a, 6);
        for (p, q) in from_eigs.iter().zip(&from_matrix) {
            assert!((p - q).abs() < 1e-13, "{p} vs {q}");
        }
    }

    #[test]
    fn complex_moments_are_rejected() {
        // Power sums of {i, -i}: m_1 = 0, m_2 = -1.
        match moments_to_eigenvalues(&[0.0, -1.0]) {
            Err(SpectrumError::NoRealSpectrum { max_imag, .. }) => {
                assert!((max_imag - 1.0).abs() < 1e-12)
            }
            other => panic!("expected NoRealSpectrum, got {other:?}"),
        }
    }

    #[test]
    fn double_root_is_recovered() {
        let l = [-0.4095, -0.4095, 0.0556, 0.0556, 0.7078];
        let back = moments_to_eigenvalues(&moments(&l, 5)).unwrap();
        for (a, b) in back.iter().zip(&l) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
    }

    #[test]
    fn three_disjoint_edges_have_a_finite_spectrum() {
        // The adjacency matrix tests/properties.rs found (12 robots, range 0.105): three
        // pairs with weights 0.600, 0.0922 and 0.0239, the rest 0. nalgebra's QR gave
        // NaN and −∞ for it.
        let mut a = DMatrix::zeros(12, 12);
        for (i, j, w) in [
            (0, 9, 0.6001855658634759),
            (1, 10, 0.09220991155394269),
            (4, 8, 0.023881580172600725),
        ] {
            a[(i, j)] = w;
            a[(j, i)] = w;
        }
        let mut want = vec![0.0; 6];
        for w in [
            0.6001855658634759,
            0.09220991155394269,
            0.023881580172600725,
        ] {
            want.extend([w, -w]);
        }
        want.sort_by(f64::total_cmp);
        for values in [eigenvalues(&a), Spectrum::of(&a).values.as_slice().to_vec()] {
            for (got, w) in values.iter().zip(&want) {
                assert!((got - w).abs() < 1e-14, "{values:?}");
            }
        }
    }

    #[test]
    fn a_cluster_at_the_top_of_a_wide_spectrum_is_found_real() {
        // The Laplacian spectrum of 12 robots on a line (c = 0.3, range 1.75) that
        // tests/properties.rs found: six eigenvalues in [9.5, 10.03] above a 0. Their
        // power sums are not real-rooted once rounded, and a fit on the raw power sums
        // stopped at merged pairs 5.2 times the tolerance away. The cluster's members are
        // not identifiable from 12 rounded moments; a real spectrum within the backward
        // error is what must be found.
        let l = [
            0.0,
            5.715095006926373,
            6.987678424326855,
            7.638172417951407,
            8.536359783956916,
            9.165053804157923,
            9.513533361029742,
            9.6042073213327,
            9.86395457094216,
            9.93490004408086,
            10.001202713983135,
            10.030960285691638,
        ];
        let m = moments(&l, 12);
        let back = moments_to_eigenvalues(&m).unwrap();
        assert!(moment_residual(&back, &m) <= 1e-9);
        assert!(back.windows(2).all(|p| p[0] <= p[1]));
        // Away from the cluster the values are well determined.
        for (a, b) in back.iter().zip(&l).take(5) {
            assert!((a - b).abs() < 1e-2, "{a} vs {b}");
        }
    }
}

/// `p · q` for square matrices, through faer from [`FAER_FROM`] on.
pub(crate) fn product(p: &DMatrix<f64>, q: &DMatrix<f64>) -> DMatrix<f64> {
    product_impl(p, q, false, Parallelism::Auto)
}

/// [`product`] with the given parallelism.
pub(crate) fn product_with(
    p: &DMatrix<f64>,
    q: &DMatrix<f64>,
    parallelism: Parallelism,
) -> DMatrix<f64> {
    product_impl(p, q, false, parallelism)
}

/// `p · qᵀ` without forming the transpose.
pub(crate) fn product_transposed(p: &DMatrix<f64>, q: &DMatrix<f64>) -> DMatrix<f64> {
    product_impl(p, q, true, Parallelism::Auto)
}

/// `V diag(h) Vᵀ` for orthonormal columns `V` (the chain rule of a spectral function,
/// `∂F/∂M = V diag(∂F/∂λ) Vᵀ`). Where LAPACK decomposes ([`lapack_threads`]) it is
/// `W₊W₊ᵀ − W₋W₋ᵀ` with `W± = V_± √|h_±|` the columns of positive and negative `h`,
/// its lower triangle only (half the work of a full product) in blocks of
/// [`COLUMN_BLOCK`] columns, each block two `dgemm` calls and a rayon task; elsewhere
/// faer's triangular product.
pub(crate) fn weighted_outer(v: &DMatrix<f64>, h: &[f64]) -> DMatrix<f64> {
    let mut out = DMatrix::zeros(0, 0);
    weighted_outer_into(v, h, &mut DMatrix::zeros(0, 0), &mut out);
    out
}

/// [`weighted_outer`] into `out`, with `columns` as scratch for the scaled columns; both
/// buffers are reused when they have the size already (fresh ones cost page faults).
pub(crate) fn weighted_outer_into(
    v: &DMatrix<f64>,
    h: &[f64],
    columns: &mut DMatrix<f64>,
    out: &mut DMatrix<f64>,
) {
    let n = v.nrows();
    if n >= FAER_FROM
        && let Some(threads) = lapack_threads(Parallelism::Auto.threads_from(n, PARALLEL_FROM))
        && weighted_outer_blas(v, h, threads, columns, out).is_some()
    {
        return;
    }
    *out = weighted_outer_faer(v, h);
}

/// [`weighted_outer_into`] through OpenBLAS's `dgemm` on one thread, the blocks of
/// columns on up to `threads` of rayon's threads; `None` for sizes beyond LAPACK's
/// 32-bit indices.
fn weighted_outer_blas(
    v: &DMatrix<f64>,
    h: &[f64],
    threads: usize,
    columns: &mut DMatrix<f64>,
    out: &mut DMatrix<f64>,
) -> Option<()> {
    let n = v.nrows();
    let ni = i32::try_from(n).ok()?;
    for m in [&mut *columns, &mut *out] {
        if m.shape() != (n, n) {
            *m = DMatrix::zeros(n, n);
        }
    }
    single_openblas_thread();
    // One buffer for both: the columns of positive h first, then those of negative h.
    let positive = h.iter().filter(|&&hj| hj > 0.0).count();
    let (mut next_positive, mut next_negative) = (0, positive);
    for (j, &hj) in h.iter().enumerate() {
        let dst = match hj {
            _ if hj > 0.0 => &mut next_positive,
            _ if hj < 0.0 => &mut next_negative,
            _ => continue,
        };
        columns
            .column_mut(*dst)
            .axpy(hj.abs().sqrt(), &v.column(j), 0.0);
        *dst += 1;
    }
    let terms: Vec<(f64, std::ops::Range<usize>)> =
        [(1.0, 0..positive), (-1.0, positive..next_negative)]
            .into_iter()
            .filter(|(_, range)| !range.is_empty())
            .collect();
    let w = columns.as_slice();
    let mut blocks: Vec<(usize, &mut [f64])> = out
        .as_mut_slice()
        .chunks_mut(COLUMN_BLOCK * n)
        .enumerate()
        .map(|(b, block)| (b * COLUMN_BLOCK, block))
        .collect();
    // Block b holds columns j0.. of `out`; its rows j0.. (the lower triangle and the
    // diagonal block's upper half, which the mirror below overwrites) are
    // Σ ± W±[j0.., :] W±[j0..j1, :]ᵀ.
    for_each_task(&mut blocks, threads, |(j0, block)| {
        let j0 = *j0;
        let width = (block.len() / n) as i32;
        let rows = (n - j0) as i32;
        if terms.is_empty() {
            block.fill(0.0);
        }
        for (t, (sign, range)) in terms.iter().enumerate() {
            let k = range.len() as i32;
            let w = &w[range.start * n..];
            // SAFETY: `w` holds k columns of length n (leading dimension n), read from
            // row j0 on; rows j0.. of this block's `width` columns are within `block`.
            unsafe {
                blas::dgemm(
                    b'N',
                    b'T',
                    rows,
                    width,
                    k,
                    *sign,
                    &w[j0..],
                    ni,
                    &w[j0..],
                    ni,
                    if t == 0 { 0.0 } else { 1.0 },
                    &mut block[j0..],
                    ni,
                );
            }
        }
    });
    mirror_lower(out);
    Some(())
}

/// Copies the lower triangle of a square matrix onto its upper one, in tiles: a plain
/// loop writes the upper triangle a row at a time, one cache line per entry, and took
/// 3 ms at n = 1000.
pub(crate) fn mirror_lower(m: &mut DMatrix<f64>) {
    const TILE: usize = 32;
    let n = m.nrows();
    let data = m.as_mut_slice();
    for jt in (0..n).step_by(TILE) {
        for it in (jt..n).step_by(TILE) {
            for j in jt..(jt + TILE).min(n) {
                for i in it.max(j + 1)..(it + TILE).min(n) {
                    data[i * n + j] = data[j * n + i];
                }
            }
        }
    }
}

fn weighted_outer_faer(v: &DMatrix<f64>, h: &[f64]) -> DMatrix<f64> {
    let mut vh = v.clone();
    for (j, hj) in h.iter().enumerate() {
        vh.column_mut(j).scale_mut(*hj);
    }
    symmetric_product(&vh, v)
}

/// `p · qᵀ` when the product is known to be symmetric (`V diag(h) Vᵀ`): from
/// [`FAER_FROM`] on only the lower triangle is computed, which halves the work, and it is
/// mirrored; from [`PRODUCT_PARALLEL_FROM`] on with the threads of [`Parallelism::Auto`].
pub(crate) fn symmetric_product(p: &DMatrix<f64>, q: &DMatrix<f64>) -> DMatrix<f64> {
    let n = p.nrows();
    if n < FAER_FROM {
        return product_transposed(p, q);
    }
    use faer::linalg::matmul::triangular::{BlockStructure, matmul};
    use faer::{Accum, MatMut, MatRef};
    let mut out = DMatrix::<f64>::zeros(n, n);
    matmul(
        MatMut::from_column_major_slice_mut(out.as_mut_slice(), n, n),
        BlockStructure::TriangularLower,
        Accum::Replace,
        MatRef::from_column_major_slice(p.as_slice(), n, p.ncols()),
        BlockStructure::Rectangular,
        MatRef::from_column_major_slice(q.as_slice(), n, q.ncols()).transpose(),
        BlockStructure::Rectangular,
        1.0,
        Parallelism::Auto.product_par(n),
    );
    mirror_lower(&mut out);
    out
}

/// Below this size a plain triple loop beats nalgebra's product, which allocates packing
/// buffers on every call (a quarter of a hexagon flow's time went to the allocator).
const NAIVE_UP_TO: usize = 12;

fn product_impl(
    p: &DMatrix<f64>,
    q: &DMatrix<f64>,
    transpose_q: bool,
    parallelism: Parallelism,
) -> DMatrix<f64> {
    let n = p.nrows();
    if n <= NAIVE_UP_TO && p.ncols() == n && q.nrows() == n && q.ncols() == n {
        let (ps, qs) = (p.as_slice(), q.as_slice());
        let mut out = DMatrix::<f64>::zeros(n, n);
        let os = out.as_mut_slice();
        // Column-major: out[:, j] = Σ_k p[:, k] q[k, j] (q[j, k] when transposed).
        for j in 0..n {
            for k in 0..n {
                let qkj = if transpose_q {
                    qs[k * n + j]
                } else {
                    qs[j * n + k]
                };
                if qkj == 0.0 {
                    continue;
                }
                let (column, pk) = (&mut os[j * n..(j + 1) * n], &ps[k * n..(k + 1) * n]);
                for (o, v) in column.iter_mut().zip(pk) {
                    *o += v * qkj;
                }
            }
        }
        return out;
    }
    if n < FAER_FROM {
        return if transpose_q {
            p * q.transpose()
        } else {
            p * q
        };
    }
    use faer::linalg::matmul::matmul;
    use faer::{Accum, MatMut, MatRef};
    let qf = MatRef::from_column_major_slice(q.as_slice(), q.nrows(), q.ncols());
    let qf = if transpose_q { qf.transpose() } else { qf };
    let mut out = DMatrix::<f64>::zeros(n, qf.ncols());
    matmul(
        MatMut::from_column_major_slice_mut(out.as_mut_slice(), n, qf.ncols()),
        Accum::Replace,
        MatRef::from_column_major_slice(p.as_slice(), n, p.ncols()),
        qf,
        1.0,
        parallelism.product_par(n),
    );
    out
}

#[cfg(test)]
mod faer_tests {
    use super::*;

    /// A symmetric matrix with zero diagonal and weights `exp(−(rate|i − j| + step·(ij mod m)))`.
    fn test_matrix(n: usize, rate: f64, m: usize, step: f64) -> DMatrix<f64> {
        DMatrix::from_fn(n, n, |i, j| {
            if i == j {
                0.0
            } else {
                (-((i as f64 - j as f64).abs() * rate + ((i * j) % m) as f64 * step)).exp()
            }
        })
    }

    #[test]
    fn the_symmetric_product_is_the_full_one() {
        let n = FAER_FROM + 5;
        let v = DMatrix::from_fn(n, n, |i, j| ((i * 7 + j * 3) % 11) as f64 - 5.0);
        let vh = DMatrix::from_fn(n, n, |i, j| v[(i, j)] * (j as f64 - 3.0));
        let full = &vh * v.transpose();
        assert!((symmetric_product(&vh, &v) - full).amax() < 1e-9);
    }

    #[test]
    fn faer_and_nalgebra_agree_above_the_threshold() {
        let n = FAER_FROM + 9;
        let a = test_matrix(n, 0.37, 7, 0.1);
        let fast = Spectrum::of(&a);
        let mut reference: Vec<f64> = a.clone().symmetric_eigenvalues().iter().copied().collect();
        reference.sort_by(f64::total_cmp);
        for (p, q) in fast.values.iter().zip(&reference) {
            assert!((p - q).abs() < 1e-12);
        }
        for (p, q) in eigenvalues(&a).iter().zip(&reference) {
            assert!((p - q).abs() < 1e-12);
        }
        for i in 0..n {
            let v = fast.vectors.column(i);
            assert!((&a * v - v * fast.values[i]).norm() < 1e-12);
        }
        let p = product(&a, &a);
        assert!((p - &a * &a).norm() < 1e-12);
        let b = DMatrix::from_fn(n, n, |i, j| (i as f64 - 2.0 * j as f64).sin());
        assert!((product_transposed(&a, &b) - &a * b.transpose()).norm() < 1e-12);
    }

    /// The OpenBLAS route and faer's give the same decomposition and the same
    /// `V diag(h) Vᵀ`, on one thread and on two, with one block of reflectors and with
    /// several (the last one partial).
    #[test]
    fn openblas_and_faer_agree() {
        for (n, threads) in [FAER_FROM + 17, 2 * BACK_BLOCK + 13]
            .into_iter()
            .flat_map(|n| [(n, 1), (n, 2)])
        {
            let mut ws = EigenWorkspace::new(n, Parallelism::Sequential);
            // LAPACK's decomposition of `m` into `out`: faer's values, eigenpairs of `m`,
            // orthonormal vectors.
            let mut decompose_and_check = |m: &DMatrix<f64>, out: &mut Spectrum| {
                assert!(ws.lapack(m, threads, out), "LAPACK converges");
                let mut reference = Spectrum::empty();
                ws.faer(m, &mut reference);
                assert!((&out.values - &reference.values).amax() < 1e-12);
                for i in 0..n {
                    let v = out.vectors.column(i);
                    assert!((m * v - v * out.values[i]).norm() < 1e-12);
                }
                assert!(
                    (out.vectors.transpose() * &out.vectors - DMatrix::identity(n, n)).amax()
                        < 1e-12
                );
            };
            let a = test_matrix(n, 0.21, 5, 0.3);
            let mut blas = Spectrum::empty();
            decompose_and_check(&a, &mut blas);
            // Into the same (stale) buffers: `dstedc` starts its vectors afresh.
            let b = test_matrix(n, 0.37, 3, 0.1);
            let mut stale = blas.clone();
            stale.vectors.fill(f64::NAN);
            decompose_and_check(&b, &mut stale);
            // Through the same eigenvectors (the two routes' vectors may differ in sign),
            // with weights of both signs, of one sign, and none.
            let h: Vec<f64> = (0..n).map(|i| (i as f64 * 0.7).sin()).collect();
            let mut fast = DMatrix::zeros(0, 0);
            for h in [h.clone(), h.iter().map(|x| x.abs()).collect(), vec![0.0; n]] {
                let same = weighted_outer_faer(&blas.vectors, &h);
                weighted_outer_blas(
                    &blas.vectors,
                    &h,
                    threads,
                    &mut DMatrix::zeros(0, 0),
                    &mut fast,
                )
                .expect("small sizes");
                assert!((&fast - &same).amax() < 1e-12);
                assert!((&fast - fast.transpose()).amax() == 0.0);
            }
        }
    }

    /// The LAPACK route's results are the same bits on one, two and three threads: its
    /// parallel work is split into the same blocks on any number (OpenBLAS's own threads
    /// gave other bits on one thread than on two).
    #[test]
    fn the_lapack_route_does_not_depend_on_the_threads() {
        let n = 5 * COLUMN_BLOCK - 9;
        let a = test_matrix(n, 0.05, 7, 0.02);
        let h: Vec<f64> = (0..n).map(|i| (i as f64 * 0.3).cos()).collect();
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            // Outside the pool's threads, as the route requires, but with its tasks on them.
            pool.install(|| {
                let mut ws = EigenWorkspace::new(n, Parallelism::Sequential);
                let mut s = Spectrum::empty();
                assert!(ws.lapack(&a, threads, &mut s));
                let mut g = DMatrix::zeros(0, 0);
                weighted_outer_blas(&s.vectors, &h, threads, &mut DMatrix::zeros(0, 0), &mut g)
                    .expect("small sizes");
                (s, g)
            })
        };
        let (s1, g1) = run(1);
        for threads in [2, 3] {
            let (s, g) = run(threads);
            assert_eq!(s.values, s1.values, "{threads} threads");
            assert_eq!(s.vectors, s1.vectors, "{threads} threads");
            assert_eq!(g, g1, "{threads} threads");
        }
    }
}
