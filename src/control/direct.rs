//! Design-then-go: drive the robots straight to a designed formation.
//!
//! The spectrum of a formation does not change under translation, relabelling, and the
//! isometries of the metric: every rotation and reflection for ℓ2, the square's or cube's
//! symmetries (signed permutations of the axes) for ℓ1. So before moving, the designed
//! formation is placed where the robots' squared travel is least ([`align`]): over those isometries,
//! translations that keep it inside the workspace, and the assignment of robots to slots,
//! which for a fixed placement is solved exactly by the Hungarian algorithm ([`assign`]),
//! all for the least sum of squared travel, whose paths keep the robots apart.
//! Then each robot runs the go-to-goal law `u_i = k (g_i − x_i)` (straight lines), through
//! the safety filter when one is on.

use std::time::Instant;

use nalgebra::DMatrix;
use pathfinding::kuhn_munkres::kuhn_munkres_min;
use pathfinding::matrix::Matrix;
use serde::Serialize;

use crate::control::motion::{
    Ending, Integration, Integrator, MotionReport, Velocity, VelocityField, integrate,
};
use crate::control::safety::SafetyFilter;
use crate::model::network::{Metric, NetworkModel};
use crate::model::target::Workspace;

/// The placement of the designed formation chosen for the robots.
#[derive(Debug, Clone, Serialize)]
pub struct Alignment {
    /// The isometry `Q` (rows), applied as `g = Q p + t`.
    pub isometry: Vec<Vec<f64>>,
    /// The translation `t`.
    pub translation: Vec<f64>,
    /// `assignment[i]` is the designed slot robot `i` goes to.
    pub assignment: Vec<usize>,
    /// The goal of each robot, `Q p_{assignment[i]} + t`.
    pub goals: Vec<Vec<f64>>,
    /// Total straight-line travel `Σ_i ‖g_i − x_i‖`.
    pub total_travel: f64,
    /// Longest straight-line travel.
    pub max_travel: f64,
    /// Isometries tried as starting points.
    pub candidates: usize,
    /// Whether the goals lie inside the workspace. False only when the designed formation
    /// itself does not fit (its constraints were not met), so it was placed freely.
    pub fits_workspace: bool,
}

/// The optimal assignment of robots `x` to slots `y` (stacked, `dim` coordinates each)
/// for the least sum of squared Euclidean distances: `(assignment, total)`, with
/// `assignment[i]` the slot of robot `i` and `total` the straight-line travel
/// `Σ_i ‖y_{assignment[i]} − x_i‖` the robots then drive. Kuhn–Munkres on integer
/// weights, scaled so the largest is `10¹²`; the sum of squares is therefore optimal to a
/// relative `n·10⁻¹²`.
///
/// Why squares and not travel itself: the go-to-goal law moves every robot on its
/// straight line with the same time course, `x_i(t) = g_i + (x_i(0) − g_i)e^{−kt}`, and
/// along such paths the assignment of least squared travel keeps the robots apart
/// (Turpin, Michael and Kumar's CAPT, 2014: with starts and goals at least `2√2·R` apart,
/// robots of radius `R` never collide); on a line it keeps their order. Least travel
/// has ties that do neither: on a line, two robots that both move right travel as much in
/// either order, and the Hungarian algorithm picked the order in which one must pass the
/// other, which the safety filter forbids (random 24- and 40-robot line targets stopped
/// at the horizon with eigenvalue errors of 1.83 and 0.66, against 0.10 and 0.065 with
/// squares).
///
/// ```
/// use spectral_design::control::direct::assign;
/// let robots = [0.0, 0.0, 1.0, 0.0];
/// let slots = [1.1, 0.0, 0.1, 0.0];
/// let (a, total) = assign(&robots, &slots, 2);
/// assert_eq!(a, vec![1, 0]);
/// assert!((total - 0.2).abs() < 1e-9);
/// // On a line the order is kept, though reversing the pair travels as far.
/// let (a, _) = assign(&[0.0, 1.0], &[2.0, 3.0], 1);
/// assert_eq!(a, vec![0, 1]);
/// ```
pub fn assign(x: &[f64], y: &[f64], dim: usize) -> (Vec<usize>, f64) {
    let (assignment, _) = assign_squared(x, y, dim);
    let total = travel(x, y, dim, &assignment);
    (assignment, total)
}

/// [`assign`]'s assignment and its sum of squared distances.
fn assign_squared(x: &[f64], y: &[f64], dim: usize) -> (Vec<usize>, f64) {
    let n = x.len() / dim;
    let squared: Vec<f64> = (0..n * n)
        .map(|k| {
            let (i, j) = (k / n, k % n);
            Metric::L2
                .distance(&x[i * dim..(i + 1) * dim], &y[j * dim..(j + 1) * dim])
                .powi(2)
        })
        .collect();
    let largest = squared.iter().copied().fold(0.0, f64::max);
    let scale = if largest > 0.0 { 1e12 / largest } else { 1.0 };
    let weights = Matrix::from_vec(
        n,
        n,
        squared.iter().map(|d| (d * scale).round() as i64).collect(),
    )
    .expect("an n × n matrix");
    let (_, assignment) = kuhn_munkres_min(&weights);
    let total = assignment
        .iter()
        .enumerate()
        .map(|(i, &j)| squared[i * n + j])
        .sum();
    (assignment, total)
}

/// The straight-line travel `Σ_i ‖y_{assignment[i]} − x_i‖`.
fn travel(x: &[f64], y: &[f64], dim: usize, assignment: &[usize]) -> f64 {
    assignment
        .iter()
        .enumerate()
        .map(|(i, &j)| Metric::L2.distance(&x[i * dim..(i + 1) * dim], &y[j * dim..(j + 1) * dim]))
        .sum()
}

/// Candidate isometries: signed permutations of the axes (the symmetries of the square or
/// cube, every isometry of ℓ1 fixing the origin), plus for ℓ2 in the plane the rotations
/// and reflections at every 15°. For ℓ2 each is then refined by Procrustes.
fn candidates(dim: usize, metric: Metric) -> Vec<DMatrix<f64>> {
    let perms: Vec<Vec<usize>> = match dim {
        1 => vec![vec![0]],
        2 => vec![vec![0, 1], vec![1, 0]],
        _ => vec![
            vec![0, 1, 2],
            vec![0, 2, 1],
            vec![1, 0, 2],
            vec![1, 2, 0],
            vec![2, 0, 1],
            vec![2, 1, 0],
        ],
    };
    let mut out = Vec::new();
    for p in &perms {
        for signs in 0..(1usize << dim) {
            let mut q = DMatrix::zeros(dim, dim);
            for (r, &c) in p.iter().enumerate() {
                q[(r, c)] = if signs >> r & 1 == 1 { -1.0 } else { 1.0 };
            }
            out.push(q);
        }
    }
    if metric == Metric::L2 && dim == 2 {
        for k in 1..24 {
            if k % 6 == 0 {
                continue; // multiples of 90° are signed permutations already
            }
            let a = k as f64 * std::f64::consts::PI / 12.0;
            let (s, c) = a.sin_cos();
            out.push(DMatrix::from_row_slice(2, 2, &[c, -s, s, c]));
            out.push(DMatrix::from_row_slice(2, 2, &[c, s, s, -c]));
        }
    }
    out
}

fn apply(q: &DMatrix<f64>, t: &[f64], p: &[f64], dim: usize) -> Vec<f64> {
    p.chunks(dim)
        .flat_map(|pi| {
            (0..dim).map(move |r| (0..dim).map(|c| q[(r, c)] * pi[c]).sum::<f64>() + t[r])
        })
        .collect()
}

fn centroid(x: &[f64], dim: usize) -> Vec<f64> {
    let n = (x.len() / dim) as f64;
    (0..dim)
        .map(|r| x.iter().skip(r).step_by(dim).sum::<f64>() / n)
        .collect()
}

/// The translation closest to `wanted` that keeps `Q p + t` inside the workspace, or
/// `None` when the rotated formation does not fit. The squared travel is separable per
/// coordinate and convex, so clamping each coordinate is exact.
fn fit_translation(
    qp: &[f64],
    wanted: &[f64],
    workspace: Option<&Workspace>,
    dim: usize,
) -> Option<Vec<f64>> {
    let Some(w) = workspace else {
        return Some(wanted.to_vec());
    };
    // The designer accepts constraint violations up to FEASIBILITY_TOLERANCE.
    let slack = crate::design::optimizer::FEASIBILITY_TOLERANCE
        * (1.0 + w.sides().iter().copied().fold(0.0, f64::max));
    (0..dim)
        .map(|r| {
            let lo_p = qp
                .iter()
                .skip(r)
                .step_by(dim)
                .copied()
                .fold(f64::INFINITY, f64::min);
            let hi_p = qp
                .iter()
                .skip(r)
                .step_by(dim)
                .copied()
                .fold(f64::NEG_INFINITY, f64::max);
            let (lo, hi) = (w.min[r] - lo_p, w.max[r] - hi_p);
            (lo <= hi + slack).then(|| wanted[r].clamp(lo.min(hi), hi.max(lo)))
        })
        .collect()
}

/// Place the designed formation `p` for robots at `x` (both stacked): the isometry of
/// `model`'s metric, translation inside `workspace` and assignment with the least sum of
/// squared straight-line travel ([`assign`] says why squares) found from every candidate
/// isometry (alternating Hungarian assignment and the placement: orthogonal Procrustes
/// for ℓ2, the translation for ℓ1, for the same sum; a workspace clamps the translation
/// after Procrustes, so that step is then a heuristic). The assignment is optimal for
/// the placement returned.
///
/// ```
/// use spectral_design::{Metric, NetworkModel};
/// use spectral_design::control::direct::align;
/// let model = NetworkModel::new(2, 1.0, Metric::L2).unwrap();
/// // The designed pair, turned by 90° and moved: aligned with no travel at all.
/// let p = [0.0, 0.0, 1.0, 0.0];
/// let x = [5.0, 5.0, 5.0, 6.0];
/// let a = align(&model, None, &x, &p);
/// assert!(a.total_travel < 1e-9);
/// ```
pub fn align(
    model: &NetworkModel,
    workspace: Option<&Workspace>,
    x: &[f64],
    p: &[f64],
) -> Alignment {
    let d = model.dim;
    let n = x.len() / d;
    let cands = candidates(d, model.metric);
    // A design outside the workspace (a best effort that failed its constraints) fits
    // no placement inside it; it is then placed freely, and the alignment says so.
    let (best, fits_workspace) = match best_placement(model, workspace, x, p, &cands) {
        Some(b) => (b, true),
        None => (
            best_placement(model, None, x, p, &cands)
                .expect("with no workspace every placement fits"),
            workspace.is_none(),
        ),
    };
    let (_, q, t, assignment) = best;
    let y = apply(&q, &t, p, d);
    let total = travel(x, &y, d, &assignment);
    let goals: Vec<Vec<f64>> = assignment
        .iter()
        .map(|&j| y[j * d..(j + 1) * d].to_vec())
        .collect();
    let max_travel = (0..n)
        .map(|i| Metric::L2.distance(&x[i * d..(i + 1) * d], &goals[i]))
        .fold(0.0, f64::max);
    Alignment {
        isometry: (0..d)
            .map(|r| (0..d).map(|c| q[(r, c)]).collect())
            .collect(),
        translation: t,
        assignment,
        goals,
        total_travel: total,
        max_travel,
        candidates: cands.len(),
        fits_workspace,
    }
}

/// (sum of squared travel, isometry, translation, assignment)
type Placement = (f64, DMatrix<f64>, Vec<f64>, Vec<usize>);

/// The best placement from every candidate isometry whose rotated design fits the
/// workspace; `None` when none fits.
fn best_placement(
    model: &NetworkModel,
    workspace: Option<&Workspace>,
    x: &[f64],
    p: &[f64],
    cands: &[DMatrix<f64>],
) -> Option<Placement> {
    let d = model.dim;
    let xc = centroid(x, d);
    let mut best: Option<Placement> = None;
    for q0 in cands {
        let mut q = q0.clone();
        let qp0 = apply(&q, &vec![0.0; d], p, d);
        let qc = centroid(&qp0, d);
        let wanted: Vec<f64> = (0..d).map(|r| xc[r] - qc[r]).collect();
        let mut t = match fit_translation(&qp0, &wanted, workspace, d) {
            Some(t) => t,
            None => continue,
        };
        let mut assignment: Vec<usize> = Vec::new();
        for _ in 0..50 {
            let (a, _) = assign_squared(x, &apply(&q, &t, p, d), d);
            if a == assignment {
                break;
            }
            assignment = a;
            if model.metric == Metric::L2 {
                // Orthogonal Procrustes over O(d): reflections keep the ℓ2 spectrum too.
                let pc = {
                    let slots: Vec<f64> = assignment
                        .iter()
                        .flat_map(|&j| p[j * d..(j + 1) * d].to_vec())
                        .collect();
                    centroid(&slots, d)
                };
                let mut h = DMatrix::<f64>::zeros(d, d);
                for (i, &j) in assignment.iter().enumerate() {
                    for r in 0..d {
                        for c in 0..d {
                            h[(r, c)] += (x[i * d + r] - xc[r]) * (p[j * d + c] - pc[c]);
                        }
                    }
                }
                let svd = h.svd(true, true);
                let (u, vt) = (svd.u.expect("u requested"), svd.v_t.expect("v requested"));
                let q_new = u * vt;
                let qp = apply(&q_new, &vec![0.0; d], p, d);
                let qpc = apply(&q_new, &vec![0.0; d], &pc, d);
                let wanted: Vec<f64> = (0..d).map(|r| xc[r] - qpc[r]).collect();
                if let Some(t_new) = fit_translation(&qp, &wanted, workspace, d) {
                    q = q_new;
                    t = t_new;
                }
            } else {
                let qp = apply(&q, &vec![0.0; d], p, d);
                let slots: Vec<f64> = assignment
                    .iter()
                    .flat_map(|&j| qp[j * d..(j + 1) * d].to_vec())
                    .collect();
                let sc = centroid(&slots, d);
                let wanted: Vec<f64> = (0..d).map(|r| xc[r] - sc[r]).collect();
                t = fit_translation(&qp, &wanted, workspace, d).unwrap_or(t);
            }
        }
        let (a, total) = assign_squared(x, &apply(&q, &t, p, d), d);
        if best
            .as_ref()
            .is_none_or(|b| total < b.0 - 1e-12 * (1.0 + b.0))
        {
            best = Some((total, q, t, a));
        }
    }
    best
}

/// The go-to-goal controller `u_i = k (g_i − x_i)`.
struct GoToGoal<'a> {
    goals: &'a [f64],
    gain: f64,
    tolerance: f64,
    /// A speed below which robots short of their goals are at rest: `10⁻¹²` lengths
    /// `1/c` per unit time (an absolute 10⁻¹² stopped a formation 10⁻⁶ wide, at c = 10⁶,
    /// at an eigenvalue error of 10⁻⁵).
    rest: f64,
}

impl VelocityField for GoToGoal<'_> {
    fn velocity(&self, x: &[f64]) -> Velocity {
        Velocity::Move(
            x.iter()
                .zip(self.goals)
                .map(|(xi, gi)| self.gain * (gi - xi))
                .collect(),
        )
    }

    fn done(&self, x: &[f64], applied: &[f64]) -> Option<(String, Ending)> {
        let off = x
            .iter()
            .zip(self.goals)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
        if off <= self.tolerance {
            return Some((
                format!("every robot within {off:.1e} of its goal"),
                Ending::Converged,
            ));
        }
        let speed = applied.iter().map(|v| v * v).sum::<f64>().sqrt();
        (speed < self.rest * self.gain).then(|| {
            (
                format!(
                    "the robots are at rest {off:.3e} short of their goals: the safety filter \
                     blocks them (a deadlock)"
                ),
                Ending::Deadlock,
            )
        })
    }

    fn jacobian(&self, _x: &[f64], out: &mut nalgebra::DMatrix<f64>) -> bool {
        out.fill_with_identity();
        *out *= -self.gain;
        true
    }
}

/// What driving the robots to the designed formation did.
#[derive(Debug, Clone, Serialize)]
pub struct DirectReport {
    /// Where the designed formation was placed, and who goes where.
    pub alignment: Alignment,
    /// Gain `k` of the go-to-goal law.
    pub gain: f64,
    /// Final positions, one row per robot.
    pub final_formation: Vec<Vec<f64>>,
    /// Target eigenvalues (the designed formation's).
    pub target_eigenvalues: Vec<f64>,
    /// Final spectrum, path, stopping reason and counts (`converged`: every robot reached
    /// its goal).
    #[serde(flatten)]
    pub motion: MotionReport,
    /// Wall-clock compute time of alignment and motion.
    pub time_s: f64,
}

/// A design-then-go run: its report and recorded trajectory.
#[derive(Debug, Clone)]
pub struct Direct {
    /// The summary.
    pub report: DirectReport,
    /// Sample times.
    pub times: Vec<f64>,
    /// Stacked positions at the sample times.
    pub states: Vec<Vec<f64>>,
}

/// Drive robots at `x0` to the designed formation `designed` (both stacked): align, then
/// go to goal with gain 1, through `safety` when given, for at most `horizon`, with the
/// given integration method. `target_moments` are the moments the errors are reported
/// for.
///
/// ```
/// use spectral_design::{Metric, NetworkModel};
/// use spectral_design::control::direct::drive;
/// use spectral_design::control::Integrator;
/// let model = NetworkModel::new(2, 1.0, Metric::L2).unwrap();
/// let designed = [0.0, 0.0, 1.0, 0.0, 0.0, 1.0];
/// let start = [3.0, 3.0, 3.5, 3.0, 3.0, 4.0];
/// let run = drive(&model, None, &start, &designed, &[0.0], None, 100.0, Integrator::Bdf);
/// assert!(run.report.motion.converged);
/// assert!(run.report.motion.outcome.max_eigenvalue_error.unwrap() < 1e-9);
/// ```
#[allow(clippy::too_many_arguments)]
pub fn drive(
    model: &NetworkModel,
    workspace: Option<&Workspace>,
    x0: &[f64],
    designed: &[f64],
    target_moments: &[f64],
    safety: Option<&SafetyFilter>,
    horizon: f64,
    integrator: Integrator,
) -> Direct {
    let clock = Instant::now();
    let alignment = align(model, workspace, x0, designed);
    let goals: Vec<f64> = alignment.goals.concat();
    // Lengths on the target's scale 1/c: with an absolute 1 here, at c = 10¹² every robot
    // "within 7.4e-13 of its goal" was 0.74 of the formation's own lengths away, and the
    // eigenvalue error 1.77.
    let scale = 1.0 / model.c + alignment.max_travel;
    let field = GoToGoal {
        goals: &goals,
        gain: 1.0,
        tolerance: 1e-11 * scale,
        rest: 1e-12 / model.c,
    };
    let mut settings = Integration::new(horizon, 1e-8, 1e-12 * scale);
    settings.integrator = integrator;
    let motion = integrate(&field, safety, model, workspace, 0.0, x0, settings, &|_| {});
    let target_eigenvalues = crate::model::spectrum::eigenvalues(&model.spectral_matrix(designed));
    let report = DirectReport {
        gain: 1.0,
        final_formation: motion
            .last()
            .chunks(model.dim)
            .map(<[f64]>::to_vec)
            .collect(),
        motion: MotionReport::of(model, &motion, Some(&target_eigenvalues), target_moments),
        target_eigenvalues,
        time_s: clock.elapsed().as_secs_f64(),
        alignment,
    };
    Direct {
        report,
        times: motion.times,
        states: motion.states,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn l1_candidates_are_the_symmetries_of_the_square_and_cube() {
        assert_eq!(candidates(1, Metric::L1).len(), 2);
        assert_eq!(candidates(2, Metric::L1).len(), 8);
        assert_eq!(candidates(3, Metric::L1).len(), 48);
        for q in candidates(3, Metric::L1) {
            assert!(((&q * q.transpose()) - DMatrix::identity(3, 3)).norm() < 1e-15);
        }
    }

    #[test]
    fn placement_stays_in_the_workspace() {
        let model = NetworkModel::new(2, 1.0, Metric::L2).unwrap();
        let w = Workspace::new(vec![0.0, 0.0], vec![1.0, 1.0]).unwrap();
        let p = [0.1, 0.1, 0.9, 0.1, 0.5, 0.8];
        let x = [5.0, 5.0, 6.0, 5.0, 5.0, 6.0];
        let a = align(&model, Some(&w), &x, &p);
        for g in &a.goals {
            assert!(w.contains(g), "{g:?}");
        }
    }
}
