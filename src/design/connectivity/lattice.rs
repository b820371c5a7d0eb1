//! Lattice packings at the spacing: the compact patches the designer compares with and
//! starts from.
//!
//! A patch is the `n` points of a lattice nearest a centre. The lattice's shortest vector
//! (in the target's metric) is scaled to the spacing, so every patch keeps it; which `n`
//! points are nearest depends on the centre (a lattice point, the middle of an edge, of a
//! cell, or a seeded random point of the cell), on the norm that measures "nearest" (ℓ2
//! gives round patches, ℓ∞ boxy ones that fill a workspace, ℓ1 diamonds), and, when the
//! metric is ℓ1 or a workspace is given, on the lattice's orientation. With ℓ2 and the
//! centre on a lattice point, 7 points of the triangular lattice are the hexagon and its
//! centre, and 19 the hexagon of side 2.

use rand::{Rng, SeedableRng};
use serde::Serialize;

use crate::design::connectivity::sdp::connectivity;
use crate::model::network::{Formation, Metric, NetworkModel, min_pair_distance};
use crate::model::target::Constraints;

/// A lattice the patches are cut from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum LatticeKind {
    /// Equally spaced points on the line (1-D).
    Line,
    /// The square lattice `Z²` (2-D).
    Square,
    /// The triangular (hexagonal) lattice, the densest packing of discs (2-D).
    Triangular,
    /// The simple cubic lattice `Z³` (3-D).
    SimpleCubic,
    /// The body-centred cubic lattice (3-D).
    BodyCentredCubic,
    /// The face-centred cubic lattice, the densest packing of balls (3-D).
    FaceCentredCubic,
}

impl LatticeKind {
    /// The lattices tried in dimension `dim` (1 to 3; none otherwise).
    ///
    /// ```
    /// use spectral_design::design::connectivity::LatticeKind;
    /// assert_eq!(LatticeKind::for_dim(2), &[LatticeKind::Square, LatticeKind::Triangular]);
    /// ```
    pub fn for_dim(dim: usize) -> &'static [LatticeKind] {
        match dim {
            1 => &[LatticeKind::Line],
            2 => &[LatticeKind::Square, LatticeKind::Triangular],
            3 => &[
                LatticeKind::SimpleCubic,
                LatticeKind::BodyCentredCubic,
                LatticeKind::FaceCentredCubic,
            ],
            _ => &[],
        }
    }

    /// The name used in reports (`"triangular"`, …).
    pub fn name(self) -> &'static str {
        match self {
            LatticeKind::Line => "line",
            LatticeKind::Square => "square",
            LatticeKind::Triangular => "triangular",
            LatticeKind::SimpleCubic => "simple_cubic",
            LatticeKind::BodyCentredCubic => "body_centred_cubic",
            LatticeKind::FaceCentredCubic => "face_centred_cubic",
        }
    }

    /// A basis, one vector per row, before scaling.
    fn basis(self) -> Vec<Vec<f64>> {
        let h = 3f64.sqrt() / 2.0;
        match self {
            LatticeKind::Line => vec![vec![1.0]],
            LatticeKind::Square => vec![vec![1.0, 0.0], vec![0.0, 1.0]],
            LatticeKind::Triangular => vec![vec![1.0, 0.0], vec![0.5, h]],
            LatticeKind::SimpleCubic => {
                vec![
                    vec![1.0, 0.0, 0.0],
                    vec![0.0, 1.0, 0.0],
                    vec![0.0, 0.0, 1.0],
                ]
            }
            LatticeKind::BodyCentredCubic => vec![
                vec![-1.0, 1.0, 1.0],
                vec![1.0, -1.0, 1.0],
                vec![1.0, 1.0, -1.0],
            ],
            LatticeKind::FaceCentredCubic => vec![
                vec![0.0, 1.0, 1.0],
                vec![1.0, 0.0, 1.0],
                vec![1.0, 1.0, 0.0],
            ],
        }
    }

    /// Rotations (about the last axis) that map the lattice to itself: orientations are
    /// tried within one such period.
    fn symmetry_period(self) -> f64 {
        use std::f64::consts::PI;
        match self {
            LatticeKind::Triangular => PI / 3.0,
            _ => PI / 2.0,
        }
    }

    /// Centres of note, in coordinates of the basis: a lattice point, the middle of a
    /// basis vector, of a cell face, of the cell, and for the triangular lattice the
    /// centre of a triangle.
    fn special_centres(self, dim: usize) -> Vec<Vec<f64>> {
        let mut centres = vec![vec![0.0; dim], {
            let mut c = vec![0.0; dim];
            c[0] = 0.5;
            c
        }];
        if dim >= 2 {
            let mut c = vec![0.0; dim];
            c[0] = 0.5;
            c[1] = 0.5;
            centres.push(c);
        }
        if dim == 3 {
            centres.push(vec![0.5; 3]);
            centres.push(vec![0.25; 3]);
        }
        if self == LatticeKind::Triangular {
            centres.push(vec![1.0 / 3.0, 1.0 / 3.0]);
        }
        centres
    }
}

/// A patch of a lattice: `n` of its points at the spacing.
#[derive(Debug, Clone, PartialEq)]
pub struct LatticePatch {
    /// The lattice.
    pub kind: LatticeKind,
    /// Its orientation, radians about the last axis (0 in 1-D).
    pub angle: f64,
    /// The points, translated into the workspace when there is one.
    pub formation: Formation,
    /// `λ_2` of the patch's Laplacian.
    pub algebraic_connectivity: f64,
}

/// How many orientations per symmetry period are tried when they matter (ℓ1, or a
/// workspace).
const ORIENTATIONS: usize = 8;

/// How many seeded random centres are tried per lattice and orientation.
const RANDOM_CENTRES: usize = 8;

/// The patches that fit, distinct up to congruence, best `λ_2` first. `model` is the
/// Laplacian model, `constraints` in the target's units with `spacing > 0` (checked by
/// the caller).
pub(crate) fn patches(
    model: &NetworkModel,
    n: usize,
    constraints: &Constraints,
    seed: u64,
) -> Vec<LatticePatch> {
    let d = model.dim;
    let r = constraints.spacing;
    let rotations = d >= 2 && (model.metric == Metric::L1 || constraints.workspace.is_some());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ 0x1a77);
    let mut found: Vec<LatticePatch> = Vec::new();
    for &kind in LatticeKind::for_dim(d) {
        let orientations = if rotations { ORIENTATIONS } else { 1 };
        for o in 0..orientations {
            let angle = kind.symmetry_period() * o as f64 / orientations as f64;
            let basis = scaled_basis(kind, angle, r, model.metric);
            let mut centres = kind.special_centres(d);
            for _ in 0..RANDOM_CENTRES {
                centres.push((0..d).map(|_| rng.random::<f64>()).collect());
            }
            for centre in &centres {
                for order in [Some(Metric::L2), Some(Metric::L1), None] {
                    let Some(x) = nearest_points(&basis, centre, n, order, model.metric, r) else {
                        continue;
                    };
                    let Some(x) = fit(x, d, constraints, model.metric) else {
                        continue;
                    };
                    found.push(LatticePatch {
                        kind,
                        angle,
                        algebraic_connectivity: connectivity(model, &x),
                        formation: Formation::new(d, x).expect("n ≥ 2 finite points"),
                    });
                }
            }
        }
    }
    found.sort_by(|a, b| {
        b.algebraic_connectivity
            .total_cmp(&a.algebraic_connectivity)
    });
    // Congruent patches (the same patch from another centre or order) have equal λ_2, so
    // only runs of equal λ_2 need the distance comparison.
    let mut distinct: Vec<LatticePatch> = Vec::new();
    for p in found {
        let mut equal = distinct.iter().rev().take_while(|q| {
            (q.algebraic_connectivity - p.algebraic_connectivity).abs()
                <= 1e-12 * q.algebraic_connectivity.abs()
        });
        if !equal.any(|q| {
            crate::design::optimizer::congruent(q.formation.coords(), p.formation.coords(), d)
        }) {
            distinct.push(p);
        }
    }
    distinct
}

/// A norm by which points are ordered: a metric, or ℓ∞ (`None`), which has no
/// [`Metric`] but orders points into boxy patches.
trait Nearness: Copy {
    fn norm(self, v: &[f64]) -> f64;
}

impl Nearness for Metric {
    fn norm(self, v: &[f64]) -> f64 {
        self.distance(v, &[0.0; 3][..v.len()])
    }
}

impl Nearness for Option<Metric> {
    fn norm(self, v: &[f64]) -> f64 {
        match self {
            Some(m) => m.norm(v),
            None => v.iter().fold(0.0f64, |a, x| a.max(x.abs())),
        }
    }
}

/// The basis of `kind` rotated by `angle` about the last axis and scaled so that its
/// shortest nonzero vector has length `r` in `metric`. The shortest vector is sought
/// among the combinations with coefficients in `−2..=2`, enough for these reduced bases.
fn scaled_basis(kind: LatticeKind, angle: f64, r: f64, metric: Metric) -> Vec<Vec<f64>> {
    let (s, c) = angle.sin_cos();
    let mut basis = kind.basis();
    for v in &mut basis {
        if v.len() >= 2 {
            let (a, b) = (v[0], v[1]);
            v[0] = c * a - s * b;
            v[1] = s * a + c * b;
        }
    }
    let d = basis.len();
    let mut shortest = f64::INFINITY;
    for_each_coefficient(d, 2, |k| {
        if k.iter().any(|&ki| ki != 0) {
            shortest = shortest.min(metric.norm(&combine(&basis, k)));
        }
    });
    let scale = r / shortest;
    for v in &mut basis {
        v.iter_mut().for_each(|x| *x *= scale);
    }
    basis
}

/// Calls `visit` on every integer vector of length `d` with entries in `−k..=k`.
fn for_each_coefficient(d: usize, k: i64, mut visit: impl FnMut(&[i64])) {
    let mut coefficient = vec![-k; d];
    loop {
        visit(&coefficient);
        let mut i = 0;
        while i < d {
            coefficient[i] += 1;
            if coefficient[i] <= k {
                break;
            }
            coefficient[i] = -k;
            i += 1;
        }
        if i == d {
            return;
        }
    }
}

fn combine(basis: &[Vec<f64>], k: &[i64]) -> Vec<f64> {
    let d = basis.len();
    let mut p = vec![0.0; d];
    for (v, &ki) in basis.iter().zip(k) {
        for r in 0..d {
            p[r] += ki as f64 * v[r];
        }
    }
    p
}

/// The `n` lattice points nearest the centre (fractional coordinates `centre`) under
/// `order`, translated so that the centre is the origin, and stretched by a few ulps if
/// rounding left a pair below `r`. Ties (a shell cut in part) are broken by the quantized
/// distance, then the angle about the centre, then the coefficients, so the choice is
/// deterministic.
fn nearest_points(
    basis: &[Vec<f64>],
    centre: &[f64],
    n: usize,
    order: impl Nearness,
    metric: Metric,
    r: f64,
) -> Option<Vec<f64>> {
    let d = basis.len();
    let c: Vec<f64> = (0..d)
        .map(|i| basis.iter().zip(centre).map(|(v, f)| f * v[i]).sum())
        .collect();
    // Enough coefficients to hold the n nearest points with room to spare; a chosen point
    // on the edge of the range would mean nearer ones might lie outside, and the range
    // grows.
    let mut k = (n as f64).powf(1.0 / d as f64).ceil() as i64 + 3;
    loop {
        let mut points: Vec<(i64, f64, Vec<i64>, Vec<f64>)> = Vec::new();
        for_each_coefficient(d, k, |coefficient| {
            let p = combine(basis, coefficient);
            let rel: Vec<f64> = p.iter().zip(&c).map(|(a, b)| a - b).collect();
            let quantized = (order.norm(&rel) / r * 1e9).round() as i64;
            let angle = if d >= 2 { rel[1].atan2(rel[0]) } else { 0.0 };
            points.push((quantized, angle, coefficient.to_vec(), rel));
        });
        points.sort_by(|a, b| a.0.cmp(&b.0).then(a.1.total_cmp(&b.1)).then(a.2.cmp(&b.2)));
        points.truncate(n);
        if points.iter().any(|p| p.2.iter().any(|ki| ki.abs() == k)) {
            k += 2;
            if k > 64 {
                return None;
            }
            continue;
        }
        let x: Vec<f64> = points.into_iter().flat_map(|p| p.3).collect();
        return stretch_to_spacing(x, d, metric, r);
    }
}

/// `x` scaled about the origin by the least factor (to rounding) that brings every pair
/// to at least `r`: the lattice is at the spacing exactly, but a computed distance may
/// round below it.
pub(crate) fn stretch_to_spacing(
    mut x: Vec<f64>,
    d: usize,
    metric: Metric,
    r: f64,
) -> Option<Vec<f64>> {
    for attempt in 0..8 {
        let (dmin, _, _) = min_pair_distance(&x, d, metric);
        if dmin >= r {
            return Some(x);
        }
        let factor = r / dmin * (1.0 + f64::EPSILON * (1u64 << attempt) as f64);
        x.iter_mut().for_each(|v| *v *= factor);
    }
    None
}

/// The patch translated to the middle of the workspace when it fits there (else
/// `None`); without a workspace, unchanged. Coordinates that rounding puts a hair outside
/// a face are clamped onto it, and the spacing is checked again.
fn fit(mut x: Vec<f64>, d: usize, constraints: &Constraints, metric: Metric) -> Option<Vec<f64>> {
    let Some(w) = &constraints.workspace else {
        return Some(x);
    };
    let mut lo = vec![f64::INFINITY; d];
    let mut hi = vec![f64::NEG_INFINITY; d];
    for p in x.chunks(d) {
        for r in 0..d {
            lo[r] = lo[r].min(p[r]);
            hi[r] = hi[r].max(p[r]);
        }
    }
    for r in 0..d {
        if hi[r] - lo[r] > w.max[r] - w.min[r] {
            return None;
        }
    }
    for (k, v) in x.iter_mut().enumerate() {
        let r = k % d;
        let shift = 0.5 * (w.min[r] + w.max[r]) - 0.5 * (lo[r] + hi[r]);
        *v = (*v + shift).clamp(w.min[r], w.max[r]);
    }
    (min_pair_distance(&x, d, metric).0 >= constraints.spacing).then_some(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::network::NetworkMatrix;

    #[test]
    fn seven_points_of_the_triangular_lattice_are_the_hexagon_and_its_centre() {
        let basis = scaled_basis(LatticeKind::Triangular, 0.0, 1.0, Metric::L2);
        let x = nearest_points(&basis, &[0.0, 0.0], 7, Some(Metric::L2), Metric::L2, 1.0).unwrap();
        let mut radii: Vec<f64> = x.chunks(2).map(|p| Metric::L2.norm(p)).collect();
        radii.sort_by(f64::total_cmp);
        assert!(radii[0] == 0.0);
        assert!(radii[1..].iter().all(|r| (r - 1.0).abs() < 1e-15));
    }

    #[test]
    fn the_l1_square_lattice_is_scaled_to_the_spacing() {
        // Rotated by 45°, the square lattice's shortest ℓ1 vector is (1, 1)/√2 · side.
        let basis = scaled_basis(
            LatticeKind::Square,
            std::f64::consts::FRAC_PI_4,
            2.0,
            Metric::L1,
        );
        let side = Metric::L2.norm(&basis[0]);
        assert!((side - 2.0 / 2f64.sqrt()).abs() < 1e-12, "{side}");
    }

    #[test]
    fn patches_fit_the_workspace_and_keep_the_spacing() {
        let model = NetworkModel::new(2, 1.0, Metric::L2)
            .unwrap()
            .with_matrix(NetworkMatrix::Laplacian);
        let constraints = Constraints {
            spacing: 1.0,
            workspace: Some(
                crate::model::target::Workspace::new(vec![0.0, 0.0], vec![2.0, 2.0]).unwrap(),
            ),
        };
        let found = patches(&model, 9, &constraints, 1);
        assert!(!found.is_empty());
        for p in &found {
            assert_eq!(p.formation.n(), 9);
            assert_eq!(constraints.violation(&p.formation, Metric::L2), 0.0);
        }
        // The 3 × 3 grid is the only way 9 robots fit, up to rounding.
        assert_eq!(found[0].kind, LatticeKind::Square);
    }
}
