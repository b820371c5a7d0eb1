//! Safety during motion: the multi-robot control-barrier-function filter used on the
//! Robotarium testbed, solved with Clarabel.
//!
//! Given the velocities `û` a controller asks for, the filter returns the closest safe
//! ones,
//!
//! ```text
//! min ‖u − û‖²  subject to  2(x_i − x_j)ᵀ(u_i − u_j) ≥ −γ·h_ij³  for every pair,
//!                           ‖u_i‖ ≤ v_max                        for every robot,
//! h_ij = ‖x_i − x_j‖² − r².
//! ```
//!
//! Along the filtered motion `ḣ_ij ≥ −γ h_ij³`, so a pair that starts at distance ≥ r never
//! comes closer than `r` (docs/safety.md). `u = 0` always satisfies every constraint of a
//! safe formation, so the QP is feasible whenever the robots are safe; a solver failure
//! is therefore numerical, and the caller stops the robots.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSettingsBuilder, DefaultSolver, IPSolver, NonnegativeConeT,
    SecondOrderConeT, SolverStatus, SupportedConeT,
};
use serde::Serialize;
use thiserror::Error;

/// Why the filter gave no velocity.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum SafetyError {
    /// A setting is out of range.
    #[error("{0}")]
    Setting(String),
    /// Two robots are already closer than the safety radius: no filter can make that safe.
    #[error("robots {i} and {j} are {distance:.4} apart, closer than the safety radius {radius}")]
    Unsafe {
        /// First robot (0-based).
        i: usize,
        /// Second robot (0-based).
        j: usize,
        /// Their Euclidean distance.
        distance: f64,
        /// The safety radius.
        radius: f64,
    },
    /// Clarabel did not solve the QP.
    #[error("the safety QP was not solved (Clarabel status {0})")]
    Solver(String),
}

/// The filter's parameters, validated by its constructor and `with_*` builders.
///
/// ```
/// use spectral_design::safety::SafetyFilter;
/// let f = SafetyFilter::new(0.2, 2).unwrap().with_max_speed(0.5).unwrap();
/// // Two robots 0.3 apart asked to run into each other at full speed are slowed down.
/// let x = [0.0, 0.0, 0.3, 0.0];
/// let u = f.filter(&x, &[1.0, 0.0, -1.0, 0.0]).unwrap();
/// assert!(u[0] - u[2] < 1.0 && u[0].abs() <= 0.5 + 1e-7);
/// assert!(SafetyFilter::new(0.0, 2).is_err());
/// ```
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SafetyFilter {
    /// Safety radius `r` (Euclidean): no two robots come closer.
    pub radius: f64,
    /// Barrier gain `γ` (the Robotarium's default is 100).
    pub gain: f64,
    /// Per-robot speed limit `v_max` (Euclidean norm of each robot's velocity).
    pub max_speed: f64,
    /// Iteration limit of each QP (Clarabel's default, 200).
    pub max_iterations: u32,
    #[serde(skip)]
    dim: usize,
}

/// The default barrier gain `γ`, the Robotarium's.
pub const DEFAULT_GAIN: f64 = 100.0;
/// The default per-robot speed limit.
pub const DEFAULT_MAX_SPEED: f64 = 1.0;

impl SafetyFilter {
    /// A filter with radius `r > 0` for robots in `dim` dimensions, with the default gain
    /// and speed limit.
    pub fn new(radius: f64, dim: usize) -> Result<SafetyFilter, SafetyError> {
        if !(radius.is_finite() && radius > 0.0) {
            return Err(SafetyError::Setting(format!(
                "the safety radius must be a finite number > 0, got {radius}"
            )));
        }
        if !(1..=3).contains(&dim) {
            return Err(SafetyError::Setting(format!(
                "dim must be 1, 2 or 3, got {dim}"
            )));
        }
        Ok(SafetyFilter {
            radius,
            gain: DEFAULT_GAIN,
            max_speed: DEFAULT_MAX_SPEED,
            max_iterations: 200,
            dim,
        })
    }

    /// The barrier gain `γ > 0`.
    pub fn with_gain(mut self, gain: f64) -> Result<SafetyFilter, SafetyError> {
        if !(gain.is_finite() && gain > 0.0) {
            return Err(SafetyError::Setting(format!(
                "the safety gain must be a finite number > 0, got {gain}"
            )));
        }
        self.gain = gain;
        Ok(self)
    }

    /// The per-robot speed limit `v_max > 0`.
    pub fn with_max_speed(mut self, speed: f64) -> Result<SafetyFilter, SafetyError> {
        if !(speed.is_finite() && speed > 0.0) {
            return Err(SafetyError::Setting(format!(
                "the speed limit must be a finite number > 0, got {speed}"
            )));
        }
        self.max_speed = speed;
        Ok(self)
    }

    /// The iteration limit `≥ 1` of each QP. A QP that hits it is a failure, and the
    /// robots stop.
    ///
    /// ```
    /// use spectral_design::safety::SafetyFilter;
    /// let f = SafetyFilter::new(0.2, 1).unwrap().with_max_iterations(1).unwrap();
    /// // Too few iterations to solve a QP that binds: reported, not guessed.
    /// assert!(f.filter(&[0.0, 0.3], &[0.5, -0.5]).is_err());
    /// assert!(SafetyFilter::new(0.2, 1).unwrap().with_max_iterations(0).is_err());
    /// ```
    pub fn with_max_iterations(mut self, iterations: u32) -> Result<SafetyFilter, SafetyError> {
        if iterations == 0 {
            return Err(SafetyError::Setting(
                "the QP iteration limit must be at least 1".into(),
            ));
        }
        self.max_iterations = iterations;
        Ok(self)
    }

    /// The dimension of the robots' positions.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The closest pair of robots closer than the radius, if any.
    pub fn violation(&self, x: &[f64]) -> Option<SafetyError> {
        let (distance, i, j) = min_euclidean_distance(x, self.dim);
        (distance < self.radius).then_some(SafetyError::Unsafe {
            i,
            j,
            distance,
            radius: self.radius,
        })
    }

    /// The safe velocities closest to `u_hat` at stacked positions `x`.
    ///
    /// When `u_hat` already satisfies every constraint it is returned unchanged (it is the
    /// QP's minimiser), and no QP is solved.
    pub fn filter(&self, x: &[f64], u_hat: &[f64]) -> Result<Vec<f64>, SafetyError> {
        self.filter_counted(x, u_hat).map(|(u, _)| u)
    }

    /// As [`SafetyFilter::filter`], also saying whether a QP was solved.
    pub fn filter_counted(
        &self,
        x: &[f64],
        u_hat: &[f64],
    ) -> Result<(Vec<f64>, bool), SafetyError> {
        let d = self.dim;
        let n = x.len() / d;
        let r2 = self.radius * self.radius;
        let v = self.max_speed;
        // Rows of the pair constraints −2 x_ijᵀ(u_i − u_j) ≤ γ h³. With ‖u_i‖ ≤ v a pair
        // can bind only if γh³ < 4v‖x_ij‖ (Cauchy–Schwarz), so the others are dropped:
        // the filtered velocity is the same, and the QP stays small for spread formations.
        // The same pass finds the closest pair, for the safety check.
        let mut pairs: Vec<(usize, usize, [f64; 3], f64)> = Vec::new();
        let mut closest = (f64::INFINITY, 0, 1);
        let mut satisfied = u_hat
            .chunks(d)
            .all(|ui| ui.iter().map(|c| c * c).sum::<f64>().sqrt() <= v);
        for i in 0..n {
            for j in (i + 1)..n {
                let mut xij = [0.0; 3];
                for k in 0..d {
                    xij[k] = x[i * d + k] - x[j * d + k];
                }
                let dist2: f64 = xij.iter().map(|c| c * c).sum();
                if dist2 < closest.0 {
                    closest = (dist2, i, j);
                }
                let h = dist2 - r2;
                let bound = self.gain * h * h * h;
                if bound >= 4.0 * v * dist2.sqrt() {
                    continue;
                }
                let lhs: f64 = (0..d)
                    .map(|k| -2.0 * xij[k] * (u_hat[i * d + k] - u_hat[j * d + k]))
                    .sum();
                satisfied &= lhs <= bound;
                pairs.push((i, j, xij, bound));
            }
        }
        if closest.0 < r2 {
            return Err(SafetyError::Unsafe {
                i: closest.1,
                j: closest.2,
                distance: closest.0.sqrt(),
                radius: self.radius,
            });
        }
        if satisfied {
            return Ok((u_hat.to_vec(), false));
        }
        let dim = n * d;
        let (mut rows, mut cols, mut vals, mut b) =
            (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        for (m, (i, j, xij, bound)) in pairs.iter().enumerate() {
            for (k, c) in xij[..d].iter().enumerate() {
                rows.push(m);
                cols.push(i * d + k);
                vals.push(-2.0 * c);
                rows.push(m);
                cols.push(j * d + k);
                vals.push(2.0 * c);
            }
            b.push(*bound);
        }
        // Speed limits as second-order cones: s = (v, u_i) = b − A u.
        let mut m = pairs.len();
        let mut cones: Vec<SupportedConeT<f64>> = vec![NonnegativeConeT(pairs.len())];
        for i in 0..n {
            b.push(v);
            m += 1;
            for k in 0..d {
                rows.push(m);
                cols.push(i * d + k);
                vals.push(-1.0);
                b.push(0.0);
                m += 1;
            }
            cones.push(SecondOrderConeT(d + 1));
        }
        let a = CscMatrix::new_from_triplets(m, dim, rows, cols, vals);
        let p = CscMatrix::identity(dim);
        let q: Vec<f64> = u_hat.iter().map(|u| -u).collect();
        let mut solver = DefaultSolver::new(&p, &q, &a, &b, &cones, settings(self.max_iterations))
            .map_err(|e| SafetyError::Solver(format!("{e:?}")))?;
        solver.solve();
        match solver.solution.status {
            SolverStatus::Solved | SolverStatus::AlmostSolved => {
                Ok((solver.solution.x.clone(), true))
            }
            status => Err(SafetyError::Solver(format!("{status:?}"))),
        }
    }
}

fn settings(max_iterations: u32) -> DefaultSettings<f64> {
    // Iterative refinement of the KKT solves costs a third of the time of these small
    // QPs and is not needed: a `Solved` status is judged on the true residuals anyway.
    DefaultSettingsBuilder::default()
        .verbose(false)
        .iterative_refinement_enable(false)
        .max_iter(max_iterations)
        .build()
        .expect("valid settings")
}

/// The smallest Euclidean distance between two robots of stacked positions `x`, with the
/// pair.
pub fn min_euclidean_distance(x: &[f64], dim: usize) -> (f64, usize, usize) {
    crate::network::min_pair_distance(x, dim, crate::network::Metric::L2)
}

/// What the filter did during one motion.
#[derive(Debug, Clone, Serialize)]
pub struct SafetyReport {
    /// The filter's parameters.
    pub filter: SafetyFilter,
    /// Smallest Euclidean distance between two robots along the recorded path.
    pub min_euclidean_distance: f64,
    /// Velocity evaluations at which the filter changed the controller's velocity (a QP
    /// was solved).
    pub qp_solves: u64,
    /// Velocity evaluations the filter passed unchanged.
    pub passed_unchanged: u64,
    /// The failure that stopped the robots, if any.
    pub failure: Option<String>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unconstrained_velocity_passes_unchanged() {
        let f = SafetyFilter::new(0.1, 2).unwrap();
        let x = [0.0, 0.0, 1.0, 0.0];
        let u = [0.1, 0.2, -0.1, 0.3];
        assert_eq!(f.filter_counted(&x, &u).unwrap(), (u.to_vec(), false));
    }

    #[test]
    fn speed_limit_projects_onto_the_ball() {
        let f = SafetyFilter::new(0.1, 2)
            .unwrap()
            .with_max_speed(0.5)
            .unwrap();
        let x = [0.0, 0.0, 5.0, 0.0];
        let u = f.filter(&x, &[3.0, 4.0, 0.0, 0.0]).unwrap();
        assert!(
            (u[0] - 0.3).abs() < 1e-6 && (u[1] - 0.4).abs() < 1e-6,
            "{u:?}"
        );
    }

    #[test]
    fn head_on_pair_is_slowed_to_the_barrier_rate() {
        let f = SafetyFilter::new(0.2, 1).unwrap();
        let x = [0.0, 0.3];
        let u = f.filter(&x, &[0.5, -0.5]).unwrap();
        let h: f64 = 0.09 - 0.04;
        // 2(x_0 − x_1)(u_0 − u_1) ≥ −γh³ holds with equality at the optimum.
        let lhs = 2.0 * (x[0] - x[1]) * (u[0] - u[1]);
        assert!((lhs + 100.0 * h.powi(3)).abs() < 1e-6, "{lhs}");
        assert!((u[0] + u[1]).abs() < 1e-7);
    }

    #[test]
    fn robots_closer_than_the_radius_are_reported() {
        let f = SafetyFilter::new(0.5, 2).unwrap();
        let e = f.filter(&[0.0, 0.0, 0.3, 0.0], &[0.0; 4]).unwrap_err();
        assert!(matches!(e, SafetyError::Unsafe { i: 0, j: 1, .. }), "{e}");
    }
}
