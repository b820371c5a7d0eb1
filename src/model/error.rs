//! Error types of the library. Each message is one line, so the CLI can print it after
//! the file name and exit with code 2.

use std::path::PathBuf;

use thiserror::Error;

/// An error and its causes on one line, `error: cause: cause`, for reports and
/// command lines (each error here prints only its own part, never its source's).
///
/// ```
/// use spectral_design::control::FlowError;
/// use spectral_design::model::error::{SpectrumError, one_line};
/// let e = FlowError::NoSpectrum(SpectrumError::Truncated { s: 4, n: 7 });
/// assert_eq!(
///     one_line(&e),
///     "the eigenvalue cost needs the full target spectrum: the target gives only 4 of its \
///      n = 7 moments, which do not determine the eigenvalues"
/// );
/// ```
pub fn one_line(e: &dyn std::error::Error) -> String {
    let mut text = e.to_string();
    let mut cause = e.source();
    while let Some(c) = cause {
        text.push_str(": ");
        text.push_str(&c.to_string());
        cause = c.source();
    }
    text.replace('\n', " ")
}

/// A network model or formation that cannot exist.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ModelError {
    /// `dim` outside 1..=3.
    #[error("dim must be 1, 2 or 3, got {0}")]
    Dimension(usize),
    /// `c` outside [`crate::NetworkModel::C_RANGE`].
    #[error("c must be a number in [1e-100, 1e100], got {0:e}")]
    DecayConstant(f64),
    /// A communication range that is not a finite number `> 0`.
    #[error("range must be a finite number > 0, got {0}")]
    Range(f64),
    /// Stacked coordinates whose length is not a multiple of the dimension.
    #[error("{len} coordinates do not split into rows of dim = {dim}")]
    Ragged {
        /// Number of coordinates.
        len: usize,
        /// Dimension.
        dim: usize,
    },
    /// A row of a formation with the wrong length.
    #[error("robot {robot} has {len} coordinates, expected dim = {dim}")]
    RaggedRow {
        /// Robot index (0-based).
        robot: usize,
        /// Its number of coordinates.
        len: usize,
        /// The expected dimension.
        dim: usize,
    },
    /// Workspace corners of different lengths.
    #[error("workspace min has {min} coordinates but max has {max}")]
    WorkspaceShape {
        /// Coordinates of `min`.
        min: usize,
        /// Coordinates of `max`.
        max: usize,
    },
    /// A workspace with `min ≥ max` (or NaN) in a coordinate.
    #[error(
        "workspace is inverted or empty in coordinate {coordinate}: min {min} is not below max {max}"
    )]
    WorkspaceInverted {
        /// The coordinate.
        coordinate: usize,
        /// Its lower bound.
        min: f64,
        /// Its upper bound.
        max: f64,
    },
    /// Fewer than two robots.
    #[error("a formation needs at least 2 robots, got {0}")]
    TooFewRobots(usize),
    /// A NaN or infinite coordinate.
    #[error("robot {robot} coordinate {coordinate} is not a finite number")]
    NonFinite {
        /// Robot index (0-based).
        robot: usize,
        /// Coordinate index (0-based).
        coordinate: usize,
    },
}

/// A setting out of its range, from a constructor or a `with_*` builder. The `name` is
/// the setting as the library calls it; front ends map it to their own spelling.
#[derive(Debug, Clone, PartialEq, Error)]
#[non_exhaustive]
pub enum SettingError {
    /// A number that must be finite and positive.
    #[error("{name} must be a finite number > 0, got {value}")]
    NotPositive {
        /// The setting.
        name: &'static str,
        /// The value given.
        value: f64,
    },
    /// A number that must be finite and non-negative.
    #[error("{name} must be a finite number ≥ 0, got {value}")]
    Negative {
        /// The setting.
        name: &'static str,
        /// The value given.
        value: f64,
    },
    /// A number above its largest meaningful value.
    #[error("{name} must be at most {max}, got {value}")]
    TooLarge {
        /// The setting.
        name: &'static str,
        /// The largest value allowed.
        max: f64,
        /// The value given.
        value: f64,
    },
    /// A count outside its range.
    #[error("{name} must be {}, got {value}", count_range(*min, *max))]
    Count {
        /// The setting.
        name: &'static str,
        /// The smallest count allowed.
        min: usize,
        /// The largest count allowed.
        max: usize,
        /// The count given.
        value: usize,
    },
    /// Parts built for different dimensions.
    #[error("{what} is for dim = {got}, expected dim = {expected}")]
    Dimension {
        /// The part.
        what: &'static str,
        /// Its dimension.
        got: usize,
        /// The dimension it is used with.
        expected: usize,
    },
    /// A list of the wrong length.
    #[error("{name} has {got} entries, expected {expected}")]
    Length {
        /// The setting.
        name: &'static str,
        /// Entries given.
        got: usize,
        /// Entries expected.
        expected: usize,
    },
}

fn count_range(min: usize, max: usize) -> String {
    if max == usize::MAX {
        format!("at least {min}")
    } else {
        format!("in {min}..={max}")
    }
}

impl SettingError {
    /// `value` if it is finite and > 0.
    pub fn positive(name: &'static str, value: f64) -> Result<f64, SettingError> {
        if value.is_finite() && value > 0.0 {
            Ok(value)
        } else {
            Err(SettingError::NotPositive { name, value })
        }
    }

    /// `value` if it is finite and ≥ 0.
    pub fn non_negative(name: &'static str, value: f64) -> Result<f64, SettingError> {
        if value.is_finite() && value >= 0.0 {
            Ok(value)
        } else {
            Err(SettingError::Negative { name, value })
        }
    }

    /// `value` if it is in `min..=max`.
    pub fn count(
        name: &'static str,
        value: usize,
        min: usize,
        max: usize,
    ) -> Result<usize, SettingError> {
        if (min..=max).contains(&value) {
            Ok(value)
        } else {
            Err(SettingError::Count {
                name,
                min,
                max,
                value,
            })
        }
    }

    /// `value` if it is at least `min` (no upper limit).
    pub fn at_least(name: &'static str, value: usize, min: usize) -> Result<usize, SettingError> {
        Self::count(name, value, min, usize::MAX)
    }
}

/// The inverse map from moments to eigenvalues failed.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum SpectrumError {
    /// No moments given.
    #[error("no moments given")]
    Empty,
    /// A NaN or infinite moment.
    #[error("moment m_{index} is not a finite number")]
    NonFinite {
        /// 1-based moment order.
        index: usize,
    },
    /// The characteristic polynomial has genuinely complex roots.
    #[error(
        "the moments admit no real spectrum: the characteristic polynomial has complex roots \
         (largest imaginary part {max_imag:.3e}; real parts miss the moments by {residual:.3e})"
    )]
    NoRealSpectrum {
        /// Largest imaginary part among the roots.
        max_imag: f64,
        /// Relative moment mismatch of the real parts.
        residual: f64,
    },
    /// Full moments without an exactly real spectrum, and none within their rounding.
    #[error("{why}; the nearest real spectrum misses a moment by {worst:.3e} times its tolerance")]
    NoNearbyRealSpectrum {
        /// Why the exact inverse map failed.
        why: Box<SpectrumError>,
        /// The nearest real spectrum's worst moment error, in units of its tolerance.
        worst: f64,
    },
    /// Full moments without an exactly real spectrum, whose miss proves nothing: it is
    /// within ten times the tolerance, or within ten times the same search's miss on the
    /// moments of the real spectrum it found nearest, which have one by construction.
    /// Power sums of many clustered eigenvalues (the Laplacian of 24 robots) are at the
    /// edge of its numerical reach.
    #[error(
        "{why}; the nearest real spectrum found misses a moment by {worst:.3e} times its \
         tolerance, and the same search misses the moments of that real spectrum itself by \
         {reach:.3e} times: a miss this close to the search's numerical reach is no proof"
    )]
    BeyondReach {
        /// Why the exact inverse map failed.
        why: Box<SpectrumError>,
        /// The nearest real spectrum's worst moment error, in units of its tolerance.
        worst: f64,
        /// The same search's worst error on that spectrum's own moments.
        reach: f64,
    },
    /// Truncated moments `m_1..m_s` with `s < n` do not determine the eigenvalues.
    #[error(
        "the target gives only {s} of its n = {n} moments, which do not determine the eigenvalues"
    )]
    Truncated {
        /// Moments given.
        s: usize,
        /// Robots.
        n: usize,
    },
    /// Neither eigenvalue solver converged on the characteristic polynomial.
    #[error(
        "the roots of the characteristic polynomial (degree {n}) could not be computed: the \
         eigenvalue iteration on its companion matrix did not converge"
    )]
    RootsDidNotConverge {
        /// Degree of the polynomial.
        n: usize,
    },
}

/// A target file that cannot be used, with the file it came from. Its message is the
/// path; the problem is its source ([`one_line`] prints both).
#[derive(Debug, Error)]
#[error("{}", path.display())]
pub struct TargetError {
    /// The file.
    pub path: PathBuf,
    /// What is wrong with it.
    #[source]
    pub problem: TargetProblem,
}

/// What is wrong with a target (or start) file.
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum TargetProblem {
    /// The file could not be read.
    #[error("cannot read file")]
    Io(#[from] std::io::Error),
    /// The file is a directory.
    #[error("is a directory, expected a JSON file")]
    Directory,
    /// The file is empty.
    #[error("file is empty")]
    Empty,
    /// Malformed JSON, or fields of the wrong type, missing or unknown.
    #[error(transparent)]
    Json(#[from] serde_json::Error),
    /// The model or formation is impossible.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// A start file that is neither an array of rows nor an object with `formation`.
    #[error("expected an array of rows or an object with a `formation` field")]
    NotAFormation,
    /// A `formation` that is not rows of numbers.
    #[error("`formation`")]
    FormationRows(#[source] serde_json::Error),
    /// Not exactly one of `formation`, `eigenvalues` and `moments`.
    #[error("give exactly one of `formation`, `eigenvalues` or `moments`")]
    DataChoice,
    /// An `objective` target read where a spectrum target was expected.
    #[error("this target asks for an `objective`, not a spectrum")]
    ObjectiveNotSpectrum,
    /// An `objective` given together with a spectrum to match.
    #[error("an `objective` target takes no `formation`, `eigenvalues` or `moments`")]
    ObjectiveWithData,
    /// An `objective` without `n`.
    #[error("an `objective` target needs `n`, the number of robots")]
    ObjectiveWithoutN,
    /// A field an `objective` target has no use for.
    #[error("`{0}` has no meaning for an `objective` target")]
    ObjectiveField(&'static str),
    /// The connectivity objective under the adjacency matrix.
    #[error(
        "`max_algebraic_connectivity` is about the Laplacian: leave out `matrix` or set it to \"laplacian\""
    )]
    ObjectiveMatrix,
    /// The connectivity objective without a positive spacing.
    #[error(
        "`max_algebraic_connectivity` needs `spacing` > 0: without it every robot at one point drives λ₂ towards n, and no formation attains it"
    )]
    ObjectiveSpacing,
    /// `n` given and different from the robots the data describes.
    #[error("`n` = {given} disagrees with the {n} robots the data describes")]
    RobotCount {
        /// The `n` written.
        given: usize,
        /// The robots the data describes.
        n: usize,
    },
    /// `moments_to_match` outside `1..=available`.
    #[error("`moments_to_match` = {s} is outside 1..={available}")]
    MomentsToMatch {
        /// The value written.
        s: usize,
        /// The moments the target determines.
        available: usize,
    },
    /// A `tolerance` on a formation target.
    #[error("`tolerance` applies to `eigenvalues` or `moments`; a formation is exact")]
    ToleranceOnFormation,
    /// A `tolerance` that is negative or not finite.
    #[error("`tolerance` must be a finite number ≥ 0, got {0}")]
    Tolerance(f64),
    /// More robots than [`crate::model::target::MAX_ROBOTS`].
    #[error(
        "n = {n} robots is more than this tool holds: the n × n matrices would take {:.1} GB \
         each; at most {} robots are supported",
        8.0 * (*n as f64).powi(2) / 1e9,
        crate::model::target::MAX_ROBOTS
    )]
    TooManyRobots {
        /// The robots asked for.
        n: usize,
    },
    /// Two robots of a formation target at the same position.
    #[error("robots {i} and {j} are at the same position (closer than 1e-150)")]
    Coincident {
        /// First robot (0-based).
        i: usize,
        /// Second robot (0-based).
        j: usize,
    },
    /// Fewer than two eigenvalues.
    #[error("`eigenvalues` needs at least 2 values (n ≥ 2), got {0}")]
    TooFewEigenvalues(usize),
    /// A moments target without `n`.
    #[error("a `moments` target needs `n`")]
    MomentsWithoutN,
    /// An empty `moments` list.
    #[error("`moments` is empty")]
    NoMoments,
    /// More moments than robots.
    #[error("{given} moments given but n = {n}: at most n moments determine the spectrum")]
    TooManyMoments {
        /// Moments given.
        given: usize,
        /// Robots.
        n: usize,
    },
    /// A negative spacing.
    #[error("`spacing` must be ≥ 0, got {0}")]
    Spacing(f64),
    /// Workspace corners with the wrong number of coordinates.
    #[error("workspace min/max have {min}/{max} coordinates, expected dim = {dim}")]
    WorkspaceDimension {
        /// Coordinates of `min`.
        min: usize,
        /// Coordinates of `max`.
        max: usize,
        /// The target's dimension.
        dim: usize,
    },
    /// A length beyond ±1e100/c.
    #[error(
        "{what} is {value:e}, beyond ±1e100/c = ±{limit:e}: lengths that far out leave the \
         range of a double"
    )]
    LengthOutOfRange {
        /// Which length.
        what: &'static str,
        /// Its value.
        value: f64,
        /// 1e100/c.
        limit: f64,
    },
}
