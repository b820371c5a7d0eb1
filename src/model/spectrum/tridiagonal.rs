//! `T = Z Λ Zᵀ` for the symmetric tridiagonal `T` of the LAPACK route
//! ([`super::LapackScratch::decompose`]): `dstedc`'s divide and conquer with its top level
//! on rayon's threads.
//!
//! `dstedc` scales `T`, tears it at `n/2` into two halves coupled by one off-diagonal
//! entry `ρ`, solves each half by recursion (`dlaed0`) and merges the two with the rank-one
//! update `ρ zzᵀ` (`dlaed1`: deflation in `dlaed2`, the secular equations and the new
//! eigenvectors in `dlaed3`). On one OpenBLAS thread ([`super::lapack_threads`] says why)
//! all of it runs on one core: at n = 1000, 47 ms, of which the halves 24 ms and the top
//! merge 24–26 ms. Here the two halves are two rayon tasks, the top merge's roots and
//! eigenvector entries are shared out in fixed blocks of columns (or rows), and its two
//! products are two tasks (docs/performance.md, "`dstedc`'s top level on two threads").
//!
//! Every step is LAPACK's own routine, or a loop that does `dlaed1`'s and `dlaed3`'s
//! arithmetic in their order, so `Z` and `Λ` are `dstedc`'s to the bit, on any number of
//! threads (tests below): the gradient, the flows and every output stay what they were.

use super::{COLUMN_BLOCK, for_each_task};

// The routines `dstedc` calls and the `lapack` crate does not bind; the system OpenBLAS
// (linked by build.rs) exports them with Fortran's conventions: every argument by
// reference, none of them a character.
unsafe extern "C" {
    fn dlaed0_(
        icompq: &i32,
        qsiz: &i32,
        n: &i32,
        d: *mut f64,
        e: *mut f64,
        q: *mut f64,
        ldq: &i32,
        qstore: *mut f64,
        ldqs: &i32,
        work: *mut f64,
        iwork: *mut i32,
        info: &mut i32,
    );
    fn dlaed2_(
        k: &mut i32,
        n: &i32,
        n1: &i32,
        d: *mut f64,
        q: *mut f64,
        ldq: &i32,
        indxq: *mut i32,
        rho: &mut f64,
        z: *mut f64,
        dlamda: *mut f64,
        w: *mut f64,
        q2: *mut f64,
        indx: *mut i32,
        indxc: *mut i32,
        indxp: *mut i32,
        coltyp: *mut i32,
        info: &mut i32,
    );
    fn dlaed4_(
        n: &i32,
        i: &i32,
        d: *const f64,
        z: *const f64,
        delta: *mut f64,
        rho: &f64,
        dlam: &mut f64,
        info: &mut i32,
    );
    fn dlamrg_(n1: &i32, n2: &i32, a: *const f64, dtrd1: &i32, dtrd2: &i32, index: *mut i32);
    // As blas-sys declares it; the `blas` crate's wrapper takes `C` as a slice, and the
    // two products below write disjoint rows of the same columns.
    fn dgemm_(
        transa: *const std::ffi::c_char,
        transb: *const std::ffi::c_char,
        m: &i32,
        n: &i32,
        k: &i32,
        alpha: &f64,
        a: *const f64,
        lda: &i32,
        b: *const f64,
        ldb: &i32,
        beta: &f64,
        c: *mut f64,
        ldc: &i32,
    );
}

/// `dstedc`'s `SMLSIZ` (`ilaenv(9, …)`): from this size down it calls `dsteqr` instead of
/// dividing.
const SMALL: usize = 25;

/// How often `dlaed0` halves a problem of `m`: until its last (largest) part has at most
/// [`SMALL`] rows, and then every part has been halved as often.
fn depth(m: usize) -> usize {
    let (mut last, mut levels) = (m, 0);
    while last > SMALL {
        last = last.div_ceil(2);
        levels += 1;
    }
    levels
}

/// Whether `dlaed0` on each half makes the tree the whole problem's has below its top:
/// not when the first half's own last part reaches [`SMALL`] a level before the second
/// half's (n = 51: halves of 25 and 26, which the whole divides again, and `dlaed0(25)`
/// would not).
fn even_depths(n: usize) -> bool {
    let below = depth(n) - 1;
    depth(n / 2) == below && depth(n - n / 2) == below
}

/// What [`TopLevel::solve`] did.
#[derive(Debug, PartialEq, Eq)]
pub(super) enum Outcome {
    /// `d` holds the eigenvalues ascending, `z` the eigenvectors.
    Solved,
    /// LAPACK reported a numerical failure (`dstedc` would have reported it too).
    Failed,
    /// A case `dstedc` treats otherwise (a small or zero `T`, one that splits into
    /// blocks, non-finite entries): nothing was touched, and `dstedc` is to be called.
    Declined,
}

/// The arrays of the top level, kept between calls at the size of the last one.
#[derive(Default)]
pub(super) struct TopLevel {
    /// The halves' eigenvectors on the diagonal blocks, then the merged ones (in
    /// `dlaed1`'s order, before the final sort).
    q: Vec<f64>,
    /// Each half's `dlaed0` integer work (`3 + 5m`).
    iwork: [Vec<i32>; 2],
    /// `dlaed1`'s integer work, laid out as `dlaed1` lays it out (`dlaed2` reads one entry
    /// past some of its arrays, into the next): `indx`, `indxc`, `coltyp`, `indxp`.
    merge_iwork: Vec<i32>,
    /// The rows of the secular vectors that `dlaed3`'s two products take (its `S`), kept:
    /// at n = 1000 they are 4–8 MB, which fresh would fault their pages in on every call.
    lower: Vec<f64>,
    upper: Vec<f64>,
    /// The permutation that sorts the merged values.
    indxq: Vec<i32>,
    sorted: Vec<f64>,
}

/// A pointer into `q` for two tasks that write disjoint parts of it: the two halves'
/// diagonal blocks, or the two products' rows.
#[derive(Clone, Copy)]
struct Block(*mut f64);
// SAFETY: the two halves' blocks of `q` have no element in common, and each task's
// `dlaed0` touches only its own `m × m` block (leading dimension n); the two products
// write rows n1.. and rows ..n1 of the same columns, and read only `q2` and copies.
unsafe impl Send for Block {}
unsafe impl Sync for Block {}

fn resized<T: Default + Clone>(v: &mut Vec<T>, len: usize) -> &mut [T] {
    if v.len() < len {
        v.resize(len, T::default());
    }
    &mut v[..len]
}

impl TopLevel {
    /// `dstedc('I')` on the tridiagonal `(d, e)`: the eigenvalues ascending into `d` and the
    /// eigenvectors into `z` (`n × n`, column-major), the two halves and the top merge on
    /// up to `threads` of rayon's threads. `e` is destroyed, as `dstedc` destroys it;
    /// `work` is `dstedc`'s own (at least `1 + 4n + n²`), which the halves share and then
    /// the merge takes, as inside `dstedc`.
    pub(super) fn solve(
        &mut self,
        d: &mut [f64],
        e: &mut [f64],
        z: &mut [f64],
        work: &mut [f64],
        threads: usize,
    ) -> Outcome {
        let n = d.len();
        if n <= SMALL || i32::try_from(n * n).is_err() || !even_depths(n) {
            return Outcome::Declined;
        }
        debug_assert!(e.len() + 1 == n && z.len() == n * n && work.len() > 4 * n + n * n);
        // dstedc's ORGNRM = DLANST('M', …); with a NaN it is NaN.
        let norm = d.iter().chain(e.iter()).fold(0.0f64, |m, v| {
            if v.abs() > m || v.is_nan() {
                v.abs()
            } else {
                m
            }
        });
        if !norm.is_finite() || norm == 0.0 {
            return Outcome::Declined;
        }
        // dstedc splits T where |e_i| ≤ ε √|d_i| √|d_{i+1}| and solves the blocks apart;
        // those (rare) matrices are left to it.
        // SAFETY: dlamch only reads its character argument.
        let eps = unsafe { lapack::dlamch(b'E') };
        let splits = (0..n - 1).any(|f| {
            let tiny = eps * d[f].abs().sqrt() * d[f + 1].abs().sqrt();
            e[f].abs() <= tiny
        });
        if splits {
            return Outcome::Declined;
        }
        scale(norm, 1.0, d);
        scale(norm, 1.0, e);
        let solved = self.divide(d, e, z, work, threads);
        if solved {
            scale(1.0, norm, d);
            sort(d, z);
            Outcome::Solved
        } else {
            Outcome::Failed
        }
    }

    /// `dlaed0(2, …)` on the scaled `T`, its top level by hand: `false` on a failure.
    fn divide(
        &mut self,
        d: &mut [f64],
        e: &mut [f64],
        z: &mut [f64],
        work: &mut [f64],
        threads: usize,
    ) -> bool {
        let n = d.len();
        let ni = n as i32;
        // dlaed0 halves as IWORK(2J−1) = IWORK(J)/2, IWORK(2J) = (IWORK(J)+1)/2, and tears
        // every boundary first: d at both sides of it loses |e| there.
        let n1 = n / 2;
        let rho = e[n1 - 1];
        d[n1 - 1] -= rho.abs();
        d[n1] -= rho.abs();
        let q = resized(&mut self.q, n * n);
        // dstedc starts Q from the identity (DLASET): the leaves (dsteqr) overwrite their
        // diagonal blocks, and every merge's rotations (dlaed2) mix columns across the
        // blocks off them, which must be zero, the halves' own as well as the top ones.
        let mut columns: Vec<&mut [f64]> = q.chunks_mut(COLUMN_BLOCK * n).collect();
        for_each_task(&mut columns, threads, |c| c.fill(0.0));
        let (d1, d2) = d.split_at_mut(n1);
        let (e1, e2) = e.split_at_mut(n1);
        let blocks = [Block(q.as_mut_ptr()), Block(q[n1 * n + n1..].as_mut_ptr())];
        // Each half's dlaed0 work, 4m + m²: together within dstedc's 1 + 4n + n².
        let (w1, w2) = work.split_at_mut(4 * n1 + n1 * n1);
        let [iw1, iw2] = &mut self.iwork;
        let half =
            |dh: &mut [f64], eh: &mut [f64], block: Block, w: &mut [f64], iw: &mut Vec<i32>| {
                let m = dh.len();
                let mi = m as i32;
                let w = &mut w[..4 * m + m * m];
                let iw = resized(iw, 3 + 5 * m);
                let mut info = 0;
                // SAFETY: `dh` has m entries and `eh` at least m − 1, `block` is the m × m block
                // of q (leading dimension n, in bounds: q is n × n), `w` and `iw` have the sizes
                // dlaed0 documents for ICOMPQ = 2 (its QSTORE is not referenced then, and
                // dstedc passes WORK for it too).
                unsafe {
                    dlaed0_(
                        &2,
                        &mi,
                        &mi,
                        dh.as_mut_ptr(),
                        eh.as_mut_ptr(),
                        block.0,
                        &ni,
                        w.as_mut_ptr(),
                        &mi,
                        w.as_mut_ptr(),
                        iw.as_mut_ptr(),
                        &mut info,
                    )
                };
                info == 0
            };
        let (ok1, ok2) = if threads >= 2 {
            rayon::join(
                || half(d1, e1, blocks[0], w1, iw1),
                || half(d2, e2, blocks[1], w2, iw2),
            )
        } else {
            (
                half(d1, e1, blocks[0], w1, iw1),
                half(d2, e2, blocks[1], w2, iw2),
            )
        };
        if !(ok1 && ok2) {
            return false;
        }
        self.merge(d, rho, n1, work, threads) && {
            // dlaed0's last loop: the values and vectors in the order INDXQ sorts them.
            let indxq = &self.indxq[..n];
            let sorted = resized(&mut self.sorted, n);
            for (s, &j) in sorted.iter_mut().zip(indxq) {
                *s = d[j as usize - 1];
            }
            d.copy_from_slice(sorted);
            let q = &self.q[..n * n];
            let mut columns: Vec<(usize, &mut [f64])> = z
                .chunks_mut(COLUMN_BLOCK * n)
                .enumerate()
                .map(|(b, c)| (b * COLUMN_BLOCK, c))
                .collect();
            for_each_task(&mut columns, threads, |(first, c)| {
                for (k, col) in c.chunks_mut(n).enumerate() {
                    let j = indxq[*first + k] as usize - 1;
                    col.copy_from_slice(&q[j * n..(j + 1) * n]);
                }
            });
            true
        }
    }

    /// `dlaed1` on `q` with the cut at `n1` and the coupling `rho`: the merged values in
    /// `d` and vectors in `q`, and in `indxq` the permutation that sorts them.
    fn merge(
        &mut self,
        d: &mut [f64],
        rho: f64,
        n1: usize,
        work: &mut [f64],
        threads: usize,
    ) -> bool {
        let n = d.len();
        let (ni, n1i) = (n as i32, n1 as i32);
        let q = &mut self.q[..n * n];
        // dlaed1's layout of its 4n + n² work: z, dlamda, w, then dlaed2's packed columns.
        let work = &mut work[..4 * n + n * n];
        // z: the last row of the first half's vectors and the first row of the second's.
        for j in 0..n1 {
            work[j] = q[j * n + n1 - 1];
        }
        for j in n1..n {
            work[j] = q[j * n + n1];
        }
        let indxq = resized(&mut self.indxq, n);
        for (i, v) in indxq.iter_mut().enumerate() {
            *v = if i < n1 { i + 1 } else { i - n1 + 1 } as i32;
        }
        let iwork = resized(&mut self.merge_iwork, 4 * n);
        let (mut k, mut rho, mut info) = (0, rho, 0);
        // dlaed2 reads INDX(N+1) (before its test J > N), which dlaed1's layout puts at
        // INDXC(1): the arrays are passed as offsets into one allocation each, as there.
        let (base, ibase) = (work.as_mut_ptr(), iwork.as_mut_ptr());
        // SAFETY: every array has the length dlaed2 documents (q n × n with leading
        // dimension n, q2 n² + n ≥ n1² + (n − n1)², the rest n), in dlaed1's layout, and
        // every offset is within its allocation (4n + n² and 4n).
        unsafe {
            dlaed2_(
                &mut k,
                &ni,
                &n1i,
                d.as_mut_ptr(),
                q.as_mut_ptr(),
                &ni,
                indxq.as_mut_ptr(),
                &mut rho,
                base,
                base.add(n),
                base.add(2 * n),
                base.add(3 * n),
                ibase,
                ibase.add(n),
                ibase.add(3 * n),
                ibase.add(2 * n),
                &mut info,
            )
        };
        if info != 0 {
            return false;
        }
        let (dlamda, rest) = work[n..].split_at_mut(n);
        let (w, q2) = rest.split_at_mut(n);
        let (indxc, coltyp) = (&iwork[n..2 * n], &iwork[2 * n..3 * n]);
        if k == 0 {
            for (i, v) in indxq.iter_mut().enumerate() {
                *v = i as i32 + 1;
            }
            return true;
        }
        let ctot = [coltyp[0], coltyp[1], coltyp[2]].map(|c| c as usize);
        let secular = Secular {
            k: k as usize,
            n1,
            rho,
            ctot,
            indx: indxc,
            q2,
        };
        let rows = (&mut self.lower, &mut self.upper);
        if !secular.solve(d, q, n, dlamda, w, rows, threads) {
            return false;
        }
        // SAFETY: d has n entries, indxq n.
        unsafe { dlamrg_(&k, &(ni - k), d.as_ptr(), &1, &-1, indxq.as_mut_ptr()) };
        true
    }
}

/// `dlaed3`'s arguments: the `k` undeflated values, the cut, the modified `ρ`, the column
/// counts of each type, the permutation that groups them (`dlaed2`'s `INDXC`), and the
/// packed columns.
struct Secular<'a> {
    k: usize,
    n1: usize,
    rho: f64,
    ctot: [usize; 3],
    indx: &'a [i32],
    q2: &'a [f64],
}

impl Secular<'_> {
    /// `dlaed3`: the roots of the secular equation into `d[..k]` and the merged
    /// eigenvectors into the first `k` columns of `q` (`n × n`), in parallel blocks.
    #[allow(clippy::too_many_arguments)]
    fn solve(
        &self,
        d: &mut [f64],
        q: &mut [f64],
        n: usize,
        dlamda: &mut [f64],
        w: &mut [f64],
        rows: (&mut Vec<f64>, &mut Vec<f64>),
        threads: usize,
    ) -> bool {
        let k = self.k;
        let ki = k as i32;
        let (dlamda, w) = (&mut dlamda[..k], &mut w[..k]);
        // DLAMDA(I) = DLAMC3(DLAMDA(I), DLAMDA(I)) − DLAMDA(I): LAPACK's guard for machines
        // without a guard digit; on IEEE arithmetic it changes nothing, done as LAPACK does.
        for l in dlamda.iter_mut() {
            *l = (*l + *l) - *l;
        }
        // Root j and its vector δ (column j of q): each independent of the others.
        let failed = std::sync::atomic::AtomicBool::new(false);
        {
            let (dl, wr, rho) = (&*dlamda, &*w, self.rho);
            let mut blocks: Vec<(usize, &mut [f64], &mut [f64])> = q[..k * n]
                .chunks_mut(COLUMN_BLOCK * n)
                .zip(d[..k].chunks_mut(COLUMN_BLOCK))
                .enumerate()
                .map(|(b, (c, dd))| (b * COLUMN_BLOCK, c, dd))
                .collect();
            for_each_task(&mut blocks, threads, |(first, c, dd)| {
                for (j, (col, dj)) in c.chunks_mut(n).zip(dd.iter_mut()).enumerate() {
                    let mut info = 0;
                    // SAFETY: dlamda and w have k entries, col at least k.
                    unsafe {
                        dlaed4_(
                            &ki,
                            &((*first + j) as i32 + 1),
                            dl.as_ptr(),
                            wr.as_ptr(),
                            col.as_mut_ptr(),
                            &rho,
                            dj,
                            &mut info,
                        )
                    };
                    if info != 0 {
                        failed.store(true, std::sync::atomic::Ordering::Relaxed);
                    }
                }
            });
        }
        if failed.into_inner() {
            return false;
        }
        if k == 2 {
            for j in 0..2 {
                let (w0, w1) = (q[j * n], q[j * n + 1]);
                let pick = |i: i32| if i == 1 { w0 } else { w1 };
                q[j * n] = pick(self.indx[0]);
                q[j * n + 1] = pick(self.indx[1]);
            }
        } else if k > 2 {
            self.vectors(q, n, dlamda, w, threads);
        }
        self.products(q, n, rows, threads);
        true
    }

    /// `dlaed3`'s loops 40–100: the weights `w` recomputed from the roots (Gu and
    /// Eisenstat's formula, which keeps the vectors orthogonal), then each vector.
    fn vectors(&self, q: &mut [f64], n: usize, dlamda: &[f64], w: &mut [f64], threads: usize) {
        let k = self.k;
        let signs: Vec<f64> = w.to_vec();
        for (i, wi) in w.iter_mut().enumerate() {
            *wi = q[i * n + i];
        }
        // W(I) = W(I)·(Q(I,J)/(DLAMDA(I) − DLAMDA(J))) for J = 1 … K, J ≠ I, in that order:
        // the rows are independent of one another.
        {
            let q = &*q;
            let mut rows: Vec<(usize, &mut [f64])> = w
                .chunks_mut(COLUMN_BLOCK)
                .enumerate()
                .map(|(b, r)| (b * COLUMN_BLOCK, r))
                .collect();
            for_each_task(&mut rows, threads, |(first, r)| {
                for j in 0..k {
                    let col = &q[j * n..];
                    for (o, wi) in r.iter_mut().enumerate() {
                        let i = *first + o;
                        if i != j {
                            *wi *= col[i] / (dlamda[i] - dlamda[j]);
                        }
                    }
                }
            });
        }
        for (wi, s) in w.iter_mut().zip(&signs) {
            // SIGN(SQRT(−W(I)), S(I)): gfortran's SIGN is copysign.
            *wi = (-*wi).sqrt().copysign(*s);
        }
        let w = &*w;
        let mut blocks: Vec<&mut [f64]> = q[..k * n].chunks_mut(COLUMN_BLOCK * n).collect();
        for_each_task(&mut blocks, threads, |c| {
            let mut s = vec![0.0; k];
            for col in c.chunks_mut(n) {
                for ((si, wi), qi) in s.iter_mut().zip(w).zip(col.iter()) {
                    *si = wi / qi;
                }
                let norm = blas_nrm2(&s);
                for (qi, &ii) in col[..k].iter_mut().zip(self.indx) {
                    *qi = s[ii as usize - 1] / norm;
                }
            }
        });
    }

    /// `dlaed3`'s last step: the merged vectors `Q = Q2 · S`, the lower `n − n1` rows from
    /// the lower packed columns and the upper `n1` rows from the upper ones, the two
    /// products as two tasks. Each is the one `dgemm` call `dlaed3` makes, not split into
    /// blocks of columns: OpenBLAS picks its kernel by the shape (small-matrix kernels on
    /// some cores), and another kernel may round otherwise. `S` is the secular vectors'
    /// rows that each product takes: `dlaed3` copies the lower product's rows, multiplies,
    /// then copies the upper product's rows `0..n12`, which the lower product (rows
    /// `n1..`, `n12 ≤ n1`) has not written; here both are copied first.
    fn products(
        &self,
        q: &mut [f64],
        n: usize,
        (lower, upper): (&mut Vec<f64>, &mut Vec<f64>),
        threads: usize,
    ) {
        let (k, n1) = (self.k, self.n1);
        let n2 = n - n1;
        let [c1, c2, c3] = self.ctot;
        let (n12, n23) = (c1 + c2, c2 + c3);
        let lower = resized(lower, n23 * k);
        let upper = resized(upper, n12 * k);
        {
            // Per block of columns, its part of each copy (none where a product has no
            // inner dimension).
            fn per_block(v: &mut [f64], rows: usize, k: usize) -> Vec<&mut [f64]> {
                if rows == 0 {
                    (0..k.div_ceil(COLUMN_BLOCK)).map(|_| &mut [][..]).collect()
                } else {
                    v.chunks_mut(COLUMN_BLOCK * rows).collect()
                }
            }
            let mut blocks: Vec<_> = per_block(lower, n23, k)
                .into_iter()
                .zip(per_block(upper, n12, k))
                .zip(q[..k * n].chunks(COLUMN_BLOCK * n))
                .map(|((lower, upper), c)| (lower, upper, c))
                .collect();
            for_each_task(&mut blocks, threads, |(lower, upper, c)| {
                for (j, col) in c.chunks(n).enumerate() {
                    lower[j * n23..(j + 1) * n23].copy_from_slice(&col[c1..c1 + n23]);
                    upper[j * n12..(j + 1) * n12].copy_from_slice(&col[..n12]);
                }
            });
        }
        let q2 = self.q2;
        let out = Block(q.as_mut_ptr());
        let (ni, ki) = (n as i32, k as i32);
        // C = A·S into the `rows` rows of q from `first` on, or zeros where A has no columns.
        let product = |first: usize, rows: usize, a: &[f64], inner: usize, s: &[f64]| {
            let c = out;
            if inner == 0 {
                for j in 0..k {
                    // SAFETY: rows first..first + rows of column j < k of q (n × n).
                    unsafe { std::ptr::write_bytes(c.0.add(j * n + first), 0, rows) };
                }
                return;
            }
            let (m, l) = (rows as i32, inner as i32);
            // SAFETY: `a` is rows × inner (leading dimension rows), `s` inner × k, and C
            // rows first.. of k columns of q (leading dimension n), all in bounds.
            unsafe {
                dgemm_(
                    c"N".as_ptr(),
                    c"N".as_ptr(),
                    &m,
                    &ki,
                    &l,
                    &1.0,
                    a.as_ptr(),
                    &m,
                    s.as_ptr(),
                    &l,
                    &0.0,
                    c.0.add(first),
                    &ni,
                )
            };
        };
        let (lower, upper) = (&*lower, &*upper);
        let lower_product = || product(n1, n2, &q2[n1 * n12..], n23, lower);
        let upper_product = || product(0, n1, q2, n12, upper);
        if threads >= 2 {
            rayon::join(lower_product, upper_product);
        } else {
            lower_product();
            upper_product();
        }
    }
}

/// OpenBLAS's `dnrm2`, which `dlaed3` calls.
fn blas_nrm2(x: &[f64]) -> f64 {
    // SAFETY: x has the length passed, increment 1.
    unsafe { blas::dnrm2(x.len() as i32, x, 1) }
}

/// `dlascl('G', 0, 0, from, to, …)` on a vector, as `dstedc` scales `T` and its values.
fn scale(from: f64, to: f64, v: &mut [f64]) {
    let m = v.len() as i32;
    let mut info = 0;
    // SAFETY: v is m × 1 with leading dimension m.
    unsafe { lapack::dlascl(b'G', 0, 0, &[from], &[to], m, 1, v, m.max(1), &mut info) };
    debug_assert_eq!(info, 0);
}

/// `dstedc`'s final selection sort (it does nothing when the values are ascending).
fn sort(d: &mut [f64], z: &mut [f64]) {
    let n = d.len();
    if d.windows(2).all(|p| p[0] <= p[1]) {
        return;
    }
    for i in 0..n - 1 {
        let mut k = i;
        let mut p = d[i];
        for (j, &dj) in d.iter().enumerate().skip(i + 1) {
            if dj < p {
                k = j;
                p = dj;
            }
        }
        if k != i {
            d[k] = d[i];
            d[i] = p;
            for r in 0..n {
                z.swap(i * n + r, k * n + r);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `dstedc('I')` itself, the reference.
    fn dstedc(d: &[f64], e: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let n = d.len();
        let (mut d, mut e) = (d.to_vec(), e.to_vec());
        let mut z = vec![0.0; n * n];
        let mut work = vec![0.0; 1 + 4 * n + n * n];
        let mut iwork = vec![0; 3 + 5 * n];
        let (lw, liw) = (work.len() as i32, iwork.len() as i32);
        let mut info = 0;
        let ni = n as i32;
        // SAFETY: the sizes dstedc documents for COMPZ = 'I'.
        unsafe {
            lapack::dstedc(
                b'I', ni, &mut d, &mut e, &mut z, ni, &mut work, lw, &mut iwork, liw, &mut info,
            )
        };
        assert_eq!(info, 0);
        (d, z)
    }

    /// A tridiagonal like the ones `dsytrd` makes of adjacency matrices: a random
    /// symmetric matrix with entries in (0, 1), reduced.
    fn tridiagonal(n: usize, seed: u64, clustered: bool) -> (Vec<f64>, Vec<f64>) {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut a = nalgebra::DMatrix::<f64>::zeros(n, n);
        for i in 0..n {
            for j in 0..i {
                // Clustered: weights of nearly one inside groups of 20, so many eigenvalues
                // sit together near −1 and deflation has work to do.
                let v = if clustered && i / 20 == j / 20 {
                    1.0 - 1e-9 * rng.random::<f64>()
                } else if clustered {
                    1e-3 * rng.random::<f64>()
                } else {
                    rng.random::<f64>()
                };
                a[(i, j)] = v;
                a[(j, i)] = v;
            }
        }
        let (mut d, mut e, mut tau) = (vec![0.0; n], vec![0.0; n - 1], vec![0.0; n - 1]);
        let mut work = vec![0.0; 64 * n];
        let mut info = 0;
        let ni = n as i32;
        // SAFETY: a is n × n, the vectors n and n − 1, the work 64n.
        unsafe {
            lapack::dsytrd(
                b'L',
                ni,
                a.as_mut_slice(),
                ni,
                &mut d,
                &mut e,
                &mut tau,
                &mut work,
                64 * ni,
                &mut info,
            )
        };
        assert_eq!(info, 0);
        (d, e)
    }

    /// The top level on `(d, e)` with `top`'s buffers, as they are: a workspace is reused
    /// from call to call, with the last call's numbers in it.
    fn top_level(
        top: &mut TopLevel,
        d: &[f64],
        e: &[f64],
        threads: usize,
    ) -> (Outcome, Vec<f64>, Vec<f64>) {
        let n = d.len();
        let (mut d, mut e) = (d.to_vec(), e.to_vec());
        let mut z = vec![f64::NAN; n * n];
        let mut work = vec![f64::NAN; 1 + 4 * n + n * n];
        let outcome = top.solve(&mut d, &mut e, &mut z, &mut work, threads);
        (outcome, d, z)
    }

    #[test]
    fn the_top_level_gives_dstedc_to_the_bit() {
        super::super::single_openblas_thread();
        let mut top = TopLevel::default();
        for (n, seed, clustered) in [
            (26, 1, false),
            (27, 2, false),
            (60, 3, true),
            (100, 4, false),
            (161, 5, true),
            (300, 6, false),
            (402, 7, true),
            (640, 8, false),
            (1000, 10, false),
            (500, 11, true),
        ] {
            let (d, e) = tridiagonal(n, seed, clustered);
            let (d_ref, z_ref) = dstedc(&d, &e);
            for threads in [1, 2, 3] {
                let (outcome, d_top, z_top) = top_level(&mut top, &d, &e, threads);
                assert_eq!(outcome, Outcome::Solved, "n = {n}");
                assert!(
                    d_top
                        .iter()
                        .zip(&d_ref)
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "eigenvalues differ at n = {n}, {threads} threads"
                );
                assert!(
                    z_top
                        .iter()
                        .zip(&z_ref)
                        .all(|(a, b)| a.to_bits() == b.to_bits()),
                    "eigenvectors differ at n = {n}, {threads} threads"
                );
            }
        }
    }

    /// Every size from 26 to 300 (some uneven, declined): where the top level solves, its
    /// bits are dstedc's.
    #[test]
    fn every_size_it_solves_is_dstedc_to_the_bit() {
        super::super::single_openblas_thread();
        let mut solved = 0;
        let mut top = TopLevel::default();
        // Down as well as up, so that the buffers hold a larger problem's numbers.
        for n in (26..=300).chain((26..300).rev().step_by(7)) {
            let (d, e) = tridiagonal(n, n as u64, n % 3 == 0);
            let (d_ref, z_ref) = dstedc(&d, &e);
            let (outcome, d_top, z_top) = top_level(&mut top, &d, &e, 2);
            assert_eq!(outcome == Outcome::Solved, even_depths(n), "n = {n}");
            if outcome == Outcome::Solved {
                solved += 1;
                let same =
                    |a: &[f64], b: &[f64]| a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits());
                assert!(same(&d_top, &d_ref) && same(&z_top, &z_ref), "n = {n}");
            }
        }
        assert!(solved > 230, "only {solved} sizes solved");
    }

    #[test]
    fn cases_dstedc_treats_otherwise_are_declined_untouched() {
        let (d, e) = tridiagonal(60, 9, false);
        for (label, d, e) in [
            ("small", d[..SMALL].to_vec(), e[..SMALL - 1].to_vec()),
            ("uneven halves", d[..51].to_vec(), e[..50].to_vec()),
            ("zero", vec![0.0; 60], vec![0.0; 59]),
            ("split", d.clone(), {
                let mut e = e.clone();
                e[40] = 0.0;
                e
            }),
            ("NaN", d.clone(), {
                let mut e = e.clone();
                e[3] = f64::NAN;
                e
            }),
        ] {
            let (outcome, d_after, _) = top_level(&mut TopLevel::default(), &d, &e, 2);
            assert_eq!(outcome, Outcome::Declined, "{label}");
            assert!(
                d_after
                    .iter()
                    .zip(&d)
                    .all(|(a, b)| a.to_bits() == b.to_bits()),
                "{label}: d was touched"
            );
        }
    }
}
