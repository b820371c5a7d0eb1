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
    NonnegativeConeT, SecondOrderConeT, SolverStatus, SupportedConeT, ZeroConeT,
};
use serde::Serialize;
use thiserror::Error;

use nalgebra::DMatrix;

use crate::model::error::{ModelError, SettingError};
use crate::model::qp;
use crate::model::target::Workspace;

/// How far (relative to the workspace's scale) the safety filter lets robots be outside
/// the workspace it keeps them in: the tolerance to which designs meet their constraints
/// ([`crate::design::optimizer::FEASIBILITY_TOLERANCE`]), so that a goal the designer placed on a
/// face can be reached. The filter's QP, solved to about `1e-10` and pulling robots back
/// at the rate `γ`, keeps a continuous motion inside the box grown by that; an integrated
/// one may end a step slightly beyond it ([`workspace_limit`]).
pub const WORKSPACE_TOLERANCE: f64 = crate::design::optimizer::FEASIBILITY_TOLERANCE;

/// How far outside the workspace `w` a robot may be on a filtered path and still count as
/// inside: twice [`WORKSPACE_TOLERANCE`] at the box's scale. The filter keeps the box grown
/// by once that, and an integrated step may end beyond the grown box by its own error
/// (2.4·10⁻⁹ against the grown box's 2.1·10⁻⁹ on `grid9-spaced`'s flow); a step that goes
/// further is rejected. Reports judge every path, filtered or not, by this limit, so that
/// what the motion accepted is not reported as leaving the box.
pub fn workspace_limit(w: &Workspace) -> f64 {
    2.0 * grown_by(w)
}

/// How far the filter grows the workspace it keeps: [`WORKSPACE_TOLERANCE`] at its scale.
fn grown_by(w: &Workspace) -> f64 {
    WORKSPACE_TOLERANCE * (1.0 + w.scale())
}

/// Why the filter gave no velocity.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum SafetyError {
    /// A setting is out of range.
    #[error(transparent)]
    Setting(#[from] SettingError),
    /// The robots' dimension is not 1, 2 or 3.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// Two robots are already closer than the safety radius: no filter can make that safe.
    #[error("robots {i} and {j} are {distance} apart, closer than the safety radius {radius}")]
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
    /// A robot is outside the workspace the filter keeps the robots in.
    #[error("robot {robot} is {distance:.3e} outside the workspace (coordinate {coordinate})")]
    OutsideWorkspace {
        /// The robot (0-based).
        robot: usize,
        /// The coordinate that is out of bounds (0-based).
        coordinate: usize,
        /// How far outside the box it is.
        distance: f64,
    },
    /// Clarabel did not solve the QP: it ended with this status.
    #[error("the safety QP was not solved (Clarabel status {0:?})")]
    Unsolved(SolverStatus),
    /// A row a controller passed ([`SafetyFilter::filter_keeping`]) does not fit: its
    /// vectors are not one entry per stacked coordinate, or its bound is negative or not
    /// finite (`u = 0` must meet every row, or the QP could be infeasible).
    #[error("row {row} of the controller's constraints: {problem}")]
    InvalidRow {
        /// The row (0-based).
        row: usize,
        /// What is wrong with it.
        problem: String,
    },
    /// Clarabel refused the QP's data.
    #[error("the safety QP could not be set up")]
    Setup(#[source] clarabel::solver::SolverError),
}

/// The filter's parameters, validated by its constructor and `with_*` builders.
///
/// ```
/// use spectral_design::control::safety::SafetyFilter;
/// let f = SafetyFilter::new(0.2, 2).unwrap().with_max_speed(0.5).unwrap();
/// // Two robots 0.21 apart asked to run into each other at full speed are slowed down
/// // to the barrier's rate: 2·0.21·(u₀ − u₁) ≤ γr²(h/r²)³ = 0.0043.
/// let x = [0.0, 0.0, 0.21, 0.0];
/// let u = f.filter(&x, &[1.0, 0.0, -1.0, 0.0]).unwrap();
/// assert!(u[0] - u[2] < 0.011 && u[0].abs() <= 0.5 + 1e-7);
/// assert!(SafetyFilter::new(0.0, 2).is_err());
/// ```
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SafetyFilter {
    /// Safety radius `r` (Euclidean): no two robots come closer.
    pub radius: f64,
    /// Barrier gain `γ`, a rate in 1/time: pairs obey `ḣ ≥ −γr²(h/r²)³`, faces `ḣ ≥ −γh`
    /// (the Robotarium's default is 100).
    pub gain: f64,
    /// Per-robot speed limit `v_max` (Euclidean norm of each robot's velocity).
    pub max_speed: f64,
    /// Iteration limit of each QP (Clarabel's default, 200).
    pub max_iterations: u32,
    /// The box the robots are kept in, if any (the target's workspace).
    pub workspace: Option<Workspace>,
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
        SettingError::positive("the safety radius", radius)?;
        if !(1..=3).contains(&dim) {
            return Err(ModelError::Dimension(dim).into());
        }
        Ok(SafetyFilter {
            radius,
            gain: DEFAULT_GAIN,
            max_speed: DEFAULT_MAX_SPEED,
            max_iterations: 200,
            workspace: None,
            dim,
        })
    }

    /// Keep the robots in a box as well: each face `x_ik ≥ min_k` is the barrier
    /// `h = x_ik − min_k` with the linear rate `ḣ ≥ −γh` (and likewise for `max_k`), so a
    /// robot inside stays inside. The rate is linear, not cubic as for pairs, so that a
    /// go-to-goal motion towards a goal on a face (`u = k(g − x)`, `k ≤ γ`) is never
    /// slowed: designs often put robots exactly on the workspace's boundary.
    ///
    /// ```
    /// use spectral_design::{control::safety::SafetyFilter, Workspace};
    /// let w = Workspace::new(vec![0.0], vec![1.0]).unwrap();
    /// let f = SafetyFilter::new(0.1, 1).unwrap().with_workspace(w).unwrap();
    /// // A robot 0.001 from the lower face asked to leave at speed 1 is slowed to γh = 0.1.
    /// let u = f.filter(&[0.001, 0.5], &[-1.0, 0.0]).unwrap();
    /// assert!((u[0] + 0.1).abs() < 1e-6);
    /// ```
    pub fn with_workspace(mut self, workspace: Workspace) -> Result<SafetyFilter, SafetyError> {
        if workspace.min.len() != self.dim {
            return Err(SettingError::Dimension {
                what: "the workspace",
                got: workspace.min.len(),
                expected: self.dim,
            }
            .into());
        }
        self.workspace = Some(workspace);
        Ok(self)
    }

    /// [`SafetyFilter::with_workspace`] when there is a workspace, the filter unchanged
    /// otherwise: `flow --safety-radius` and the Python `flow(safety_radius=)` keep the
    /// target's box, if it has one.
    pub fn within(self, workspace: Option<&Workspace>) -> Result<SafetyFilter, SafetyError> {
        match workspace {
            Some(w) => self.with_workspace(w.clone()),
            None => Ok(self),
        }
    }

    /// The barrier gain `γ > 0`.
    pub fn with_gain(mut self, gain: f64) -> Result<SafetyFilter, SafetyError> {
        self.gain = SettingError::positive("the safety gain", gain)?;
        Ok(self)
    }

    /// The per-robot speed limit `v_max > 0`.
    pub fn with_max_speed(mut self, speed: f64) -> Result<SafetyFilter, SafetyError> {
        self.max_speed = SettingError::positive("the speed limit", speed)?;
        Ok(self)
    }

    /// The iteration limit `≥ 1` of each QP. A QP that hits it is a failure, and the
    /// robots stop.
    ///
    /// ```
    /// use spectral_design::control::safety::SafetyFilter;
    /// let f = SafetyFilter::new(0.2, 1).unwrap().with_max_iterations(1).unwrap();
    /// // Too few iterations to solve a QP that binds: reported, not guessed.
    /// assert!(f.filter(&[0.0, 0.21], &[0.5, -0.5]).is_err());
    /// assert!(SafetyFilter::new(0.2, 1).unwrap().with_max_iterations(0).is_err());
    /// ```
    pub fn with_max_iterations(mut self, iterations: u32) -> Result<SafetyFilter, SafetyError> {
        SettingError::at_least("the QP iteration limit", iterations as usize, 1)?;
        self.max_iterations = iterations;
        Ok(self)
    }

    /// The dimension of the robots' positions.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// The closest pair of robots closer than the radius, or else the robot furthest
    /// outside the workspace, if any.
    pub fn violation(&self, x: &[f64]) -> Option<SafetyError> {
        let (distance, i, j) = min_euclidean_distance(x, self.dim);
        if distance < self.radius {
            return Some(SafetyError::Unsafe {
                i,
                j,
                distance,
                radius: self.radius,
            });
        }
        let w = self.workspace.as_ref()?;
        let (k, distance) = w.furthest_outside(x);
        (distance > w.slack()).then(|| SafetyError::OutsideWorkspace {
            robot: k / self.dim,
            coordinate: k % self.dim,
            distance,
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
        self.filter_keeping(x, u_hat, &[])
    }

    /// As [`SafetyFilter::filter_counted`], with the controller's own rows `keep` in the
    /// QP besides the filter's: half-spaces of velocities that keep a set the controller
    /// needs invariant (the gradient flow keeps its barrier's set `F` so). Each must hold
    /// at `u = 0` (a non-negative bound), so that the QP stays feasible.
    pub fn filter_keeping(
        &self,
        x: &[f64],
        u_hat: &[f64],
        keep: &[HalfSpace],
    ) -> Result<(Vec<f64>, bool), SafetyError> {
        check_rows(keep, x.len())?;
        let rows = self.rows(x, u_hat, keep, None)?;
        if rows.satisfied {
            return Ok((u_hat.to_vec(), false));
        }
        Ok((self.solve(&rows, x.len(), u_hat, None)?, true))
    }

    /// The velocity to hold over a step of length `tau` from `x`: the filter's QP with the
    /// controller's `curvature` over the step and rows that keep the radius, the
    /// workspace and `keep` for the whole step, not just at its start,
    ///
    /// ```text
    /// min ½uᵀ(I + τH₊)u − ûᵀu  subject to  −2x_ijᵀ(u_i − u_j) ≤ min(b(h_ij), h_ij/τ),
    ///                                       faces s·u_k ≤ min(γh, h/τ),  ‖u_i‖ ≤ v_max.
    /// ```
    ///
    /// Its KKT conditions are those of implicit Euler on the filtered flow,
    /// `u = Π(û(x + τu))`, with `û` linearized at `x`, and `b(h) = γr²(h/r²)³`
    /// ([`SafetyFilter::pair_rate`]); at `τ = 0` it is
    /// [`SafetyFilter::filter_keeping`]. Along the step `h_ij` falls by at most
    /// `τ'·min(b(h), h/τ) ≤ h` at time `τ' ≤ τ` (the square of `τ'(u_i − u_j)` only adds),
    /// so no pair comes closer than `r` on the whole segment (docs/safety.md, "Steps that
    /// hold a velocity"). `keep`'s bounds are the caller's, for the step.
    ///
    /// Pairs further apart than `r + 4sτ` cannot bind when no robot moves faster than `s`;
    /// `s` starts at `speed_hint` and is raised (to at most `v_max`) until the solution
    /// moves no robot faster. Returns the velocity and whether a QP was solved (`false`:
    /// the unconstrained step `(I + τH₊)⁻¹û` met every row).
    #[allow(clippy::too_many_arguments)]
    pub fn step_keeping(
        &self,
        x: &[f64],
        u_hat: &[f64],
        curvature: &Curvature,
        tau: f64,
        keep: &[HalfSpace],
        speed_hint: f64,
    ) -> Result<(Vec<f64>, bool), SafetyError> {
        check_rows(keep, x.len())?;
        SettingError::positive("the step", tau)?;
        let d = self.dim;
        let v = self.max_speed;
        let free = curvature.free_step(u_hat, tau);
        let mut speed = if speed_hint.is_finite() && speed_hint > 0.0 {
            speed_hint.min(v)
        } else {
            v
        };
        loop {
            let held = Held { tau, speed };
            let rows = self.rows(x, &free, keep, Some(held))?;
            let (u, solved) = if rows.satisfied {
                (free.clone(), false)
            } else {
                let step = Some((curvature, tau, free.as_slice()));
                (self.solve(&rows, x.len(), u_hat, step)?, true)
            };
            let top = u.chunks(d).fold(0.0f64, |t, ui| t.max(dot(ui, ui).sqrt()));
            if top <= speed || speed >= v {
                return Ok((u, solved));
            }
            speed = (2.0 * top).min(v);
        }
    }

    /// The rate a pair's `h = ‖x_ij‖² − r²` may fall at, `ḣ ≥ −γ r² (h/r²)³`: the
    /// Robotarium's cubic barrier `γh³` with `h` in units of `r²`. In absolute units the
    /// rate depends on the unit of length (it scales as `α⁶` where the velocities scale as
    /// `α`), and at radii of 10⁻² robots a few percent beyond the radius could approach
    /// at 10⁻⁷ and never reached their goals. In units of `r²` the filter is the same at
    /// every scale, and `γ` is a rate in 1/time, as for the faces (docs/safety.md, "The
    /// barrier in units of `r²`"). At `r = 1` it is `γh³`.
    ///
    /// ```
    /// use spectral_design::control::safety::SafetyFilter;
    /// let f = SafetyFilter::new(1.0, 2).unwrap();
    /// assert!((f.pair_rate(0.5) - 100.0 * 0.125).abs() < 1e-12);
    /// // Every length times 10: h times 100, and the rate (a length² per time) too.
    /// let g = SafetyFilter::new(10.0, 2).unwrap();
    /// assert!((g.pair_rate(50.0) - 100.0 * f.pair_rate(0.5)).abs() < 1e-9);
    /// ```
    pub fn pair_rate(&self, h: f64) -> f64 {
        let r2 = self.radius * self.radius;
        self.gain * r2 * (h / r2).powi(3)
    }

    /// `d/dh` of [`SafetyFilter::pair_rate`].
    fn pair_rate_slope(&self, h: f64) -> f64 {
        let r2 = self.radius * self.radius;
        3.0 * self.gain * (h / r2).powi(2)
    }

    /// The distance `D` beyond which a pair's constraint cannot bind: the root beyond `r`
    /// of `γr²((D² − r²)/r²)³ = 4 v D`. Both robots move at most `v`, so `|ḣ| ≤ 4 v D`, and
    /// a pair whose allowed rate ([`SafetyFilter::pair_rate`]) exceeds that is never the
    /// one that stops a velocity.
    /// Only pairs closer than `D` are looked up ([`for_each_pair_within`]).
    ///
    /// [`for_each_pair_within`]: crate::model::neighbours::for_each_pair_within
    pub fn binding_distance(&self) -> f64 {
        let (r, v) = (self.radius, self.max_speed);
        let f = |dd: f64| self.pair_rate(dd * dd - r * r) - 4.0 * v * dd;
        // f(r) < 0, f decreases and then increases without bound: one root beyond r.
        let mut hi = 2.0 * r;
        while f(hi) < 0.0 {
            hi *= 2.0;
            if !hi.is_finite() {
                return f64::INFINITY;
            }
        }
        let mut lo = r;
        for _ in 0..100 {
            let mid = 0.5 * (lo + hi);
            if f(mid) < 0.0 { lo = mid } else { hi = mid }
        }
        // A little beyond the root, so rounding never drops a pair at the limit.
        hi * (1.0 + 1e-9)
    }

    /// The constraint rows at `x` that can bind, and whether `u_hat` satisfies them all:
    /// the instantaneous filter's, or with `held` those of a velocity held over a step
    /// ([`SafetyFilter::step_keeping`]).
    fn rows<'k>(
        &self,
        x: &[f64],
        u_hat: &[f64],
        keep: &'k [HalfSpace],
        held: Option<Held>,
    ) -> Result<Rows<'k>, SafetyError> {
        let d = self.dim;
        let n = x.len() / d;
        let r2 = self.radius * self.radius;
        let v = self.max_speed;
        // Over a step the rates are capped at h/τ, which the robots' positions must not
        // overrun, and the pairs that can bind are those within r + 4sτ as well.
        let (reach_speed, lookup) = match held {
            None => (v, self.binding_distance()),
            Some(Held { tau, speed }) => (
                speed,
                self.binding_distance().max(self.radius + 4.0 * speed * tau),
            ),
        };
        let capped = |bound: f64, h: f64| match held {
            Some(Held { tau, .. }) if h > 0.0 => bound.min(h / tau),
            _ => bound,
        };
        // Rows of the pair constraints −2 x_ijᵀ(u_i − u_j) ≤ γr²(h/r²)³. With ‖u_i‖ ≤ v a
        // pair can bind only if that rate is below 4v‖x_ij‖ (Cauchy–Schwarz), so the others
        // are dropped:
        // the filtered velocity is the same, and the QP stays small for spread formations.
        // The same pass finds the closest pair, for the safety check: a pair closer than
        // the radius is always within the binding distance, so it is always visited.
        let mut pairs: Vec<PairRow> = Vec::new();
        let mut closest = (f64::INFINITY, 0, 1);
        let mut satisfied = u_hat
            .chunks(d)
            .all(|ui| ui.iter().map(|c| c * c).sum::<f64>().sqrt() <= v);
        crate::model::neighbours::for_each_pair_within(x, d, lookup, |i, j| {
            let mut xij = [0.0; 3];
            for k in 0..d {
                xij[k] = x[i * d + k] - x[j * d + k];
            }
            let dist2: f64 = xij.iter().map(|c| c * c).sum();
            if dist2 < closest.0 {
                closest = (dist2, i, j);
            }
            let h = dist2 - r2;
            let bound = capped(self.pair_rate(h), h);
            if bound >= 4.0 * reach_speed * dist2.sqrt() {
                return;
            }
            let lhs: f64 = (0..d)
                .map(|k| -2.0 * xij[k] * (u_hat[i * d + k] - u_hat[j * d + k]))
                .sum();
            satisfied &= lhs <= bound;
            pairs.push(PairRow {
                i,
                j,
                xij,
                h,
                bound,
            });
        });
        if closest.0 < r2 {
            return Err(SafetyError::Unsafe {
                i: closest.1,
                j: closest.2,
                distance: closest.0.sqrt(),
                radius: self.radius,
            });
        }
        // Box faces as rows `s·u_ik ≤ γ h` (s = −1 for the lower face, +1 for the upper):
        // with |u_ik| ≤ v a face can bind only if γh < v. A robot slightly outside (h < 0,
        // left there by the QP's own rounding) gets a row asking for the inward speed γ|h|,
        // which brings it back; one too far out for the speed limit to do that is refused.
        let mut faces: Vec<FaceRow> = Vec::new();
        if let Some(w) = &self.workspace {
            // The box is grown by the tolerance to which designs meet it, so that a goal
            // the designer placed on a face, up to its rounding, can be reached.
            let grown = grown_by(w);
            let (lo, hi) = (
                w.min.iter().map(|v| v - grown).collect::<Vec<f64>>(),
                w.max.iter().map(|v| v + grown).collect::<Vec<f64>>(),
            );
            for i in 0..n {
                let mut needed = 0.0;
                for k in i * d..(i + 1) * d {
                    let out = (lo[k % d] - x[k]).max(x[k] - hi[k % d]).max(0.0);
                    needed += (self.gain * out).powi(2);
                }
                if needed.sqrt() >= v {
                    let (k, distance) = w.furthest_outside(&x[i * d..(i + 1) * d]);
                    return Err(SafetyError::OutsideWorkspace {
                        robot: i,
                        coordinate: k,
                        distance,
                    });
                }
            }
            for (k, &xk) in x.iter().enumerate() {
                for (sign, h) in [(-1.0, xk - lo[k % d]), (1.0, hi[k % d] - xk)] {
                    // A negative h (a robot a little outside) keeps its push γ|h| back.
                    let bound = capped(self.gain * h, h);
                    if bound < reach_speed {
                        satisfied &= sign * u_hat[k] <= bound;
                        faces.push(FaceRow { k, sign, bound });
                    }
                }
            }
        }
        for row in keep {
            let lhs = dot(&row.normal, u_hat);
            satisfied &= if row.equality {
                lhs == 0.0
            } else {
                lhs <= row.bound
            };
        }
        Ok(Rows {
            pairs,
            faces,
            keep,
            satisfied,
        })
    }

    /// The QP over `rows`, for `nd` stacked velocity coordinates.
    ///
    /// The QP is solved for `u/σ` with `σ = ‖û‖_∞`, or the speed limit where `û` asks
    /// for more: the interior-point method's tolerances are absolute (about `1e-8`), and a
    /// robot asking for `10⁻⁵` would otherwise get a velocity that is "optimal" to `1e-8`
    /// in a cost of size `10⁻¹⁰`, i.e. any velocity near zero; a speed limit far below
    /// `‖û‖_∞` would be a cone drowned in the same tolerance.
    ///
    /// With `step = (curvature, τ, u_free)` it is the QP of a step held over `τ`
    /// ([`SafetyFilter::step_keeping`]): `P = I + τH₊`, and `u_free = P⁻¹û` sets the scale.
    fn solve(
        &self,
        rows: &Rows,
        nd: usize,
        u_hat: &[f64],
        step: Option<(&Curvature, f64, &[f64])>,
    ) -> Result<Vec<f64>, SafetyError> {
        let d = self.dim;
        let n = nd / d;
        // The inward speeds that faces with a negative bound demand (a robot a little
        // outside the box).
        let (asked, push) = scale(rows, step.map_or(u_hat, |s| s.2));
        // Where û asks for more than the speed limit the solution's scale is the limit:
        // with σ = ‖û‖_∞ a limit of 10⁻⁹ against û of 1 became a cone of radius 10⁻⁹,
        // below the solver's tolerance, and the robots ran at 3.4 times it (40 robots
        // asking for 10³ under a limit of 10⁻³: 1.6% over). The cost, ½σ²‖w‖² − σûᵀw in
        // w = u/σ, is divided by σ‖û‖_∞: P scaled by κ = σ/‖û‖_∞ ≤ 1 and q = −û/‖û‖_∞,
        // as a linear term a billion times P's made Clarabel report dual infeasibility.
        let sigma = asked.min(self.max_speed.max(push));
        let kappa = sigma / asked;
        let v = self.max_speed / sigma;
        let norm = |w: &[f64]| dot(w, w).sqrt();
        // With w a feasible velocity (0 at a safe formation, the push back inside
        // otherwise) the optimum is within ‖û − w‖ of û, so ‖u*‖ ≤ 2(‖û‖ + ‖w‖) and a row
        // a·u ≤ b with b beyond ‖a‖ times that (or a speed limit beyond it) cannot bind.
        // Dropping them keeps the scaled QP well conditioned when the robots barely move.
        // Over a step the distance is P's: ‖u* − u_free‖ ≤ ‖u* − u_free‖_P ≤
        // ‖w − u_free‖_P ≤ √(ûᵀu_free) + √λ_max(P)·‖w‖, as P ⪰ I.
        let reach = match step {
            None => 2.0 * (norm(u_hat) + push),
            Some((c, tau, free)) => {
                2.0 * (norm(free)
                    + dot(u_hat, free).max(0.0).sqrt()
                    + (1.0 + (1.0 + tau * c.largest()).sqrt()) * push)
            }
        };
        // Under the speed limits, which the QP carries where they can bind, a unit row
        // over k robots' coordinates has |a·u| ≤ √k·v as well: a row whose bound is
        // beyond it cannot bind. Dropping it matters most under a tight limit, where the
        // scaled bounds b/σ of the barrier's rows reached 10⁹ beside a cone of radius 1.
        let limited = self.max_speed < reach;
        let reach_over = |robots: f64| {
            if limited {
                reach.min(robots.sqrt() * self.max_speed)
            } else {
                reach
            }
        };
        let keep = |bound: f64, norm: f64, robots: f64| bound < norm * reach_over(robots);
        let (mut ri, mut ci, mut vals, mut b) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
        let mut m = 0;
        for p in &rows.pairs {
            let norm =
                2.0 * std::f64::consts::SQRT_2 * p.xij.iter().map(|c| c * c).sum::<f64>().sqrt();
            if !keep(p.bound, norm, 2.0) {
                continue;
            }
            // Normalised, as the other rows are, so that the scaled QP is the same at
            // every unit of length (the row scales as the length, its bound as its square).
            for (k, c) in p.xij[..d].iter().enumerate() {
                ri.push(m);
                ci.push(p.i * d + k);
                vals.push(-2.0 * c / norm);
                ri.push(m);
                ci.push(p.j * d + k);
                vals.push(2.0 * c / norm);
            }
            b.push(p.bound / norm / sigma);
            m += 1;
        }
        for f in &rows.faces {
            if !keep(f.bound, 1.0, 1.0) {
                continue;
            }
            ri.push(m);
            ci.push(f.k);
            vals.push(f.sign);
            b.push(f.bound / sigma);
            m += 1;
        }
        for row in rows.keep.iter().filter(|row| !row.equality) {
            // Normalised, as the pair and face rows are: the caller's normals can be of
            // any size (a moment's gradient grows with n and k).
            let norm = dot(&row.normal, &row.normal).sqrt();
            if norm == 0.0 || !keep(row.bound, norm, n as f64) {
                continue;
            }
            push_unit_row(&row.normal, norm, m, (&mut ri, &mut ci, &mut vals));
            b.push(row.bound / norm / sigma);
            m += 1;
        }
        // Speed limits as second-order cones: s = (v, u_i) = b − A u.
        let mut cones: Vec<SupportedConeT<f64>> = Vec::new();
        if m > 0 {
            cones.push(NonnegativeConeT(m));
        }
        if limited {
            for i in 0..n {
                b.push(v);
                m += 1;
                for k in 0..d {
                    ri.push(m);
                    ci.push(i * d + k);
                    vals.push(-1.0);
                    b.push(0.0);
                    m += 1;
                }
                cones.push(SecondOrderConeT(d + 1));
            }
        }
        // The caller's equalities, normalised, and a step's stiff curvature as variables
        // z_j = v_jᵀu with the cost ½τλ_j z_j² ([`Curvature`]): rows z_j − v_jᵀu = 0,
        // all in one zero cone after the others.
        let mut zero_rows = 0;
        for row in rows.keep.iter().filter(|row| row.equality) {
            let norm = dot(&row.normal, &row.normal).sqrt();
            if norm == 0.0 {
                continue;
            }
            push_unit_row(&row.normal, norm, m, (&mut ri, &mut ci, &mut vals));
            b.push(0.0);
            m += 1;
            zero_rows += 1;
        }
        let mut diagonal = vec![kappa; nd];
        let mut q: Vec<f64> = u_hat.iter().map(|u| -u / asked).collect();
        if let Some((c, tau, _)) = step {
            let k = c.stiff(tau);
            zero_rows += k;
            for j in 0..k {
                for (r, &vr) in c.vectors.column(j).iter().enumerate() {
                    if vr != 0.0 {
                        ri.push(m);
                        ci.push(r);
                        vals.push(-vr);
                    }
                }
                ri.push(m);
                ci.push(nd + j);
                vals.push(1.0);
                b.push(0.0);
                m += 1;
                diagonal.push(kappa * tau * c.values[j]);
                q.push(0.0);
            }
        }
        if zero_rows > 0 {
            cones.push(ZeroConeT(zero_rows));
        }
        let columns = diagonal.len();
        let a = CscMatrix::new_from_triplets(m, columns, ri, ci, vals);
        let p = CscMatrix::new(
            columns,
            columns,
            (0..=columns).collect(),
            (0..columns).collect(),
            diagonal,
        );
        match qp::solve(
            &p,
            &q,
            &a,
            &b,
            &cones,
            qp::settings(Some(self.max_iterations)),
        ) {
            Ok(u) => Ok(u[..nd].iter().map(|u| u * sigma).collect()),
            Err(qp::Failure::Unsolved(status)) => Err(SafetyError::Unsolved(status)),
            Err(qp::Failure::Setup(e)) => Err(SafetyError::Setup(e)),
        }
    }

    /// The Jacobian `∂u/∂x` of the filtered velocity `u` at `x`, given the controller's
    /// velocity `u_hat` there and its Jacobian `j_hat`, from the constraints active at `u`.
    ///
    /// On a fixed active set `A u = b` the QP's solution is `u = P û + Aᵀ(AAᵀ)⁻¹ b` with
    /// `P = I − Aᵀ(AAᵀ)⁻¹A`, so `du = P dû + Aᵀ(AAᵀ)⁻¹(db − dA·u) − P dAᵀλ`, with `λ` the
    /// multipliers. A saturated speed limit `‖u_i‖ = v` is a row along `u_i` that holds the
    /// speed, and its cone's curvature weights robot `i`'s response by
    /// `1/(1 + μ_i/v)` (`μ_i` its multiplier; `v/‖û_i‖` for a robot held by its speed
    /// alone). This is what an implicit integrator needs as
    /// its Newton matrix: the controller's Jacobian alone would be stiff in the very
    /// directions the filter holds still, and finite differences of the filter straddle its
    /// kinks (a robot held `10⁻⁶` from a face). `None` when `x` is unsafe.
    pub fn jacobian(&self, x: &[f64], u_hat: &[f64], j_hat: &DMatrix<f64>) -> Option<DMatrix<f64>> {
        self.jacobian_keeping(x, u_hat, j_hat, &[])
    }

    /// As [`SafetyFilter::jacobian`], with the controller's rows `keep` in the QP
    /// ([`SafetyFilter::filter_keeping`]). An active row enters with its
    /// `bound_gradient`; the change of its normal with `x` is left out, as the Newton
    /// matrix need not be exact.
    pub fn jacobian_keeping(
        &self,
        x: &[f64],
        u_hat: &[f64],
        j_hat: &DMatrix<f64>,
        keep: &[HalfSpace],
    ) -> Option<DMatrix<f64>> {
        check_rows(keep, x.len()).ok()?;
        let rows = self.rows(x, u_hat, keep, None).ok()?;
        if rows.satisfied {
            return Some(j_hat.clone());
        }
        let u = self.solve(&rows, x.len(), u_hat, None).ok()?;
        Some(self.active_set_jacobian(&rows, &u, u_hat, j_hat))
    }

    fn active_set_jacobian(
        &self,
        rows: &Rows,
        u: &[f64],
        u_hat: &[f64],
        j_hat: &DMatrix<f64>,
    ) -> DMatrix<f64> {
        let d = self.dim;
        let nd = u.len();
        let n = nd / d;
        // Active: within 1e-6 of binding, relative to the row's size and to the QP's
        // scale σ. The QP is solved for u/σ to about 1e-8, so where the controller asks
        // for far more than the speed limit (σ = 7·10³ in a 200-robot flow) a saturated
        // speed or a binding row is met only to about 1e-8·σ. A test without σ missed
        // them, and left the unfiltered Jacobian in those directions.
        let (sigma, _) = scale(rows, u_hat);
        let tight = |lhs: f64, bound: f64| lhs >= bound - 1e-6 * (1.0 + bound.abs() + sigma);
        let speed = |w: &[f64], i: usize| {
            w[i * d..(i + 1) * d]
                .iter()
                .map(|c| c * c)
                .sum::<f64>()
                .sqrt()
        };
        // Active rows as (a, ∂b/∂x − ∂(a·u)/∂x) pairs, and the multiplier-weighted
        // derivative of Aᵀλ, assembled below once λ is known.
        let mut a_rows: Vec<Vec<f64>> = Vec::new();
        let mut rhs_rows: Vec<Vec<f64>> = Vec::new();
        let mut active_pairs: Vec<&PairRow> = Vec::new();
        for p in &rows.pairs {
            let (bi, bj) = (p.i * d, p.j * d);
            let mut a = vec![0.0; nd];
            let mut g = vec![0.0; nd];
            let mut lhs = 0.0;
            for k in 0..d {
                a[bi + k] = -2.0 * p.xij[k];
                a[bj + k] = 2.0 * p.xij[k];
                lhs += a[bi + k] * u[bi + k] + a[bj + k] * u[bj + k];
                // ∂b/∂x_i = 2 b'(h) x_ij, ∂(a·u)/∂x_i = −2(u_i − u_j); the negatives for j.
                let value =
                    2.0 * self.pair_rate_slope(p.h) * p.xij[k] + 2.0 * (u[bi + k] - u[bj + k]);
                g[bi + k] = value;
                g[bj + k] = -value;
            }
            if tight(lhs, p.bound) {
                a_rows.push(a);
                rhs_rows.push(g);
                active_pairs.push(p);
            }
        }
        for f in &rows.faces {
            if tight(f.sign * u[f.k], f.bound) {
                let mut a = vec![0.0; nd];
                a[f.k] = f.sign;
                let mut g = vec![0.0; nd];
                // b = γh with h = x_k − min (sign −1) or max − x_k (sign +1).
                g[f.k] = -f.sign * self.gain;
                a_rows.push(a);
                rhs_rows.push(g);
            }
        }
        for row in rows.keep {
            let norm = dot(&row.normal, &row.normal).sqrt();
            if norm > 0.0 && (row.equality || tight(dot(&row.normal, u) / norm, row.bound / norm)) {
                a_rows.push(row.normal.iter().map(|a| a / norm).collect());
                rhs_rows.push(row.bound_gradient.iter().map(|g| g / norm).collect());
            }
        }
        let mut saturated = Vec::new();
        for i in 0..n {
            let s = speed(u, i);
            if s >= self.max_speed - 1e-6 * (self.max_speed + sigma) && s > 0.0 {
                let mut a = vec![0.0; nd];
                for k in 0..d {
                    a[i * d + k] = u[i * d + k] / s;
                }
                a_rows.push(a);
                rhs_rows.push(vec![0.0; nd]);
                saturated.push(i);
            }
        }
        let m = a_rows.len();
        if m == 0 {
            return j_hat.clone();
        }
        let a = DMatrix::from_fn(m, nd, |r, c| a_rows[r][c]);
        let g = DMatrix::from_fn(m, nd, |r, c| rhs_rows[r][c]);
        // The multipliers: û − u = Aᵀν on the active set (the QP's stationarity, with a
        // saturated speed's row normal u_i/v carrying its cone's multiplier), so
        // ν = (AAᵀ)⁺A(û − u).
        let Some(pinv) =
            symmetric_pseudo_inverse(&crate::model::spectrum::product_transposed(&a, &a))
        else {
            return j_hat.clone();
        };
        let diff = nalgebra::DVector::from_iterator(nd, u_hat.iter().zip(u).map(|(p, q)| p - q));
        let nu = &pinv * (&a * diff);
        // A saturated robot's cone adds the curvature of ‖u_i‖ to the stationarity:
        // (1 + μ_i/v) du_i along its own coordinates. Its response is therefore weighted by
        // w_i = 1/(1 + μ_i/v) (for a robot held by its speed limit alone, v/‖û_i‖). Scaling
        // the rows afterwards instead was exact only for such a robot: with its neighbours'
        // pair rows active too, the Newton matrix was 50 times the filtered field's
        // derivative at 200 robots (robots asked for 7000 times their speed limit).
        let mut w = vec![1.0; nd];
        let first_speed_row = m - saturated.len();
        for (r, &i) in saturated.iter().enumerate() {
            let mu = nu[first_speed_row + r].max(0.0);
            w[i * d..(i + 1) * d].fill(1.0 / (1.0 + mu / self.max_speed));
        }
        // J − ∂(Aᵀν)/∂x for the pair rows (block i of Aᵀν holds −2ν x_ij, block j +2ν x_ij);
        // a speed row's turning normal is the curvature above.
        let mut base = j_hat.clone();
        for (row, p) in active_pairs.iter().enumerate() {
            let l = nu[row];
            for k in 0..d {
                let (ik, jk) = (p.i * d + k, p.j * d + k);
                base[(ik, ik)] += 2.0 * l;
                base[(ik, jk)] -= 2.0 * l;
                base[(jk, ik)] -= 2.0 * l;
                base[(jk, jk)] += 2.0 * l;
            }
        }
        // With W = diag(w) and R = J − ∂(Aᵀν)/∂x, the active-set response solves
        // W⁻¹du + Aᵀdν = R dx, A du = G dx:
        // du = W R − W Aᵀ(A W Aᵀ)⁺(A W R − G). Two products of m × nd by nd × nd (m active
        // rows, nd coordinates), and no nd × nd projector.
        for (mut row, &wk) in base.row_iter_mut().zip(&w) {
            row *= wk;
        }
        let mut aw = a.clone();
        for (mut column, &wk) in aw.column_iter_mut().zip(&w) {
            column *= wk;
        }
        // With no robot saturated W = I, and (AWAᵀ)⁺ is the (AAᵀ)⁺ above: not decomposed twice.
        let pinv_w = if saturated.is_empty() {
            pinv
        } else {
            let Some(p) =
                symmetric_pseudo_inverse(&crate::model::spectrum::product_transposed(&aw, &a))
            else {
                return j_hat.clone();
            };
            p
        };
        let correction = g - crate::model::spectrum::product(&a, &base);
        let wat_pinv = aw.transpose() * &pinv_w;
        base + crate::model::spectrum::product(&wat_pinv, &correction)
    }
}

/// `M⁺` of a symmetric positive semi-definite `M` from its eigendecomposition, with the
/// eigenvalues below `1e-12` of the largest taken as zero (weakly active rows can make
/// `AAᵀ` nearly singular). nalgebra's SVD did the same at 200 robots in a fifth of a
/// filtered flow's time. `None` for a zero or non-finite `M`.
fn symmetric_pseudo_inverse(m: &DMatrix<f64>) -> Option<DMatrix<f64>> {
    let spectrum = crate::model::spectrum::Spectrum::of(m);
    let top = spectrum.values.iter().fold(0.0f64, |t, v| t.max(v.abs()));
    if !(top.is_finite() && top > 0.0) {
        return None;
    }
    let inverse: Vec<f64> = spectrum
        .values
        .iter()
        .map(|&mu| if mu > 1e-12 * top { 1.0 / mu } else { 0.0 })
        .collect();
    Some(crate::model::spectrum::weighted_outer(
        &spectrum.vectors,
        &inverse,
    ))
}

/// The scale `σ` the QP is solved in (`u/σ`): the largest velocity asked for, or the
/// inward speed the faces with a negative bound demand (a robot a little outside the box),
/// and that speed.
fn scale(rows: &Rows, u_hat: &[f64]) -> (f64, f64) {
    let push: f64 = rows
        .faces
        .iter()
        .map(|f| f.bound.min(0.0).powi(2))
        .sum::<f64>()
        .sqrt();
    (
        u_hat.iter().fold(push, |a, u| a.max(u.abs())).max(1e-300),
        push,
    )
}

/// A velocity held over a step of length `tau`, with no robot faster than `speed`.
#[derive(Clone, Copy)]
struct Held {
    tau: f64,
    speed: f64,
}

/// The controller's curvature at a point, for a step that holds one velocity
/// ([`SafetyFilter::step_keeping`]): the positive part `H₊` of `H = −(J + Jᵀ)/2` with
/// `J = ∂û/∂x`. For the paper's gradient flow `H` is the Hessian of `f_s + b_s`.
///
/// Over a step of `τ` only the stiff part of `H₊`, its eigenvalues with `τλ >`
/// [`STIFF`], is taken implicitly. The rest is taken explicitly, as is the negative
/// curvature, which grows and is not stiff (`I + τH` would lose its definiteness, and
/// with it the QP). The paper's flow is stiff in few directions: along a 200-robot flow
/// one to three eigenvalues of 10⁴–10⁷ (the barrier's), the others below `1/τ`. So the
/// step's QP is the filter's with a handful of extra variables `z_j = v_jᵀu`, not a QP
/// with a dense `nd × nd` matrix, whose factorization took most of a step's time.
///
/// ```
/// use nalgebra::DMatrix;
/// use spectral_design::control::safety::Curvature;
/// // û = −diag(100, −1) x: one stiff decaying direction, one growing one.
/// let c = Curvature::of(&DMatrix::from_diagonal(&nalgebra::DVector::from_vec(vec![-100.0, 1.0])));
/// let u = c.free_step(&[1.0, 1.0], 0.1);
/// assert!((u[0] - 1.0 / 11.0).abs() < 1e-12 && (u[1] - 1.0).abs() < 1e-12);
/// // Over a step of 10⁻⁴ no direction is stiff: the step is explicit.
/// assert_eq!(c.free_step(&[1.0, 1.0], 1e-4), vec![1.0, 1.0]);
/// ```
#[derive(Debug, Clone)]
pub struct Curvature {
    /// The largest positive eigenvalues of `H`, at most [`MAX_STIFF`], in descending order,
    /// and their eigenvectors as columns.
    values: Vec<f64>,
    vectors: DMatrix<f64>,
}

/// The value of `τλ` above which a direction of curvature `λ` counts as stiff over a step
/// of `τ` and is taken implicitly ([`Curvature`]). Explicit Euler is stable up to `τλ = 2`
/// and its error at `τλ = 1/4` (`1 − τλ` against `e^{−τλ}`) is within the error test's
/// reach.
pub const STIFF: f64 = 0.25;

/// The most directions a step takes implicitly: each is a dense row of the step's QP.
/// Beyond them a step is explicit, and stable only while `τλ < 2`, which the error test
/// enforces by rejecting the steps that oscillate.
pub const MAX_STIFF: usize = 64;

impl Curvature {
    /// From the controller's Jacobian `J` (`nd × nd`). A Jacobian with a non-finite entry
    /// gives no curvature.
    pub fn of(jacobian: &DMatrix<f64>) -> Curvature {
        let nd = jacobian.nrows();
        if jacobian.iter().any(|v| !v.is_finite()) {
            return Curvature::none(nd);
        }
        let h = (jacobian + jacobian.transpose()) * -0.5;
        let spectrum = crate::model::spectrum::Spectrum::of(&h);
        // Descending, and only the positive part; no step takes more than MAX_STIFF.
        let order: Vec<usize> = (0..nd)
            .rev()
            .filter(|&i| spectrum.values[i] > 0.0)
            .take(MAX_STIFF)
            .collect();
        Curvature {
            values: order.iter().map(|&i| spectrum.values[i]).collect(),
            vectors: DMatrix::from_fn(nd, order.len(), |r, c| spectrum.vectors[(r, order[c])]),
        }
    }

    /// No curvature: the step is explicit Euler's, through the filter.
    pub fn none(nd: usize) -> Curvature {
        Curvature {
            values: Vec::new(),
            vectors: DMatrix::zeros(nd, 0),
        }
    }

    /// The largest eigenvalue of `H₊`.
    pub fn largest(&self) -> f64 {
        self.values.first().copied().unwrap_or(0.0)
    }

    /// How many directions are stiff over a step of `tau` (at most [`MAX_STIFF`]).
    pub fn stiff(&self, tau: f64) -> usize {
        self.values.iter().take_while(|&&l| tau * l > STIFF).count()
    }

    /// The unconstrained step's velocity `(I + τH_stiff)⁻¹ û`.
    pub fn free_step(&self, u_hat: &[f64], tau: f64) -> Vec<f64> {
        let mut u = u_hat.to_vec();
        for j in 0..self.stiff(tau) {
            let v = self.vectors.column(j);
            let c = dot(v.as_slice(), u_hat) * (1.0 / (1.0 + tau * self.values[j]) - 1.0);
            for (ui, vi) in u.iter_mut().zip(v.iter()) {
                *ui += c * vi;
            }
        }
        u
    }
}

/// A pair row of the QP: robots `i < j`, `x_ij = x_i − x_j`, `h = ‖x_ij‖² − r²`, and its
/// bound `γr²(h/r²)³`.
struct PairRow {
    i: usize,
    j: usize,
    xij: [f64; 3],
    h: f64,
    bound: f64,
}

/// A face row `sign·u_k ≤ bound`.
struct FaceRow {
    k: usize,
    sign: f64,
    bound: f64,
}

/// A row `normalᵀu ≤ bound` on the stacked velocities `u` that a controller adds to the
/// filter's QP ([`SafetyFilter::filter_keeping`]): a control-barrier row of a set the
/// controller keeps invariant, with `bound_gradient = ∂bound/∂x` for the filter's
/// Jacobian. With `equality` the row is the hyperplane `normalᵀu = 0` instead (its bound
/// must be 0): coordinates that the controller moves as one, which the filter must not
/// part. The QP takes it as an equality (Clarabel's zero cone), never as two opposite
/// half-spaces, whose feasible set has no interior for the interior-point method.
#[derive(Debug, Clone, PartialEq)]
pub struct HalfSpace {
    /// The row's normal, one entry per stacked velocity coordinate.
    pub normal: Vec<f64>,
    /// Its bound; non-negative, so that `u = 0` meets it (0 for an equality).
    pub bound: f64,
    /// `∂bound/∂x`, one entry per stacked coordinate.
    pub bound_gradient: Vec<f64>,
    /// Whether the row holds with equality.
    pub equality: bool,
}

/// The rows of one QP.
struct Rows<'k> {
    pairs: Vec<PairRow>,
    faces: Vec<FaceRow>,
    keep: &'k [HalfSpace],
    satisfied: bool,
}

/// Every row has one normal and one bound-gradient entry per stacked coordinate, and a
/// finite non-negative bound.
fn check_rows(keep: &[HalfSpace], nd: usize) -> Result<(), SafetyError> {
    for (row, h) in keep.iter().enumerate() {
        let problem = if h.normal.len() != nd || h.bound_gradient.len() != nd {
            format!(
                "{} normal and {} bound-gradient entries for {nd} coordinates",
                h.normal.len(),
                h.bound_gradient.len()
            )
        } else if !(h.bound >= 0.0 && h.bound.is_finite()) {
            format!("bound {} is not finite and non-negative", h.bound)
        } else if h.equality && h.bound != 0.0 {
            format!("an equality's bound {} is not 0", h.bound)
        } else if h
            .normal
            .iter()
            .chain(&h.bound_gradient)
            .any(|v| !v.is_finite())
        {
            "an entry is not finite".to_string()
        } else {
            continue;
        };
        return Err(SafetyError::InvalidRow { row, problem });
    }
    Ok(())
}

/// The non-zero entries of `normal / norm` as row `m` of the QP's triplets.
fn push_unit_row(
    normal: &[f64],
    norm: f64,
    m: usize,
    (ri, ci, vals): (&mut Vec<usize>, &mut Vec<usize>, &mut Vec<f64>),
) {
    for (k, &a) in normal.iter().enumerate() {
        if a != 0.0 {
            ri.push(m);
            ci.push(k);
            vals.push(a / norm);
        }
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(p, q)| p * q).sum()
}

/// The smallest Euclidean distance between two robots of stacked positions `x`, with the
/// pair.
pub fn min_euclidean_distance(x: &[f64], dim: usize) -> (f64, usize, usize) {
    crate::model::neighbours::closest_pair(x, dim)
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
        let x = [0.0, 0.21];
        let u = f.filter(&x, &[0.5, -0.5]).unwrap();
        let h: f64 = 0.21 * 0.21 - 0.04;
        // 2(x_0 − x_1)(u_0 − u_1) ≥ −γr²(h/r²)³ holds with equality at the optimum.
        let lhs = 2.0 * (x[0] - x[1]) * (u[0] - u[1]);
        assert!(
            (lhs + 100.0 * 0.04 * (h / 0.04).powi(3)).abs() < 1e-6,
            "{lhs}"
        );
        assert!((u[0] + u[1]).abs() < 1e-7);
    }

    #[test]
    fn robots_closer_than_the_radius_are_reported() {
        let f = SafetyFilter::new(0.5, 2).unwrap();
        let e = f.filter(&[0.0, 0.0, 0.3, 0.0], &[0.0; 4]).unwrap_err();
        assert!(matches!(e, SafetyError::Unsafe { i: 0, j: 1, .. }), "{e}");
    }
}
