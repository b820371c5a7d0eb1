//! Target files: what spectrum to design for, under which model and constraints.
//! The schema is documented in `docs/targets.md`.

use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::model::error::{ModelError, TargetError, TargetProblem};
use crate::model::network::{Formation, Metric, NetworkMatrix, NetworkModel};

/// An axis-aligned box the robots must stay in.
///
/// ```
/// use spectral_design::Workspace;
/// let w = Workspace::new(vec![0.0, 0.0], vec![2.0, 1.0]).unwrap();
/// assert!(w.contains(&[1.0, 0.5]) && !w.contains(&[3.0, 0.5]));
/// assert!(Workspace::new(vec![1.0], vec![0.0]).is_err());
/// ```
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Workspace {
    /// Lower corner.
    pub min: Vec<f64>,
    /// Upper corner.
    pub max: Vec<f64>,
}

impl Workspace {
    /// A box with `min < max` in every coordinate.
    pub fn new(min: Vec<f64>, max: Vec<f64>) -> Result<Self, ModelError> {
        if min.len() != max.len() {
            return Err(ModelError::WorkspaceShape {
                min: min.len(),
                max: max.len(),
            });
        }
        if let Some(r) =
            (0..min.len()).find(|&r| min[r].partial_cmp(&max[r]).is_none_or(|o| o.is_ge()))
        {
            return Err(ModelError::WorkspaceInverted {
                coordinate: r,
                min: min[r],
                max: max[r],
            });
        }
        Ok(Workspace { min, max })
    }

    /// Whether a point lies in the closed box, up to [`Workspace::slack`].
    pub fn contains(&self, p: &[f64]) -> bool {
        self.furthest_outside(p).1 <= self.slack()
    }

    /// How far outside the box a point may be and still count as inside: a relative
    /// `1e-12`, for rounding in exported coordinates and in integrated motions that end
    /// on a face.
    pub fn slack(&self) -> f64 {
        1e-12 * (1.0 + self.scale())
    }

    /// The largest absolute coordinate of the box's corners: the scale of rounding in
    /// coordinates inside it.
    pub fn scale(&self) -> f64 {
        self.min
            .iter()
            .chain(&self.max)
            .fold(0.0f64, |a, v| a.max(v.abs()))
    }

    /// The coordinate of stacked positions `x` furthest outside the box: `(index into x,
    /// distance outside)`, the distance 0 or negative when every robot is inside.
    ///
    /// ```
    /// use spectral_design::Workspace;
    /// let w = Workspace::new(vec![0.0, 0.0], vec![1.0, 1.0]).unwrap();
    /// assert_eq!(w.furthest_outside(&[0.5, 0.5, 1.25, 0.5]), (2, 0.25));
    /// ```
    pub fn furthest_outside(&self, x: &[f64]) -> (usize, f64) {
        let d = self.min.len();
        let mut worst = (0, f64::NEG_INFINITY);
        for (k, &v) in x.iter().enumerate() {
            let out = (self.min[k % d] - v).max(v - self.max[k % d]);
            if out > worst.1 {
                worst = (k, out);
            }
        }
        worst
    }

    /// Side lengths.
    pub fn sides(&self) -> Vec<f64> {
        self.min.iter().zip(&self.max).map(|(a, b)| b - a).collect()
    }

    /// The largest distance between two points of the box under `metric`.
    pub fn diameter(&self, metric: Metric) -> f64 {
        metric.distance(&self.min, &self.max)
    }
}

/// The spacing and workspace constraints of a target.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Constraints {
    /// Minimum distance between any two robots, under the target's metric (0 = none).
    pub spacing: f64,
    /// Box every robot must stay in, if any.
    pub workspace: Option<Workspace>,
}

impl Constraints {
    /// The worst violation of the constraints by a formation (0 when all hold): the
    /// spacing shortfall `r − min_ij ‖x_i − x_j‖` and the largest distance outside the box.
    pub fn violation(&self, formation: &Formation, metric: Metric) -> f64 {
        let mut worst: f64 = 0.0;
        if self.spacing > 0.0 {
            worst = worst.max(self.spacing - formation.min_distance(metric).0);
        }
        if let Some(w) = &self.workspace {
            for i in 0..formation.n() {
                for (r, &v) in formation.position(i).iter().enumerate() {
                    worst = worst.max(w.min[r] - v).max(v - w.max[r]);
                }
            }
        }
        worst
    }
}

/// Relative floor for comparisons of exactly given numbers: what floating point can
/// resolve in an eigendecomposition of a small matrix, with room to spare.
pub const NUMERICAL: f64 = 1e-9;

/// Values written to more decimals than this are taken as given to full precision: their
/// rounding (`10^-10` or less) is below the numerical floor [`NUMERICAL`] anyway.
pub const EXACT_FROM_DECIMALS: u32 = 10;

/// How precisely a target's numbers are known.
///
/// Read from the text as written (`0.500000` has six decimals, `0.5` one), or set by the
/// target's `tolerance` field. The paper prints its spectra to two decimals, rounded or
/// truncated, so a value written to `d` decimals is taken as known to `±10^-d`.
///
/// ```
/// use spectral_design::Target;
/// let t = Target::from_json(r#"{"dim": 2, "c": 1, "metric": "l2", "n": 7,
///     "moments": [0.000000, 0.500000, 0.000000, 0.100000]}"#).unwrap();
/// assert_eq!((t.precision.decimals, t.precision.delta), (Some(6), 1e-6));
/// let t = Target::from_json(r#"{"dim": 2, "c": 1, "metric": "l2",
///     "eigenvalues": [-0.5, 0.5], "tolerance": 0.02}"#).unwrap();
/// assert_eq!((t.precision.decimals, t.precision.delta), (None, 0.02));
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Precision {
    /// Decimal places the values are written to, when inferred from the text and below
    /// [`EXACT_FROM_DECIMALS`].
    pub decimals: Option<u32>,
    /// Uncertainty of each value: `10^-decimals`, the `tolerance` field, or 0 for values
    /// given to full precision.
    pub delta: f64,
    /// Whether `delta` is the target's own `tolerance` field rather than inferred.
    pub from_tolerance_field: bool,
}

impl Precision {
    /// Values given to full precision.
    pub const EXACT: Precision = Precision {
        decimals: None,
        delta: 0.0,
        from_tolerance_field: false,
    };

    /// The precision of values written with these numbers of decimals: the largest one
    /// decides, since a list printed to `d` places may end in zeros that were dropped.
    ///
    /// ```
    /// use spectral_design::model::target::Precision;
    /// assert_eq!(Precision::from_decimals(&[0, 2, 1]).delta, 0.01);
    /// assert_eq!(Precision::from_decimals(&[16, 2]), Precision::EXACT);
    /// ```
    pub fn from_decimals(decimals: &[u32]) -> Precision {
        let worst = decimals
            .iter()
            .copied()
            .max()
            .unwrap_or(EXACT_FROM_DECIMALS);
        if worst >= EXACT_FROM_DECIMALS {
            return Precision::EXACT;
        }
        Precision {
            decimals: Some(worst),
            delta: 10f64.powi(-(worst as i32)),
            from_tolerance_field: false,
        }
    }

    /// The precision a target's `tolerance` field states (`0` means full precision).
    pub fn from_tolerance(tolerance: f64) -> Precision {
        Precision {
            decimals: None,
            delta: tolerance,
            from_tolerance_field: true,
        }
    }

    /// A sentence for the report.
    pub fn explanation(&self, what: &str) -> String {
        match (self.decimals, self.from_tolerance_field) {
            (_, true) if self.delta > 0.0 => format!(
                "the target's `tolerance` field says the {what} are known to ±{:e}; every \
                 condition allows that uncertainty, propagated to the moments",
                self.delta
            ),
            (Some(d), false) => format!(
                "the {what} are written to {d} decimal place(s), so each is taken as known to \
                 ±{:e} (rounded or truncated, as the paper prints them; a `tolerance` field \
                 overrides this); every condition allows that uncertainty, propagated to the \
                 moments",
                self.delta
            ),
            _ => format!(
                "the {what} are given to full precision; conditions allow only a relative \
                 numerical tolerance of {NUMERICAL:e}"
            ),
        }
    }
}

/// A number as written in a target file: its value and its decimal places.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Written {
    value: f64,
    decimals: u32,
}

impl Written {
    /// The decimal places of a JSON number as written: the digits after the point, less
    /// the exponent (`1.5e-3` has four, `12` and `1e2` none).
    fn decimals_of(text: &str) -> u32 {
        let body = text.trim_start_matches(['-', '+']);
        let (mantissa, exponent) = match body.find(['e', 'E']) {
            Some(k) => (&body[..k], body[k + 1..].parse::<i64>().unwrap_or(0)),
            None => (body, 0),
        };
        let fraction = mantissa.split_once('.').map_or(0, |(_, f)| f.len() as i64);
        (fraction - exponent).clamp(0, 400) as u32
    }
}

impl Serialize for Written {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_f64(self.value)
    }
}

impl<'de> Deserialize<'de> for Written {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        use serde::de::Error;
        // The raw text is the only place the decimals survive: a parsed 0.500000 is 0.5.
        let raw = Box::<serde_json::value::RawValue>::deserialize(d)?;
        let text = raw.get().trim();
        if !text.starts_with(['-', '0', '1', '2', '3', '4', '5', '6', '7', '8', '9']) {
            return Err(D::Error::custom(format!(
                "invalid type: `{}`, expected a number",
                shorten(text)
            )));
        }
        let value: f64 = text
            .parse()
            .map_err(|_| D::Error::custom(format!("`{}` is not a number", shorten(text))))?;
        if !value.is_finite() {
            return Err(D::Error::custom(format!(
                "number out of range: `{}`",
                shorten(text)
            )));
        }
        Ok(Written {
            value,
            decimals: Written::decimals_of(text),
        })
    }
}

/// At most 40 characters of a piece of JSON, for an error message.
fn shorten(text: &str) -> String {
    let one_line: String = text.split_whitespace().collect::<Vec<_>>().join(" ");
    match one_line.char_indices().nth(40) {
        Some((k, _)) => format!("{}…", &one_line[..k]),
        None => one_line,
    }
}

/// The number of moments the gradient flow matches unless told otherwise, for `flow`
/// and the pipeline alike: the paper's relaxation of its Example 1. Measured with the BDF
/// integrator (docs/controller.md): on the hexagon `s = 4` ends nearer the target
/// spectrum than `s = 7` on every seed, and the full cost of the 10-robot example is too
/// stiff for any error-controlled integrator.
pub const DEFAULT_FLOW_MOMENTS: usize = 4;

/// The most robots a target may have. A network of `n` robots is held as dense `n × n`
/// matrices of doubles (`8n²` bytes each, 800 MB at this limit), and the gradient keeps
/// about ten of them, which is what a machine of this project's kind (24 GB) can hold.
pub const MAX_ROBOTS: usize = 10_000;

/// What the target asks for.
#[derive(Debug, Clone, PartialEq)]
pub enum Spec {
    /// A formation whose spectrum is wanted; it is its own certificate of realizability.
    Formation(Formation),
    /// The full spectrum, ascending.
    Eigenvalues(Vec<f64>),
    /// The moments `m_1..m_s`, `s ≤ n`.
    Moments(Vec<f64>),
}

/// A validated target.
///
/// ```
/// use spectral_design::Target;
/// let t = Target::from_json(r#"{"dim": 2, "c": 1, "metric": "l2",
///     "eigenvalues": [-0.5, 0.5]}"#).unwrap();
/// assert_eq!((t.n, t.moments_available(), t.flow_moments()), (2, 2, 2));
/// let err = Target::from_json(r#"{"dim": 2, "c": 1, "metric": "l2"}"#).unwrap_err();
/// assert!(err.to_string().contains("exactly one of"));
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct Target {
    /// Display name.
    pub name: Option<String>,
    /// Dimension, decay constant and metric.
    pub model: NetworkModel,
    /// Number of robots.
    pub n: usize,
    /// What is to be matched.
    pub spec: Spec,
    /// How many moments the moment-based costs match (`s`, 1..=n), when the file says.
    /// Without it the designer matches every moment available and the flow
    /// [`DEFAULT_FLOW_MOMENTS`] of them ([`Target::flow_moments`]).
    pub moments_to_match: Option<usize>,
    /// Spacing and workspace.
    pub constraints: Constraints,
    /// How precisely the given eigenvalues or moments are known ([`Precision::EXACT`] for
    /// a formation).
    pub precision: Precision,
}

/// The file as written, before validation.
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct TargetFile {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    name: Option<String>,
    dim: usize,
    c: f64,
    metric: Metric,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    matrix: Option<NetworkMatrix>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    range: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    n: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    formation: Option<Vec<Vec<f64>>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    eigenvalues: Option<Vec<Written>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    moments: Option<Vec<Written>>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    tolerance: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    moments_to_match: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    spacing: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    workspace: Option<Workspace>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    objective: Option<Objective>,
}

/// An optimization objective a target file can ask for instead of a spectrum.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Objective {
    /// Maximize the algebraic connectivity `λ₂(L)` under the spacing and the workspace:
    /// the fastest-consensus formation ([`crate::design::connectivity`]).
    MaxAlgebraicConnectivity,
}

impl Objective {
    /// The name used in target files.
    pub fn name(self) -> &'static str {
        match self {
            Objective::MaxAlgebraicConnectivity => "max_algebraic_connectivity",
        }
    }
}

/// A validated objective target: `n` robots under a model and constraints, and what to
/// maximize.
///
/// ```
/// use spectral_design::model::target::{Job, Objective};
/// let job = Job::from_json(r#"{"objective": "max_algebraic_connectivity", "n": 7,
///     "dim": 2, "c": 1, "metric": "l2", "spacing": 1}"#).unwrap();
/// let Job::Objective(t) = job else { unreachable!() };
/// assert_eq!((t.n, t.objective), (7, Objective::MaxAlgebraicConnectivity));
/// ```
#[derive(Debug, Clone, PartialEq)]
pub struct ObjectiveTarget {
    /// Display name.
    pub name: Option<String>,
    /// Dimension, decay constant and metric; the matrix is the Laplacian.
    pub model: NetworkModel,
    /// Number of robots.
    pub n: usize,
    /// What to maximize.
    pub objective: Objective,
    /// Spacing (positive) and workspace.
    pub constraints: Constraints,
}

impl ObjectiveTarget {
    /// The display name: its `name`, or what it asks for. No `n`: every report puts
    /// it beside the name.
    pub fn display_name(&self) -> String {
        self.name
            .clone()
            .unwrap_or_else(|| self.objective.name().to_string())
    }

    /// A Laplacian formation target for `formation` under this target's model and
    /// constraints, so that a designed formation can be fed back to `check`.
    pub fn formation_json(&self, formation: &Formation, name: &str) -> serde_json::Value {
        formation_file(&self.model, &self.constraints, None, formation, name)
    }
}

/// What a target file asks for: a spectrum ([`Target`]) or an objective
/// ([`ObjectiveTarget`]).
#[derive(Debug, Clone, PartialEq)]
pub enum Job {
    /// A spectrum to realize.
    Spectrum(Box<Target>),
    /// An objective to maximize.
    Objective(ObjectiveTarget),
}

impl Job {
    /// Load and validate a target file of either kind.
    pub fn load(path: &Path) -> Result<Job, TargetError> {
        let text = read_json_file(path)?;
        Job::from_json(&text).map_err(|problem| TargetError {
            path: path.to_path_buf(),
            problem,
        })
    }

    /// Parse and validate a target of either kind from JSON text.
    pub fn from_json(text: &str) -> Result<Job, TargetProblem> {
        let file: TargetFile = serde_json::from_str(text)?;
        match file.objective {
            Some(objective) => Target::validate_objective(file, objective).map(Job::Objective),
            None => Target::validate(file).map(|t| Job::Spectrum(Box::new(t))),
        }
    }
}

/// Lengths in a target live on the scale 1/c, and the code works with c·x and with
/// squared distances: a length beyond 1e100/c (with c ≤ 1e100, beyond 1e100 times the
/// scale) would leave the range of a double there, so it is refused.
fn within_length_range(what: &'static str, v: f64, c: f64) -> Result<(), TargetProblem> {
    if (v * c).abs() > 1e100 {
        return Err(TargetProblem::LengthOutOfRange {
            what,
            value: v,
            limit: 1e100 / c,
        });
    }
    Ok(())
}

/// Read a JSON file into a string, with the errors a user can act on.
pub(crate) fn read_json_file(path: &Path) -> Result<String, TargetError> {
    let wrap = |problem| TargetError {
        path: path.to_path_buf(),
        problem,
    };
    if path.is_dir() {
        return Err(wrap(TargetProblem::Directory));
    }
    let text = std::fs::read_to_string(path).map_err(|e| wrap(TargetProblem::Io(e)))?;
    if text.trim().is_empty() {
        return Err(wrap(TargetProblem::Empty));
    }
    Ok(text)
}

impl Target {
    /// Load and validate a target file.
    pub fn load(path: &Path) -> Result<Target, TargetError> {
        let text = read_json_file(path)?;
        Target::from_json(&text).map_err(|problem| TargetError {
            path: path.to_path_buf(),
            problem,
        })
    }

    /// Parse and validate a target from JSON text.
    pub fn from_json(text: &str) -> Result<Target, TargetProblem> {
        let file: TargetFile = serde_json::from_str(text)?;
        Target::validate(file)
    }

    fn validate_objective(
        file: TargetFile,
        objective: Objective,
    ) -> Result<ObjectiveTarget, TargetProblem> {
        let model = NetworkModel::new(file.dim, file.c, file.metric)?;
        if file.formation.is_some() || file.eigenvalues.is_some() || file.moments.is_some() {
            return Err(TargetProblem::ObjectiveWithData);
        }
        if file.tolerance.is_some() {
            return Err(TargetProblem::ObjectiveField("tolerance"));
        }
        if file.moments_to_match.is_some() {
            return Err(TargetProblem::ObjectiveField("moments_to_match"));
        }
        if file.matrix == Some(NetworkMatrix::Adjacency) {
            return Err(TargetProblem::ObjectiveMatrix);
        }
        if file.range.is_some() {
            return Err(TargetProblem::ObjectiveField("range"));
        }
        let n = file.n.ok_or(TargetProblem::ObjectiveWithoutN)?;
        if n > MAX_ROBOTS {
            return Err(TargetProblem::TooManyRobots { n });
        }
        if n < 2 {
            return Err(ModelError::TooFewRobots(n).into());
        }
        let constraints = Self::constraints_of(&file, model.c)?;
        if constraints.spacing <= 0.0 {
            return Err(TargetProblem::ObjectiveSpacing);
        }
        Ok(ObjectiveTarget {
            name: file.name,
            model: model.with_matrix(NetworkMatrix::Laplacian),
            n,
            objective,
            constraints,
        })
    }

    fn validate(file: TargetFile) -> Result<Target, TargetProblem> {
        if file.objective.is_some() {
            return Err(TargetProblem::ObjectiveNotSpectrum);
        }
        let model = NetworkModel::new(file.dim, file.c, file.metric)?
            .with_matrix(file.matrix.unwrap_or_default())
            .with_range(file.range)?;
        let given = [
            file.formation.is_some(),
            file.eigenvalues.is_some(),
            file.moments.is_some(),
        ];
        if given.iter().filter(|g| **g).count() != 1 {
            return Err(TargetProblem::DataChoice);
        }
        let (spec, n, decimals) = Self::spec_of(&file)?;
        if let Some(given_n) = file.n
            && given_n != n
        {
            return Err(TargetProblem::RobotCount { given: given_n, n });
        }
        let available = match &spec {
            Spec::Moments(m) => m.len(),
            _ => n,
        };
        if let Some(s) = file.moments_to_match
            && !(1..=available).contains(&s)
        {
            return Err(TargetProblem::MomentsToMatch { s, available });
        }
        let precision = match (file.tolerance, &spec) {
            (Some(_), Spec::Formation(_)) => {
                return Err(TargetProblem::ToleranceOnFormation);
            }
            (Some(t), _) if !(t.is_finite() && t >= 0.0) => {
                return Err(TargetProblem::Tolerance(t));
            }
            (Some(t), _) => Precision::from_tolerance(t),
            (None, Spec::Formation(_)) => Precision::EXACT,
            (None, _) => Precision::from_decimals(&decimals),
        };
        Ok(Target {
            name: file.name.clone(),
            model,
            n,
            spec,
            moments_to_match: file.moments_to_match,
            constraints: Self::constraints_of(&file, model.c)?,
            precision,
        })
    }

    /// What the file asks for, the number of robots it describes, and the decimals each
    /// given eigenvalue or moment is written to.
    fn spec_of(file: &TargetFile) -> Result<(Spec, usize, Vec<u32>), TargetProblem> {
        let too_many = |n: usize| TargetProblem::TooManyRobots { n };
        let split = |w: &[Written]| -> (Vec<f64>, Vec<u32>) {
            (
                w.iter().map(|v| v.value).collect(),
                w.iter().map(|v| v.decimals).collect(),
            )
        };
        let (spec, n, decimals) = if let Some(rows) = &file.formation {
            if rows.len() > MAX_ROBOTS {
                return Err(too_many(rows.len()));
            }
            if let Some(i) = rows.iter().position(|r| r.len() != file.dim) {
                return Err(ModelError::RaggedRow {
                    robot: i,
                    len: rows[i].len(),
                    dim: file.dim,
                }
                .into());
            }
            // Before the rows fix the dimension: an empty list would read as `dim` 0.
            if rows.len() < 2 {
                return Err(ModelError::TooFewRobots(rows.len()).into());
            }
            let f = Formation::from_rows(rows)?;
            for v in f.coords() {
                within_length_range("a formation coordinate", *v, file.c)?;
            }
            if let Some((i, j)) = f.coincident_pair() {
                return Err(TargetProblem::Coincident { i, j });
            }
            let n = f.n();
            (Spec::Formation(f), n, Vec::new())
        } else if let Some(written) = &file.eigenvalues {
            if written.len() < 2 {
                return Err(TargetProblem::TooFewEigenvalues(written.len()));
            }
            if written.len() > MAX_ROBOTS {
                return Err(too_many(written.len()));
            }
            let (mut l, decimals) = split(written);
            l.sort_by(f64::total_cmp);
            let n = l.len();
            (Spec::Eigenvalues(l), n, decimals)
        } else {
            let written = file.moments.as_deref().unwrap_or_default();
            let n = file.n.ok_or(TargetProblem::MomentsWithoutN)?;
            if n > MAX_ROBOTS {
                return Err(too_many(n));
            }
            if written.is_empty() {
                return Err(TargetProblem::NoMoments);
            }
            if written.len() > n {
                return Err(TargetProblem::TooManyMoments {
                    given: written.len(),
                    n,
                });
            }
            let (m, decimals) = split(written);
            (Spec::Moments(m), n, decimals)
        };
        if n < 2 {
            return Err(ModelError::TooFewRobots(n).into());
        }
        Ok((spec, n, decimals))
    }

    /// The spacing and workspace of the file; `c` is the validated decay constant.
    fn constraints_of(file: &TargetFile, c: f64) -> Result<Constraints, TargetProblem> {
        let spacing = file.spacing.unwrap_or(0.0);
        if spacing < 0.0 {
            return Err(TargetProblem::Spacing(spacing));
        }
        within_length_range("`spacing`", spacing, c)?;
        let workspace = match &file.workspace {
            None => None,
            Some(w) => {
                if w.min.len() != file.dim || w.max.len() != file.dim {
                    return Err(TargetProblem::WorkspaceDimension {
                        min: w.min.len(),
                        max: w.max.len(),
                        dim: file.dim,
                    });
                }
                for v in w.min.iter().chain(&w.max) {
                    within_length_range("a `workspace` bound", *v, c)?;
                }
                Some(Workspace::new(w.min.clone(), w.max.clone())?)
            }
        };
        Ok(Constraints { spacing, workspace })
    }

    /// How many moments the target determines: `n`, or the `s` moments a truncated
    /// target gives.
    pub fn moments_available(&self) -> usize {
        match &self.spec {
            Spec::Moments(m) => m.len(),
            _ => self.n,
        }
    }

    /// How many moments the gradient flow matches by default: the target's
    /// `moments_to_match`, else `min(`[`DEFAULT_FLOW_MOMENTS`]`, available)`.
    pub fn flow_moments(&self) -> usize {
        self.moments_to_match
            .unwrap_or(DEFAULT_FLOW_MOMENTS.min(self.moments_available()))
    }

    /// The target's display name: its `name`, or a description of what it holds. No
    /// `n`: every report puts it beside the name (an unnamed target's header read
    /// "spectrum target, n = 7 (n = 7)").
    pub fn display_name(&self) -> String {
        self.name.clone().unwrap_or_else(|| {
            let what = match self.spec {
                Spec::Formation(_) => "formation",
                Spec::Eigenvalues(_) => "spectrum",
                Spec::Moments(_) => "moments",
            };
            format!("{what} target")
        })
    }

    /// A target-schema JSON document for `formation` under this target's model and
    /// constraints, so an exported formation can be fed back to `check`.
    pub fn formation_json(&self, formation: &Formation, name: &str) -> serde_json::Value {
        formation_file(
            &self.model,
            &self.constraints,
            self.moments_to_match,
            formation,
            name,
        )
    }
}

/// A formation target file under `model` and `constraints`.
fn formation_file(
    model: &NetworkModel,
    constraints: &Constraints,
    moments_to_match: Option<usize>,
    formation: &Formation,
    name: &str,
) -> serde_json::Value {
    let file = TargetFile {
        name: Some(name.to_string()),
        dim: model.dim,
        c: model.c,
        metric: model.metric,
        // Written only for the Laplacian, so adjacency exports stay as they were.
        matrix: (!model.matrix.is_adjacency()).then_some(model.matrix),
        range: model.range,
        n: Some(formation.n()),
        formation: Some(formation.rows()),
        eigenvalues: None,
        moments: None,
        moments_to_match,
        tolerance: None,
        spacing: (constraints.spacing > 0.0).then_some(constraints.spacing),
        workspace: constraints.workspace.clone(),
        objective: None,
    };
    serde_json::to_value(file).expect("a target file always serializes")
}

/// Load a start formation: either a bare array of rows, or an object with a `formation`
/// field (a target file with a formation qualifies).
///
/// ```
/// let dir = tempfile::tempdir().unwrap();
/// let p = dir.path().join("start.json");
/// std::fs::write(&p, "[[0, 0], [1, 0]]").unwrap();
/// let f = spectral_design::model::target::load_formation(&p).unwrap();
/// assert_eq!(f.n(), 2);
/// ```
pub fn load_formation(path: &Path) -> Result<Formation, TargetError> {
    let wrap = |problem| TargetError {
        path: path.to_path_buf(),
        problem,
    };
    let text = read_json_file(path)?;
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| wrap(TargetProblem::Json(e)))?;
    let rows = match &value {
        serde_json::Value::Array(_) => Some(value),
        serde_json::Value::Object(map) => map.get("formation").cloned(),
        _ => None,
    }
    .ok_or_else(|| wrap(TargetProblem::NotAFormation))?;
    let rows: Vec<Vec<f64>> =
        serde_json::from_value(rows).map_err(|e| wrap(TargetProblem::FormationRows(e)))?;
    let f = Formation::from_rows(&rows).map_err(|e| wrap(TargetProblem::Model(e)))?;
    if let Some((i, j)) = f.coincident_pair() {
        return Err(wrap(TargetProblem::Coincident { i, j }));
    }
    Ok(f)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn problem(json: &str) -> String {
        Target::from_json(json).unwrap_err().to_string()
    }

    #[test]
    fn rejects_schema_violations() {
        let base = r#""dim": 2, "c": 1, "metric": "l2""#;
        assert!(
            problem(&format!(
                "{{{base}, \"eigenvalues\": [0.5, -0.5], \"x\": 1}}"
            ))
            .contains("unknown field")
        );
        assert!(problem(&format!("{{{base}, \"formation\": [[0,0],[1]]}}")).contains("robot 1"));
        assert!(
            problem(&format!("{{{base}, \"formation\": [[0,0],[0,0]]}}")).contains("same position")
        );
        assert!(problem(&format!("{{{base}, \"moments\": [0, 1]}}")).contains("needs `n`"));
        assert!(
            problem(&format!("{{{base}, \"n\": 2, \"moments\": [0, 1, 0]}}")).contains("at most n")
        );
        assert!(
            problem(&format!(
                "{{{base}, \"eigenvalues\": [0.5, -0.5], \"n\": 3}}"
            ))
            .contains("disagrees")
        );
        assert!(
            problem(&format!(
                "{{{base}, \"eigenvalues\": [0.5, -0.5], \"moments_to_match\": 3}}"
            ))
            .contains("outside 1..=2")
        );
        assert!(
            problem(&format!(
                "{{{base}, \"eigenvalues\": [0.5, -0.5], \"spacing\": -1}}"
            ))
            .contains("spacing")
        );
        assert!(problem(&format!(
            "{{{base}, \"eigenvalues\": [0.5, -0.5], \"workspace\": {{\"min\": [0, 0], \"max\": [1]}}}}"
        ))
        .contains("expected dim"));
        assert!(problem(&format!(
            "{{{base}, \"eigenvalues\": [0.5, -0.5], \"workspace\": {{\"min\": [0, 2], \"max\": [1, 1]}}}}"
        ))
        .contains("inverted"));
        assert!(
            problem(r#"{"dim": 4, "c": 1, "metric": "l2", "eigenvalues": [1, -1]}"#)
                .contains("dim must be")
        );
        for (c, extra, what) in [
            ("2", r#", "spacing": 1e300"#, "`spacing`"),
            (
                "1e-50",
                r#", "workspace": {"min": [0, -1e151], "max": [1, 1]}"#,
                "a `workspace` bound",
            ),
        ] {
            let p = problem(&format!(
                r#"{{"dim": 2, "c": {c}, "metric": "l2", "eigenvalues": [1, -1]{extra}}}"#
            ));
            assert!(p.starts_with(what) && p.contains("beyond ±1e100/c"), "{p}");
        }
        let p = problem(r#"{"dim": 1, "c": 1, "metric": "l2", "formation": [[0], [1e101]]}"#);
        assert!(p.contains("a formation coordinate is 1e101"), "{p}");
        for c in ["0", "1e-320", "1e-101", "2e100", "-1"] {
            let p = problem(&format!(
                r#"{{"dim": 2, "c": {c}, "metric": "l2", "eigenvalues": [1, -1]}}"#
            ));
            assert!(p.contains("c must be a number in [1e-100, 1e100]"), "{p}");
            // One short line, not the 320 digits of a subnormal.
            assert!(p.len() < 120, "{p}");
        }
        assert!(
            problem(r#"{"dim": 2, "c": 1, "metric": "l3", "eigenvalues": [1, -1]}"#)
                .contains("unknown variant")
        );
        assert!(
            problem(r#"{"dim": 2, "c": 1, "metric": "l2", "eigenvalues": [1]}"#)
                .contains("at least 2")
        );
    }

    #[test]
    fn formation_json_round_trips() {
        let t = Target::from_json(
            r#"{"dim": 1, "c": 2, "metric": "l1", "formation": [[0], [1.5]], "spacing": 0.5}"#,
        )
        .unwrap();
        let Spec::Formation(f) = &t.spec else {
            unreachable!()
        };
        let again = Target::from_json(&t.formation_json(f, "copy").to_string()).unwrap();
        assert_eq!(again.spec, t.spec);
        assert_eq!(again.constraints, t.constraints);
        assert_eq!(again.model, t.model);
    }
}
