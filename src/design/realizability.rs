//! The design stage: turn a target into the spectrum and moments the later stages aim
//! for, and check whether any formation can have them.
//!
//! Every condition checked here is *necessary*: a formation under the target's model and
//! constraints must satisfy it. The derivations are in `docs/realizability.md`. A failed
//! condition proves the target unrealizable; passing them all proves nothing, which is why
//! the verdict is then `unknown` until a certificate formation is found (the target's own
//! formation, or one found by the offline optimizer).

use nalgebra::DMatrix;
use serde::Serialize;

use crate::model::error::SpectrumError;
use crate::model::network::{Formation, Metric, NetworkMatrix, NetworkModel};
use crate::model::spectrum::{self, moments, moments_to_eigenvalues, nearest_real_spectrum};
use crate::model::target::{Constraints, Spec, Target};

mod laplacian;

pub use crate::model::target::{NUMERICAL, Precision};

/// How many times farther than its tolerance (or than the same search's miss on the
/// moments of a real spectrum nearby, if larger) the nearest real spectrum found must miss
/// exact full moments before the miss counts as proof that they have none.
const PROOF_MARGIN: f64 = 10.0;

/// The spectrum and moments a target asks for, resolved from whichever form it was given
/// in.
#[derive(Debug, Clone, Serialize)]
pub struct TargetSpectrum {
    /// Robots.
    pub n: usize,
    /// The matrix the spectrum is of (adjacency unless the target says `"laplacian"`).
    #[serde(skip_serializing_if = "NetworkMatrix::is_adjacency")]
    pub matrix: NetworkMatrix,
    /// Eigenvalues, ascending; `None` for a truncated-moment target.
    pub eigenvalues: Option<Vec<f64>>,
    /// Moments `m_1..m_n` (or `m_1..m_s` for a truncated-moment target).
    pub moments: Vec<f64>,
    /// How precisely the given numbers are known.
    pub precision: Precision,
    /// Uncertainty of each moment, `moments_tolerance[k-1]` for `m_k`.
    pub moments_tolerance: Vec<f64>,
    /// Uncertainty of each eigenvalue (same order as `eigenvalues`; empty without them).
    /// Given eigenvalues carry their rounding; eigenvalues recovered from moments carry
    /// the moments' uncertainty propagated through the inverse map
    /// ([`eigenvalue_uncertainty`]), which is `∞` where it is not determined.
    pub eigenvalues_tolerance: Vec<f64>,
    /// How the eigenvalues were obtained, when not given directly.
    pub note: Option<String>,
    /// Why no real spectrum could be found, for full-moment targets.
    #[serde(serialize_with = "crate::output::export::display_or_null")]
    pub failure: Option<SpectrumError>,
}

impl TargetSpectrum {
    /// The spectrum a target asks for. For a formation, the spectrum of its adjacency
    /// matrix; for eigenvalues, the values themselves; for the full moments, the inverse
    /// map (Newton's identities and the characteristic roots), falling back to the nearest
    /// real spectrum within the rounding tolerance; for truncated moments, the moments
    /// alone. Fails when full moments have no real spectrum within their rounding:
    /// [`TargetSpectrum::resolve`] then still gives the moments, which the check and the
    /// moment costs work from.
    ///
    /// ```
    /// use spectral_design::{SpectrumError, Target, TargetSpectrum};
    /// let t = Target::from_json(r#"{"dim": 1, "c": 1, "metric": "l2",
    ///     "moments": [0, 0.25], "n": 2}"#).unwrap();
    /// let l = TargetSpectrum::of(&t).unwrap().eigenvalues.unwrap();
    /// assert!((l[0] + 0.5).abs() < 1e-9 && (l[1] - 0.5).abs() < 1e-9);
    /// // m_2 = 0.5 with m_4 = 0.1 < m_2²: no real eigenvalues have these moments.
    /// let t = Target::from_json(r#"{"dim": 2, "c": 1, "metric": "l2", "n": 4,
    ///     "moments": [0.000000, 0.500000, 0.000000, 0.100000]}"#).unwrap();
    /// let e = TargetSpectrum::of(&t).unwrap_err();
    /// assert!(matches!(e, SpectrumError::NoNearbyRealSpectrum { .. }));
    /// assert_eq!(TargetSpectrum::resolve(&t).moments[1], 0.5);
    /// ```
    pub fn of(target: &Target) -> Result<TargetSpectrum, SpectrumError> {
        let resolved = Self::resolve(target);
        match resolved.failure {
            Some(e) => Err(e),
            None => Ok(resolved),
        }
    }

    /// [`TargetSpectrum::of`] as far as it goes: the moments always, the eigenvalues when
    /// they exist, and in [`TargetSpectrum::failure`] why they do not.
    pub fn resolve(target: &Target) -> TargetSpectrum {
        let mut resolved = Self::resolve_values(target);
        resolved.matrix = target.model.matrix;
        resolved
    }

    fn resolve_values(target: &Target) -> TargetSpectrum {
        let n = target.n;
        match &target.spec {
            Spec::Formation(f) => {
                let l = spectrum::eigenvalues(&target.model.spectral_matrix(f.coords()));
                Self::from_eigenvalues(l, Precision::EXACT, None)
            }
            Spec::Eigenvalues(l) => Self::from_eigenvalues(l.clone(), target.precision, None),
            Spec::Moments(m) => {
                let precision = target.precision;
                let tolerance = |m: &[f64]| -> Vec<f64> {
                    m.iter()
                        .map(|v| precision.delta + NUMERICAL * (1.0 + v.abs()))
                        .collect()
                };
                let tol = tolerance(m);
                let mut out = TargetSpectrum {
                    n,
                    matrix: NetworkMatrix::Adjacency,
                    eigenvalues: None,
                    moments: m.clone(),
                    precision,
                    moments_tolerance: tol.clone(),
                    eigenvalues_tolerance: Vec::new(),
                    note: None,
                    failure: None,
                };
                if m.len() < n {
                    return out;
                }
                match moments_to_eigenvalues(m) {
                    Ok(l) => {
                        out.note = Some(
                            "eigenvalues from the moments by Newton's identities and the roots \
                             of the characteristic polynomial; each carries the moments' \
                             uncertainty propagated through that inverse map"
                                .into(),
                        );
                        out.recovered(l);
                    }
                    Err(e) => {
                        // The tolerance holds the numerical 1e-9 for exact moments too,
                        // as strict as the inverse map's own test (its scale, 1 + (1/n)Σ|λ|^k,
                        // is at least 1 + |m_k|): a fit within it is a real spectrum that the
                        // map's polish, weighted by the complex roots, did not reach (100
                        // full moments of a formation did not).
                        let (l, worst) = nearest_real_spectrum(m, &tol);
                        if worst <= 1.0 {
                            let within = if precision.delta > 0.0 {
                                "its rounding"
                            } else {
                                "the numerical tolerance"
                            };
                            out.note = Some(format!(
                                "the moments have no exactly real spectrum ({e}); the nearest \
                                 real spectrum matches every moment within {within} (worst \
                                 {worst:.2} of the tolerance) and is used"
                            ));
                            out.recovered(l);
                        } else {
                            // A miss is a proof only well beyond what the search misses
                            // on moments that do have a real spectrum: those of the
                            // spectrum it found nearest. The full Laplacian moments of
                            // formations of 24–30 robots were missed by 1.0–74
                            // tolerances and called unrealizable, while the search's miss
                            // on the moments of its own real result was of the same
                            // order; a genuinely complex pair is missed by many orders
                            // of magnitude more ([0, −0.5, 0.1]: 10⁸).
                            let own = moments(&l, n);
                            let reach = match moments_to_eigenvalues(&own) {
                                Ok(_) => 0.0,
                                Err(_) => nearest_real_spectrum(&own, &tolerance(&own)).1,
                            };
                            let decisive = worst > PROOF_MARGIN * reach.max(1.0);
                            out.failure = Some(if !decisive {
                                SpectrumError::BeyondReach {
                                    why: Box::new(e),
                                    worst,
                                    reach,
                                }
                            } else {
                                SpectrumError::NoNearbyRealSpectrum {
                                    why: Box::new(e),
                                    worst,
                                }
                            });
                        }
                    }
                }
                out
            }
        }
    }

    /// How many of the leading moments `m_1, m_2, …` are finite. For a spectrum of
    /// radius `ρ > 1` the power sum `Σλ_i^k`, about `ρ^k`, is beyond the double range
    /// (1.8·10³⁰⁸) once `k > 308/log₁₀ρ`: from `m_181` on for the Laplacian of 300
    /// robots at the paper's density (`ρ ≈ 51`), from `m_179` for the adjacency matrix
    /// of 1000 (`ρ ≈ 53`; docs/realizability.md, "Moments beyond the double range").
    ///
    /// ```
    /// use spectral_design::{Target, TargetSpectrum};
    /// let l: Vec<f64> = (0..300).map(|i| i as f64 / 6.0).collect();
    /// let t = Target::from_json(&format!(r#"{{"dim": 2, "c": 1, "metric": "l2",
    ///     "matrix": "laplacian", "eigenvalues": {l:?}}}"#)).unwrap();
    /// let ts = TargetSpectrum::resolve(&t);
    /// assert_eq!(ts.moments.len(), 300);
    /// assert!(ts.finite_moments() < 300 && ts.moments[ts.finite_moments() - 1].is_finite());
    /// ```
    pub fn finite_moments(&self) -> usize {
        crate::model::spectrum::finite_prefix(&self.moments)
    }

    /// The first `s` moments, for a cost to match; an error when some of them are beyond
    /// the double range ([`TargetSpectrum::finite_moments`]).
    pub fn leading_moments(&self, s: usize) -> Result<&[f64], MomentOverflow> {
        let finite = self.finite_moments();
        if s > finite {
            return Err(MomentOverflow {
                asked: s,
                finite,
                radius: self
                    .eigenvalues
                    .as_deref()
                    .map_or(f64::NAN, |l| l.iter().fold(0.0f64, |a, v| a.max(v.abs()))),
            });
        }
        Ok(&self.moments[..s.min(self.moments.len())])
    }

    /// The eigenvalues, or why the target does not determine real ones: its moments have
    /// no real spectrum ([`TargetSpectrum::failure`]), or they are truncated.
    pub fn eigenvalues_or_why(&self) -> Result<&[f64], SpectrumError> {
        match (&self.eigenvalues, &self.failure) {
            (Some(l), _) => Ok(l),
            (None, Some(why)) => Err(why.clone()),
            (None, None) => Err(SpectrumError::Truncated {
                s: self.moments.len(),
                n: self.n,
            }),
        }
    }

    fn from_eigenvalues(
        mut l: Vec<f64>,
        precision: Precision,
        note: Option<String>,
    ) -> TargetSpectrum {
        l.sort_by(f64::total_cmp);
        let n = l.len();
        let m = moments(&l, n);
        let rho = l.iter().fold(0.0f64, |a, v| a.max(v.abs())) + precision.delta;
        // |d m_k / d λ_i| ≤ (k/n) ρ^{k-1}, summed over n values each off by ≤ δ. Exact
        // values carry none of it: written as a product, ρ^{k−1} beyond the double range
        // times δ = 0 would be NaN.
        let tol = (1..=n)
            .map(|k| {
                let rounding = if precision.delta > 0.0 {
                    k as f64 * rho.powi(k as i32 - 1) * precision.delta
                } else {
                    0.0
                };
                rounding + NUMERICAL * (1.0 + rho.powi(k as i32))
            })
            .collect();
        TargetSpectrum {
            n,
            matrix: NetworkMatrix::Adjacency,
            eigenvalues_tolerance: vec![precision.delta; n],
            eigenvalues: Some(l),
            moments: m,
            precision,
            moments_tolerance: tol,
            note,
            failure: None,
        }
    }
}

impl TargetSpectrum {
    /// Adopt `l`, recovered from the moments, with each eigenvalue's uncertainty. `l`
    /// reproduces the target moments only to its residual, so the propagation starts from
    /// the moments' tolerance plus that residual.
    fn recovered(&mut self, l: Vec<f64>) {
        let anchored: Vec<f64> = moments(&l, self.moments.len())
            .iter()
            .zip(&self.moments)
            .zip(&self.moments_tolerance)
            .map(|((got, want), t)| t + (got - want).abs())
            .collect();
        self.eigenvalues_tolerance = eigenvalue_uncertainty(&l, &anchored);
        let clause = undetermined(&self.eigenvalues_tolerance);
        self.note = self.note.take().map(|n| n + &clause);
        self.eigenvalues = Some(l);
    }
}

/// A clause for the note when the moments leave some eigenvalue loosely determined
/// (first-order uncertainty above 0.01): the eigenvalue conditions then cannot fail for it,
/// while the Hankel and localizing conditions on the moments still can.
fn undetermined(tolerance: &[f64]) -> String {
    let loose = tolerance.iter().filter(|t| **t > 0.01).count();
    if loose == 0 {
        return String::new();
    }
    let worst = tolerance.iter().fold(0.0f64, |a, t| a.max(*t));
    format!(
        "; the moments determine {loose} of the {} eigenvalues only loosely (uncertain by \
         up to ±{worst:.1e}; ±inf where they are repeated or clustered), so the \
         eigenvalue conditions cannot fail on those; the moment conditions still apply",
        tolerance.len()
    )
}

/// How far each eigenvalue may move when the moments `m_1..m_n` move within `tolerance`:
/// twice the first-order bound `Σ_k |c_jk| (n/k) tolerance_k`, where `c_jk` is the
/// coefficient of `t^{k−1}` in the Lagrange polynomial `L_j(t) = Π_{i≠j} (t − λ_i)/(λ_j − λ_i)`,
/// and `∞` where first order cannot be trusted.
///
/// Why: `δm_k = (k/n) Σ_j λ_j^{k−1} δλ_j`, so `(n/k) δm_k = (M δλ)_k` with the Vandermonde
/// matrix `M_kj = λ_j^{k−1}`, and row `j` of `M⁻¹` holds the coefficients of `L_j`
/// (`L_j(λ_i) = δ_ij`). A simple eigenvalue is an analytic function of the moments, so the
/// bound has the right size for it even when others are clustered. First order holds only
/// well inside the distance `g_j` to the nearest other eigenvalue: at a bound of `g_j/10`
/// the true shift was measured at 1.13 times it, hence the factor 2, and beyond `g_j/10`
/// (clusters, repeated values) the eigenvalue counts as undetermined (`∞`). The derivation
/// is in docs/realizability.md.
///
/// ```
/// use spectral_design::design::realizability::eigenvalue_uncertainty;
/// // Two robots: m_2 = λ², so to first order δλ = δm_2/(2|λ|) = 1e-6 at λ = ±0.5.
/// let t = eigenvalue_uncertainty(&[-0.5, 0.5], &[0.0, 1e-6]);
/// assert!((t[0] - 2e-6).abs() < 1e-15 && (t[1] - 2e-6).abs() < 1e-15);
/// // A repeated eigenvalue is not determined by the moments to first order.
/// let t = eigenvalue_uncertainty(&[-0.5, -0.5, 1.0], &[1e-9; 3]);
/// assert!(t[0].is_infinite() && t[1].is_infinite() && t[2].is_finite());
/// ```
pub fn eigenvalue_uncertainty(eigenvalues: &[f64], tolerance: &[f64]) -> Vec<f64> {
    let n = eigenvalues.len();
    (0..n)
        .map(|j| {
            let lj = eigenvalues[j];
            // L_j's coefficients, lowest degree first, built one normalised factor
            // (t − λ_i)/(λ_j − λ_i) at a time, so that neither a product of large factors
            // nor one of small denominators overflows on its own (an overflowed
            // denominator would turn the bound into a false 0).
            let mut coefficients = vec![1.0];
            let mut gap = f64::INFINITY;
            for (i, &li) in eigenvalues.iter().enumerate() {
                if i == j {
                    continue;
                }
                let d = lj - li;
                gap = gap.min(d.abs());
                let mut next = vec![0.0; coefficients.len() + 1];
                for (k, &ck) in coefficients.iter().enumerate() {
                    next[k + 1] += ck / d;
                    next[k] -= li * ck / d;
                }
                coefficients = next;
            }
            let first_order: f64 = coefficients
                .iter()
                .zip(tolerance)
                .enumerate()
                .map(|(k, (ck, tk))| ck.abs() * n as f64 / (k + 1) as f64 * tk)
                .sum();
            // NaN (0/0 for repeated values) fails the comparison too.
            if first_order <= 0.1 * gap {
                2.0 * first_order
            } else {
                f64::INFINITY
            }
        })
        .collect()
}

/// A number for a condition's detail or a report's list: fixed-point at the asked
/// precision while that is readable, scientific beyond `10⁷` (a target may hold any
/// finite number, and moments grow like `ρ^k`).
///
/// ```
/// use spectral_design::design::realizability::Num;
/// assert_eq!(format!("{:.4}", Num(37.09669)), "37.0967");
/// assert_eq!(format!("{:.4}", Num(1.2345e190)), "1.2345e190");
/// ```
pub struct Num(pub f64);

impl std::fmt::Display for Num {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let p = f.precision().unwrap_or(6);
        if self.0.is_finite() && self.0.abs() >= 1e7 {
            write!(f, "{:.*e}", p, self.0)
        } else {
            write!(f, "{:.*}", p, self.0)
        }
    }
}

/// Moments asked for beyond the double range ([`TargetSpectrum::finite_moments`]).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error(
    "{asked} moments asked for, but m_{} and beyond exceed the double range (spectral \
     radius {radius:.4}, m_k ≈ radius^k/n): at most {finite} can be matched",
    finite + 1
)]
pub struct MomentOverflow {
    /// Moments asked for.
    pub asked: usize,
    /// The leading moments that are finite.
    pub finite: usize,
    /// The spectral radius `max |λ_i|`.
    pub radius: f64,
}

/// `m_k` (`k ≥ 1`) and its tolerance for a sign condition (`m_k > 0`). Beyond the double
/// range `m_k` is `±∞`, or NaN where terms of both signs overflow; its sign is then that
/// of the scaled moment `σ_k = (1/n) Σ (λ_i/ρ)^k` (`ρ` the radius, with the rounding), judged
/// against the tolerance divided by `ρ^k` alike, and the margin is `±∞` by that verdict.
/// The third value is `σ_k` when it was used.
fn sign_margin(ts: &TargetSpectrum, k: usize) -> (f64, f64, Option<f64>) {
    let (m, t) = (ts.moments[k - 1], ts.moments_tolerance[k - 1]);
    let Some(l) = ts
        .eigenvalues
        .as_deref()
        .filter(|_| !(m.is_finite() && t.is_finite()))
    else {
        return (m, t, None);
    };
    let delta = ts.precision.delta;
    let rho = l.iter().fold(0.0f64, |a, v| a.max(v.abs())) + delta;
    let power = k as i32;
    let sigma = l.iter().map(|v| (v / rho).powi(power)).sum::<f64>() / l.len() as f64;
    let tau = k as f64 * delta / rho + NUMERICAL * (1.0 + rho.powi(-power));
    let margin = if sigma >= -tau {
        f64::INFINITY
    } else {
        f64::NEG_INFINITY
    };
    (margin, 0.0, Some(sigma))
}

/// `m_k = …` for a condition's detail: the value, or beyond the double range the scaled
/// moment [`sign_margin`] judged it by.
fn moment_text(k: usize, m: f64, scaled: Option<f64>) -> String {
    match scaled {
        Some(sigma) => format!(
            "m_{k} beyond the double range, (1/n)Σ(λ_i/ρ)^{k} = {:.6}",
            Num(sigma)
        ),
        None => format!("m_{k} = {:.6}", Num(m)),
    }
}

/// The outcome of the realizability check.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Verdict {
    /// A formation with this spectrum that meets the constraints is known.
    Realizable,
    /// Some necessary condition fails.
    Unrealizable,
    /// Every necessary condition passes; only a certificate can settle it.
    Unknown,
}

impl Verdict {
    /// `"realizable"`, `"unrealizable"` or `"unknown"`.
    pub fn name(self) -> &'static str {
        match self {
            Verdict::Realizable => "realizable",
            Verdict::Unrealizable => "unrealizable",
            Verdict::Unknown => "unknown",
        }
    }
}

/// One necessary condition and how it came out.
#[derive(Debug, Clone, Serialize)]
pub struct Condition {
    /// Short name.
    pub name: String,
    /// Whether it holds within the tolerance.
    pub passed: bool,
    /// How far inside (positive) or outside (negative) the bound the target lies, before
    /// the tolerance is applied.
    pub margin: f64,
    /// The uncertainty allowed; `∞` (`null` in JSON) when the target leaves the quantity
    /// undetermined, e.g. a repeated eigenvalue recovered from moments.
    pub tolerance: f64,
    /// The numbers behind the verdict.
    pub detail: String,
}

impl Condition {
    fn new(name: &str, margin: f64, tolerance: f64, detail: String) -> Condition {
        Condition {
            name: name.to_string(),
            passed: margin >= -tolerance,
            margin,
            tolerance,
            detail,
        }
    }
}

/// The realizability report.
#[derive(Debug, Clone, Serialize)]
pub struct CheckReport {
    /// Target name.
    pub target: String,
    /// Number of robots.
    pub n: usize,
    /// The matrix whose spectrum is checked (written only when it is the Laplacian).
    #[serde(skip_serializing_if = "NetworkMatrix::is_adjacency")]
    pub matrix: NetworkMatrix,
    /// The verdict.
    pub verdict: Verdict,
    /// Every condition checked, in order.
    pub checks: Vec<Condition>,
    /// Eigenvalues, ascending; `None` for a truncated-moment target.
    pub eigenvalues: Option<Vec<f64>>,
    /// Moments `m_1..`.
    pub moments: Vec<f64>,
    /// How the tolerances were chosen.
    pub precision: String,
    /// Further remarks (how eigenvalues were recovered, what settles `unknown`).
    pub notes: Vec<String>,
}

/// `μ_k = tr((J − I)^k)/n` for the complete graph with unit weights: the spectrum is
/// `{n − 1, −1 (n − 1 times)}`.
fn complete_graph_moment(n: usize, k: usize) -> f64 {
    let n1 = (n - 1) as f64;
    let sign = if k.is_multiple_of(2) { 1.0 } else { -1.0 };
    (n1.powi(k as i32) + n1 * sign) / n as f64
}

/// Run every necessary condition on a target and give the verdict.
///
/// ```
/// use spectral_design::{design::realizability::{check, Verdict}, Target};
/// // λ_min = -1.2 breaks positive-definiteness of I + A.
/// let t = Target::from_json(r#"{"dim": 2, "c": 1, "metric": "l2",
///     "eigenvalues": [-1.2, 0.1, 1.1]}"#).unwrap();
/// let r = check(&t);
/// assert_eq!(r.verdict, Verdict::Unrealizable);
/// assert!(r.checks.iter().any(|c| c.name == "I + A positive definite" && !c.passed));
/// ```
pub fn check(target: &Target) -> CheckReport {
    let resolved = TargetSpectrum::resolve(target);
    check_spectrum(target, &resolved)
}

/// [`check`] with the target's spectrum already resolved (the designer and the flow
/// need it too, so the pipeline resolves it once).
///
/// ```
/// use spectral_design::design::{TargetSpectrum, Verdict, check_spectrum};
/// use spectral_design::Target;
/// // The first three moments of a star's spectrum: m_2 = 2·(n − 1)w²/n needs w ≤ 1.
/// let t = Target::from_json(r#"{"dim": 2, "c": 1, "metric": "l2", "n": 4,
///     "moments": [0, 0.5, 0.0]}"#).unwrap();
/// let spectrum = TargetSpectrum::of(&t).unwrap();
/// let report = check_spectrum(&t, &spectrum);
/// assert_ne!(report.verdict, Verdict::Unrealizable);
/// // Too much weight for four robots: every a_ij < 1 bounds m_2 by n − 1.
/// let t = Target::from_json(r#"{"dim": 2, "c": 1, "metric": "l2", "n": 4,
///     "moments": [0, 3.5]}"#).unwrap();
/// let report = check_spectrum(&t, &TargetSpectrum::resolve(&t));
/// assert_eq!(report.verdict, Verdict::Unrealizable);
/// ```
pub fn check_spectrum(target: &Target, ts: &TargetSpectrum) -> CheckReport {
    let n = target.n;
    let delta = ts.precision.delta;
    let mut checks = Vec::new();
    let mut notes: Vec<String> = ts.note.iter().cloned().collect();

    let what = match target.spec {
        Spec::Formation(_) => "eigenvalues (computed from the formation)",
        Spec::Eigenvalues(_) => "eigenvalues",
        Spec::Moments(_) => "moments",
    };

    match (&ts.eigenvalues, &ts.failure) {
        // Exact moments with complex characteristic roots have no real spectrum: the n
        // power sums fix the polynomial. Rounded ones were fitted by a local search
        // ([`nearest_real_spectrum`]), whose miss proves nothing: 35 of 100 Laplacian
        // moment lists of real formations, n = 4..11, written to a few decimals, were
        // called unrealizable that way. Then only the other conditions can rule them out.
        // So do exact ones beyond the search's reach (`BeyondReach`): full Laplacian
        // moments of formations of 24–30 robots were.
        (_, Some(why)) => checks.push(Condition {
            name: "real spectrum".into(),
            passed: delta > 0.0 || matches!(why, SpectrumError::BeyondReach { .. }),
            margin: f64::NAN,
            tolerance: delta,
            detail: if delta > 0.0 {
                format!(
                    "{why}: a local search's result, not a proof; a real spectrum within \
                     the rounding may still exist, so the design works from the moments"
                )
            } else if matches!(why, SpectrumError::BeyondReach { .. }) {
                format!("{why}; the design works from the moments")
            } else {
                why.to_string()
            },
        }),
        (Some(l), None) => {
            let finite = l.len() == n && l.iter().all(|v| v.is_finite());
            checks.push(Condition {
                name: "n finite real values".into(),
                passed: finite,
                margin: if finite { 0.0 } else { -1.0 },
                tolerance: 0.0,
                detail: format!("{} values for n = {n}", l.len()),
            });
            match target.model.matrix {
                NetworkMatrix::Adjacency => {
                    spectrum_conditions(l, &ts.eigenvalues_tolerance, n, &target.model, &mut checks)
                }
                NetworkMatrix::Laplacian => laplacian::spectrum_conditions(
                    l,
                    &ts.eigenvalues_tolerance,
                    n,
                    &target.model,
                    &mut checks,
                ),
            }
        }
        (None, None) => {}
    }
    match target.model.matrix {
        NetworkMatrix::Adjacency => moment_conditions(target, ts, &mut checks),
        NetworkMatrix::Laplacian => laplacian::moment_conditions(target, ts, &mut checks),
    }
    if let Spec::Formation(_) = &target.spec {
        // A formation of distinct robots (the loader refuses coincident ones) meets every
        // necessary condition on its spectrum, strict ones included (the constraints'
        // conditions, after these, are another matter: the formation may break them).
        // The strict inequalities ask for more than the numerical tolerance, so robots
        // 10⁻¹⁰ apart (λ_min = −1 + 10⁻¹⁰) "failed" I + A ≻ 0 and their own formation was
        // called unrealizable: such a margin is rounding, and the formation is the proof.
        for c in checks.iter_mut().filter(|c| !c.passed) {
            c.passed = true;
            c.detail.push_str(&format!(
                "; the margin {:.3e} is short of the numerical tolerance, but the target's \
                 formation has this spectrum, so the condition holds",
                c.margin
            ));
        }
    }
    constraint_conditions(target, ts, &mut checks);

    let mut verdict = if checks.iter().all(|c| c.passed) {
        Verdict::Unknown
    } else {
        Verdict::Unrealizable
    };
    if let Spec::Formation(f) = &target.spec {
        let violation = target.constraints.violation(f, target.model.metric);
        let ok = violation <= 1e-12;
        checks.push(Condition::new(
            "certificate formation meets the constraints",
            0.0 - violation,
            1e-12,
            if ok {
                "the target formation itself has this spectrum and meets spacing and workspace"
                    .into()
            } else {
                format!("the target formation violates its constraints by {violation:.3e}")
            },
        ));
        if ok && verdict == Verdict::Unknown {
            verdict = Verdict::Realizable;
        }
    }
    let finite = ts.finite_moments();
    if finite < ts.moments.len() {
        notes.push(format!(
            "m_{} to m_{} exceed the double range and are not listed; their sign conditions \
             are judged on the scaled moments (1/n)Σ(λ_i/ρ)^k",
            finite + 1,
            ts.moments.len()
        ));
    }
    if verdict == Verdict::Unknown {
        notes.push(
            "every necessary condition holds; `spectral-design optimize` searches for a \
             certificate formation"
                .into(),
        );
    }
    CheckReport {
        target: target.display_name(),
        n,
        matrix: target.model.matrix,
        verdict,
        checks,
        eigenvalues: ts.eigenvalues.clone(),
        moments: ts.moments[..ts.finite_moments()].to_vec(),
        precision: ts.precision.explanation(what),
        notes,
    }
}

/// Conditions on a full, real spectrum `l` (ascending).
/// `tolerance[i]` is the uncertainty of `l[i]`.
fn spectrum_conditions(
    l: &[f64],
    tolerance: &[f64],
    n: usize,
    model: &NetworkModel,
    checks: &mut Vec<Condition>,
) {
    // Within a communication range, links beyond it are 0: A is only nonnegative, and the
    // strict inequalities that every a_ij > 0 gave become weak (docs/decentralized.md).
    let ranged = model.range.is_some();
    let rho = l.iter().fold(0.0f64, |a, v| a.max(v.abs()));
    let num = NUMERICAL * (1.0 + rho);
    let lmax = l[n - 1];
    let sum: f64 = l.iter().sum();
    checks.push(Condition::new(
        "trace zero",
        0.0 - (sum / n as f64).abs(),
        tolerance.iter().sum::<f64>() / n as f64 + num,
        format!("m_1 = Σλ/n = {:.3e} (a_ii = 0)", sum / n as f64),
    ));
    if n == 2 {
        checks.push(Condition::new(
            "Perron–Frobenius (n = 2)",
            -(l[0] + l[1]).abs(),
            tolerance[0] + tolerance[1] + num,
            format!(
                "n = 2 forces the spectrum {{−a, a}}: λ_1 + λ_2 = {:.3e}",
                l[0] + l[1]
            ),
        ));
    } else {
        // Every other eigenvalue must stay below λ_max in modulus. The one reported is the
        // closest to failing once its uncertainty counts, so that a loosely determined
        // eigenvalue cannot hide a well-determined violation.
        let strict = if ranged { 0.0 } else { num };
        let weak = if ranged { num } else { 0.0 };
        let candidates: Vec<(usize, f64, f64)> = (0..n - 1)
            .map(|i| {
                (
                    i,
                    lmax - l[i].abs() - strict,
                    tolerance[n - 1] + tolerance[i] + weak,
                )
            })
            .collect();
        let (at, margin, slack) = closest_to_failing(&candidates);
        let raw = nearest_without_tolerance(&candidates);
        let which = if at == raw {
            format!("largest {:.6}", Num(l[at].abs()))
        } else {
            format!(
                "|λ_{}| = {:.6} once uncertainties count; the largest, |λ_{}| = {:.6}, is uncertain by ±{:.1e}",
                at + 1,
                Num(l[at].abs()),
                raw + 1,
                Num(l[raw].abs()),
                tolerance[raw]
            )
        };
        let detail = if ranged {
            format!(
                "A ≥ 0 entrywise (links beyond the range are 0), so λ_max = {:.6} ≥ every \
                 |λ_i| ({which})",
                Num(lmax)
            )
        } else {
            format!(
                "λ_max = {:.6} must be simple and exceed every other |λ_i| ({which}), since A² > 0",
                Num(lmax)
            )
        };
        checks.push(Condition::new("Perron–Frobenius", margin, slack, detail));
    }
    let candidates: Vec<(usize, f64, f64)> = (0..n)
        .map(|i| (i, l[i] + 1.0 - num, tolerance[i]))
        .collect();
    let (at, margin, slack) = closest_to_failing(&candidates);
    let which = if at == 0 {
        format!("λ_min = {:.6} > −1", Num(l[0]))
    } else {
        format!(
            "λ_{} = {:.6} > −1 once uncertainties count; λ_min = {:.6} is uncertain by ±{:.1e}",
            at + 1,
            Num(l[at]),
            Num(l[0]),
            tolerance[0]
        )
    };
    // Truncated, the ℓ2 kernel exp(−c‖·‖)·φ(‖·‖/R) is still positive definite (φ is
    // Wendland's, positive definite on R³, and a Schur product of positive-definite
    // matrices is one); φ of the ℓ1 norm is not known to be, so the condition is dropped.
    let kernel = match (ranged, model.metric) {
        (false, _) => Some("exp(−c‖·‖) is a positive-definite kernel"),
        (true, Metric::L2) => {
            Some("exp(−c‖·‖₂)·φ(‖·‖₂/R) is a positive-definite kernel (a product of two)")
        }
        (true, Metric::L1) => None,
    };
    if let Some(kernel) = kernel {
        checks.push(Condition::new(
            "I + A positive definite",
            margin,
            slack,
            format!("{kernel}, so {which}"),
        ));
    }
    checks.push(Condition::new(
        "entries below 1: λ_max",
        (n - 1) as f64 - lmax - num,
        tolerance[n - 1],
        format!(
            "0 < a_ij < 1 gives λ_max = {:.6} < n − 1 = {}",
            Num(lmax),
            n - 1
        ),
    ));
}

/// The `(index, margin, tolerance)` with the smallest `margin + tolerance`: the one that
/// decides whether the condition holds for every candidate. Ties (every tolerance `∞`)
/// go to the smallest margin.
fn closest_to_failing(candidates: &[(usize, f64, f64)]) -> (usize, f64, f64) {
    let key = |c: &(usize, f64, f64)| (c.1 + c.2, c.1);
    *candidates
        .iter()
        .min_by(|p, q| {
            let (kp, kq) = (key(p), key(q));
            kp.0.total_cmp(&kq.0).then(kp.1.total_cmp(&kq.1))
        })
        .expect("at least one candidate")
}

/// The index with the smallest margin, ignoring tolerances.
fn nearest_without_tolerance(candidates: &[(usize, f64, f64)]) -> usize {
    candidates
        .iter()
        .min_by(|p, q| p.1.total_cmp(&q.1))
        .expect("at least one candidate")
        .0
}

/// Conditions on the moments: positivity and the bound `m_2 < n − 1` from `a_ij < 1`, and
/// for a truncated-moment target the Hankel conditions on the moment sequence.
fn moment_conditions(target: &Target, ts: &TargetSpectrum, checks: &mut Vec<Condition>) {
    let n = target.n;
    let m = &ts.moments;
    let tol = &ts.moments_tolerance;
    if matches!(target.spec, Spec::Moments(_)) {
        checks.push(Condition::new(
            "trace zero",
            0.0 - m[0].abs(),
            tol[0],
            format!("m_1 = {:.3e} (a_ii = 0)", m[0]),
        ));
    }
    if m.len() >= 2 {
        checks.push(Condition::new(
            "entries below 1: m_2",
            (n - 1) as f64 - m[1],
            tol[1],
            format!(
                "m_2 = (2/n)Σ_{{i<j}} a_ij² = {:.6} < n − 1 = {}",
                Num(m[1]),
                n - 1
            ),
        ));
    }
    // Closed walks of length k ≥ 2 have positive weight; for n = 2 only even k exist.
    // Within a range they can all be 0 (robots out of each other's range): m_k ≥ 0.
    let ranged = target.model.range.is_some();
    let mut worst = (f64::INFINITY, 0usize, 0.0, None);
    for k in 2..=m.len() {
        let (margin, t, scaled) = if n == 2 && k % 2 == 1 {
            (-m[k - 1].abs(), tol[k - 1], None)
        } else {
            sign_margin(ts, k)
        };
        let weak = if ranged && scaled.is_none() {
            NUMERICAL * (1.0 + m[k - 1].abs())
        } else {
            0.0
        };
        let t = t + weak;
        if margin + t < worst.0 + worst.2 {
            worst = (margin, k, t, scaled);
        }
    }
    if worst.1 > 0 {
        let k = worst.1;
        let tightest = moment_text(k, m[k - 1], worst.3);
        let detail = if n == 2 {
            format!("n = 2: even moments > 0, odd moments = 0 (tightest {tightest})")
        } else if ranged {
            format!("A ≥ 0 entrywise, so every m_k ≥ 0 for k ≥ 2 (smallest {tightest})")
        } else {
            format!("A has positive entries, so every m_k > 0 for k ≥ 2 (smallest {tightest})")
        };
        checks.push(Condition::new(
            "closed walks positive",
            worst.0,
            worst.2,
            detail,
        ));
    }
    if matches!(target.spec, Spec::Moments(_)) {
        // λ_min > −1 needs I + A ≻ 0; without it (ℓ1 within a range) λ_min ≥ −λ_max.
        let pd = !(ranged && target.model.metric == Metric::L1);
        hankel_conditions(n, m, tol, pd, checks);
    }
}

/// Positive semidefiniteness of the Hankel moment matrix of the spectral measure
/// `(1/n)Σδ_λi`, and of its localizing matrices for the support `(−1, n − 1)`.
/// The tolerance is Weyl's bound: a perturbation `E` of the entries moves the smallest
/// eigenvalue by at most `‖E‖_F`.
fn hankel_conditions(
    n: usize,
    m: &[f64],
    tol: &[f64],
    positive_definite: bool,
    checks: &mut Vec<Condition>,
) {
    let (lo, lo_name, lo_what) = if positive_definite {
        (
            -1.0,
            "localizing matrix for λ > −1",
            "matrix [m_(i+j+1) + m_(i+j)]",
        )
    } else {
        (
            -((n - 1) as f64),
            "localizing matrix for λ > −(n − 1)",
            "matrix [m_(i+j+1) + (n−1) m_(i+j)]",
        )
    };
    let support = Support {
        mass: 1.0,
        lo,
        hi: (n - 1) as f64,
        lo_name: lo_name.into(),
        hi_name: "localizing matrix for λ < n − 1".into(),
        lo_what: lo_what.into(),
        hi_what: "matrix [(n−1) m_(i+j) − m_(i+j+1)]".into(),
    };
    measure_conditions(m, tol, &support, checks);
}

/// A measure `ν` with moments `ν_0 = mass`, `ν_k = m_k` (`k ≥ 1`), supported in
/// `[lo, hi]`, and how its conditions are named.
pub(crate) struct Support {
    pub mass: f64,
    pub lo: f64,
    pub hi: f64,
    pub lo_name: String,
    pub hi_name: String,
    pub lo_what: String,
    pub hi_what: String,
}

/// The Hankel matrix `[ν_(i+j)]` and the localizing matrices `[ν_(i+j+1) − lo ν_(i+j)]`,
/// `[hi ν_(i+j) − ν_(i+j+1)]` of a measure supported in `[lo, hi]` are positive
/// semidefinite (each is `∫ p(t)² w(t) dν` for `w = 1, t − lo, hi − t`). Tolerances by
/// Weyl's bound, as [`hankel_conditions`].
pub(crate) fn measure_conditions(
    m: &[f64],
    tol: &[f64],
    support: &Support,
    checks: &mut Vec<Condition>,
) {
    let s = m.len();
    // mu[k] = ν_k, dmu[k] its uncertainty.
    let mu: Vec<f64> = std::iter::once(support.mass)
        .chain(m.iter().copied())
        .collect();
    let dmu: Vec<f64> = std::iter::once(0.0).chain(tol.iter().copied()).collect();
    let (lo, hi) = (support.lo, support.hi);
    let mut test = |name: &str, size: usize, entry: &dyn Fn(usize) -> (f64, f64), what: &str| {
        if size == 0 {
            return;
        }
        let mut h = DMatrix::zeros(size, size);
        let mut err = 0.0;
        for i in 0..size {
            for j in 0..size {
                let (v, e) = entry(i + j);
                h[(i, j)] = v;
                err += e * e;
            }
        }
        let min = spectrum::eigenvalues(&h)[0];
        let scale = h.amax();
        checks.push(Condition::new(
            name,
            min,
            err.sqrt() + NUMERICAL * (1.0 + scale),
            format!("smallest eigenvalue of the {size}×{size} {what} is {min:.3e}"),
        ));
    };
    test(
        "Hankel moment matrix PSD",
        s / 2 + 1,
        &|k| (mu[k], dmu[k]),
        "Hankel matrix [m_(i+j)]",
    );
    test(
        &support.lo_name,
        s.div_ceil(2),
        &|k| (mu[k + 1] - lo * mu[k], dmu[k + 1] + lo.abs() * dmu[k]),
        &support.lo_what,
    );
    test(
        &support.hi_name,
        s.div_ceil(2),
        &|k| (hi * mu[k] - mu[k + 1], hi.abs() * dmu[k] + dmu[k + 1]),
        &support.hi_what,
    );
}

/// Bounds from the spacing (every `a_ij ≤ e^{−cr}`) and the workspace (every
/// `a_ij ≥ e^{−cD}`, `D` the box's diameter), and whether the spacing fits in the box.
fn constraint_conditions(target: &Target, ts: &TargetSpectrum, checks: &mut Vec<Condition>) {
    let n = target.n;
    let Constraints { spacing, workspace } = &target.constraints;
    let m = &ts.moments;
    let tol = &ts.moments_tolerance;
    let laplacian = target.model.matrix == NetworkMatrix::Laplacian;
    // Entrywise 0 ≤ B ≤ A implies B^k ≤ A^k entrywise, so bounds on the entries bound
    // every moment through the complete graph's moments μ_k. For the Laplacian the order
    // is Loewner's: a_ij ≤ q for every pair gives L ⪯ q(nI − 11ᵀ), the complete graph's
    // Laplacian times q, and a_ij ≥ p gives L ⪰ p(nI − 11ᵀ); so μ_max ≤ qn, μ_2 ≥ pn, and
    // (both sides ⪰ 0) every tr(L^k) is bounded by the complete graph's.
    let mut bound = |name: &str, q: f64, upper: bool, why: String| {
        let sign = if upper { 1.0 } else { -1.0 };
        let mut worst = (f64::INFINITY, String::new(), 0.0);
        if let Some(l) = &ts.eigenvalues {
            // Which eigenvalue the entry bound constrains, and the complete graph's.
            let (at, scale, label, factor) = match (laplacian, upper) {
                (false, _) => (n - 1, (n - 1) as f64, "λ_max", "(n−1)"),
                (true, true) => (n - 1, n as f64, "μ_max", "n"),
                (true, false) => (1, n as f64, "μ_2", "n"),
            };
            let b = scale * q;
            let margin = sign * (b - l[at]);
            let t = ts.eigenvalues_tolerance[at] + NUMERICAL * (1.0 + b);
            worst = (
                margin,
                format!("{label} = {:.6} vs {factor}·{q:.4} = {b:.6}", Num(l[at])),
                t,
            );
        }
        let first = if laplacian { 1 } else { 2 };
        for k in first..=m.len() {
            let complete = if laplacian {
                laplacian::complete_graph_moment(n, k)
            } else {
                complete_graph_moment(n, k)
            };
            let b = q.powi(k as i32) * complete;
            let margin = sign * (b - m[k - 1]);
            let t = tol[k - 1];
            // Compare relative to each bound's size, so no single moment dominates.
            if (margin + t) / (1.0 + b) < (worst.0 + worst.2) / (1.0 + worst.0.abs()) {
                worst = (
                    margin,
                    format!("m_{k} = {:.6} vs bound {:.6}", Num(m[k - 1]), Num(b)),
                    t,
                );
            }
        }
        checks.push(Condition::new(
            name,
            worst.0,
            worst.2,
            format!("{why}; tightest: {}", worst.1),
        ));
    };
    // The weight decreases with distance, cutoff and all: a spacing bounds every weight
    // above by the weight at the spacing, a workspace below by the weight at its diameter
    // (0, and no bound, when the diameter reaches the range).
    let phi = if target.model.range.is_some() {
        "·φ"
    } else {
        ""
    };
    if *spacing > 0.0 {
        let q = target.model.weight_at(*spacing);
        bound(
            "spacing upper bounds",
            q,
            true,
            format!("spacing r = {spacing} gives a_ij ≤ e^(−cr){phi} = {q:.6}"),
        );
    }
    if let Some(w) = workspace {
        let diameter = w.diameter(target.model.metric);
        let p = target.model.weight_at(diameter);
        if p > 0.0 {
            bound(
                "workspace lower bounds",
                p,
                false,
                format!("workspace diameter D = {diameter:.4} gives a_ij ≥ e^(−cD){phi} = {p:.6}"),
            );
        }
        if *spacing > 0.0 {
            checks.push(packing_condition(
                n,
                *spacing,
                &w.sides(),
                target.model.metric,
            ));
        }
    }
}

/// Whether `n` robots at mutual distance ≥ `r` fit in a box with the given sides: the
/// balls of radius `r/2` around them are disjoint and lie in the box grown by `r/2` on
/// every side, so `n · vol(B_{r/2}) ≤ Π (L_i + r)`; and no two fit if `r` exceeds the
/// diameter. In one dimension this is exact: `(n − 1) r ≤ L`.
pub fn packing_condition(n: usize, r: f64, sides: &[f64], metric: Metric) -> Condition {
    let d = sides.len();
    let rho = r / 2.0;
    let ball = match (metric, d) {
        (_, 1) => 2.0 * rho,
        (Metric::L1, 2) => 2.0 * rho * rho,
        (Metric::L1, _) => 8.0 * rho.powi(3) / 6.0,
        (Metric::L2, 2) => std::f64::consts::PI * rho * rho,
        (Metric::L2, _) => 4.0 / 3.0 * std::f64::consts::PI * rho.powi(3),
    };
    let room: f64 = sides.iter().map(|s| s + r).product();
    let needed = n as f64 * ball;
    let diameter = metric.distance(&vec![0.0; d], sides);
    let margin = (room - needed).min(diameter - r);
    Condition::new(
        "spacing fits in workspace",
        margin,
        1e-12 * room,
        format!(
            "{n} disjoint balls of radius r/2 need volume {needed:.4}; the grown box has {room:.4}; box diameter {diameter:.4} vs r = {r}"
        ),
    )
}

/// What the spectral error of a formation measures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
#[non_exhaustive]
pub enum ErrorMeasure {
    /// `max_i |λ_i − λ*_i|` over sorted eigenvalues: the target spectrum is known.
    Eigenvalues,
    /// `max_k |m_k − m*_k| / max(1, |m*_k|)`, `k = 1..s`: a truncated-moment target (or
    /// moments with no real spectrum). Moments up to 1 count absolutely, larger ones
    /// relatively: the moments grow like `ρ^k` (`m_6 ≈ 5·10⁶` for 150 robots at the
    /// paper's density), and computed in doubles `m_k` is known only to about
    /// `10⁻¹⁵ m_k`, so an absolute `10⁻⁸` is out of reach from a few hundred on (before
    /// 2026-12-24 the measure was absolute, docs/optimizer.md, "Moment targets"). For the
    /// adjacency matrix `m_1` is 0 for every formation (`a_ii = 0`): it counts all the
    /// same, so that a target with `m*_1 ≠ 0` (which the check's trace condition rules
    /// out) is never reported as reached; it was left out, and such a target's design
    /// counted successes at error 3·10⁻¹⁵.
    Moments,
}

impl ErrorMeasure {
    /// The measure's name for tables: "max eigenvalue error" or "max scaled moment
    /// error".
    pub fn label(self) -> &'static str {
        match self {
            ErrorMeasure::Eigenvalues => "max eigenvalue error",
            ErrorMeasure::Moments => "max scaled moment error",
        }
    }
}

impl TargetSpectrum {
    /// What [`TargetSpectrum::error`] measures for this target.
    pub fn error_measure(&self) -> ErrorMeasure {
        match self.eigenvalues {
            Some(_) => ErrorMeasure::Eigenvalues,
            None => ErrorMeasure::Moments,
        }
    }

    /// The spectral error of a formation with ascending eigenvalues `got`: against the
    /// target eigenvalues when known, else against the moments `m_1..m_s`, each relative to
    /// `max(1, |m*_k|)` ([`ErrorMeasure`]).
    ///
    /// ```
    /// use spectral_design::{design::realizability::TargetSpectrum, Target};
    /// let t = Target::from_json(r#"{"dim": 1, "c": 1, "metric": "l2",
    ///     "eigenvalues": [-0.5, 0.5]}"#).unwrap();
    /// assert!((TargetSpectrum::of(&t).unwrap().error(&[-0.4, 0.4]) - 0.1).abs() < 1e-15);
    /// // m*_2 = 4 > 1: the error of m_2 = 4.41 is relative, 0.41/4.
    /// let t = Target::from_json(r#"{"dim": 2, "c": 1, "metric": "l2",
    ///     "n": 4, "moments": [0, 4]}"#).unwrap();
    /// let got = TargetSpectrum::of(&t).unwrap().error(&[-2.1, -2.1, 2.1, 2.1]);
    /// assert!((got - 0.41 / 4.0).abs() < 1e-14);
    /// ```
    pub fn error(&self, got: &[f64]) -> f64 {
        match &self.eigenvalues {
            Some(l) => crate::model::spectrum::worst(got.iter().zip(l).map(|(a, b)| (a - b).abs())),
            None => crate::model::spectrum::worst(
                moments(got, self.moments.len())
                    .iter()
                    .zip(&self.moments)
                    .map(|(a, b)| (a - b).abs() / b.abs().max(1.0)),
            ),
        }
    }
}

/// A realizability certificate check for a formation against a target: the spectral
/// error ([`TargetSpectrum::error`]) and the worst constraint violation. Used by the
/// optimizer to upgrade an `unknown` verdict.
///
/// ```
/// use spectral_design::{design::realizability::certify, Target, model::target::Spec};
/// let t = Target::from_json(r#"{"dim": 1, "c": 1, "metric": "l1",
///     "formation": [[0], [1], [3]]}"#).unwrap();
/// let Spec::Formation(f) = &t.spec else { unreachable!() };
/// let (err, violation) = certify(&t, &spectral_design::design::TargetSpectrum::of(&t).unwrap(), f);
/// assert!(err < 1e-12 && violation == 0.0);
/// ```
pub fn certify(target: &Target, ts: &TargetSpectrum, f: &Formation) -> (f64, f64) {
    let got = spectrum::eigenvalues(&target.model.spectral_matrix(f.coords()));
    (
        ts.error(&got),
        target.constraints.violation(f, target.model.metric),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn target(json: &str) -> Target {
        Target::from_json(json).unwrap()
    }

    #[test]
    fn complete_graph_moments_match_its_spectrum() {
        for n in 2..6 {
            let mut l = vec![-1.0; n - 1];
            l.push((n - 1) as f64);
            let m = moments(&l, 6);
            for k in 1..=6 {
                assert!((m[k - 1] - complete_graph_moment(n, k)).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn paper_printed_spectra_pass() {
        for json in [
            r#"{"dim": 2, "c": 1, "metric": "l2",
                "eigenvalues": [-0.51, -0.47, -0.40, -0.40, 0.05, 0.05, 1.70]}"#,
            r#"{"dim": 2, "c": 1, "metric": "l2", "eigenvalues":
                [-0.89, -0.85, -0.84, -0.79, -0.77, -0.68, -0.61, 0.02, 0.27, 5.16]}"#,
            r#"{"dim": 2, "c": 1, "metric": "l2", "n": 7,
                "moments": [0, 0.53, 0.64, 1.22, 2.02, 3.47, 5.90]}"#,
            r#"{"dim": 2, "c": 1, "metric": "l2", "n": 7, "moments": [0, 0.53, 0.64, 1.22]}"#,
        ] {
            let r = check(&target(json));
            assert_eq!(r.verdict, Verdict::Unknown, "{json}: {:#?}", r.checks);
        }
    }

    #[test]
    fn moment_targets_break_hankel() {
        // m_2 < m_1² + ... : m_4 < m_2² violates the Hankel condition.
        let r = check(&target(
            r#"{"dim": 2, "c": 1, "metric": "l2", "n": 7, "moments": [0, 0.5, 0.1234, 0.2012]}"#,
        ));
        assert_eq!(r.verdict, Verdict::Unrealizable);
        assert!(
            r.checks
                .iter()
                .any(|c| c.name == "Hankel moment matrix PSD" && !c.passed)
        );
    }

    #[test]
    fn packing_is_exact_in_one_dimension() {
        assert!(packing_condition(3, 1.0, &[2.0], Metric::L2).passed);
        assert!(!packing_condition(4, 1.0, &[2.0], Metric::L2).passed);
    }
}
