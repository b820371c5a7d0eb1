//! Design, offline: from a target spectrum to a formation.
//!
//! - [`realizability`]: eigenvalues ↔ moments and the necessary conditions a spectrum
//!   must meet ([`check`]), with margins and a verdict.
//! - [`optimizer`]: the multi-start search ([`Designer`]) for formations with the
//!   spectrum, with Clarabel keeping spacing and workspace.
//! - [`connectivity`]: formations that maximize the Laplacian's algebraic connectivity
//!   `λ_2` under spacing and workspace, by iterated SDP (Kim–Mesbahi), with lattice and
//!   L-BFGS comparisons.

pub mod connectivity;
mod levenberg;
pub mod optimizer;
pub mod realizability;

pub use optimizer::{
    DesignError, DesignProgress, DesignReport, DesignSettings, Designer, LINE_ROUNDS, SearchCost,
};
pub use realizability::{CheckReport, Condition, TargetSpectrum, Verdict, check, check_spectrum};
