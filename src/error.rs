//! Error types of the library. Each message is one line, so the CLI can print it after
//! the file name and exit with code 2.

use std::path::PathBuf;

use thiserror::Error;

/// A network model or formation that cannot exist.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ModelError {
    /// `dim` outside 1..=3.
    #[error("dim must be 1, 2 or 3, got {0}")]
    Dimension(usize),
    /// `c` outside [`crate::NetworkModel::C_RANGE`].
    #[error("c must be a number in [1e-100, 1e100], got {0:e}")]
    DecayConstant(f64),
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

/// A target file that cannot be used, with the file it came from.
#[derive(Debug, Error)]
#[error("{}: {problem}", path.display())]
pub struct TargetError {
    /// The file.
    pub path: PathBuf,
    /// What is wrong with it.
    pub problem: TargetProblem,
}

/// What is wrong with a target (or start) file.
#[derive(Debug, Error)]
pub enum TargetProblem {
    /// The file could not be read.
    #[error("cannot read file: {0}")]
    Io(#[from] std::io::Error),
    /// The file is a directory.
    #[error("is a directory, expected a JSON file")]
    Directory,
    /// The file is empty.
    #[error("file is empty")]
    Empty,
    /// Malformed JSON, or fields of the wrong type, missing or unknown.
    #[error("{0}")]
    Json(#[from] serde_json::Error),
    /// The model or formation is impossible.
    #[error("{0}")]
    Model(#[from] ModelError),
    /// Any other violated rule of the schema (docs/targets.md).
    #[error("{0}")]
    Invalid(String),
}
