//! # spectral-design
//!
//! Design mobile-robot formations whose communication network has a chosen adjacency
//! spectrum, after Zavlanos, Preciado and Jadbabaie, *Spectral Control of Mobile Robot
//! Networks*.
//!
//! The pipeline, one module per stage, over shared mathematics:
//!
//! | stage | module |
//! |---|---|
//! | target files | [`target`] |
//! | design: eigenvalues ↔ moments, realizability | [`design`] |
//! | optimize: offline multi-start designer | [`optimize`] |
//! | control: the paper's gradient flow | [`control`] |
//! | direct: design-then-go (alignment, Hungarian assignment) | [`direct`] |
//! | compare: the whole pipeline and sweeps | [`pipeline`] |
//! | moving robots: integration loop, path statistics | [`motion`] |
//! | safety: the control-barrier-function filter | [`safety`] |
//! | shared mathematics: network, spectrum, costs and gradients | [`network`], [`spectrum`], [`costs`] |
//! | SVG plots | [`plot`] |
//! | output files, written atomically | [`export`] |
//!
//! ```
//! use spectral_design::{design, Target};
//! let t = Target::from_json(r#"{"dim": 2, "c": 1, "metric": "l2",
//!     "formation": [[0, 0], [1, 0], [0, 1]]}"#).unwrap();
//! let report = design::check(&t);
//! assert_eq!(report.verdict, design::Verdict::Realizable);
//! ```
#![warn(missing_docs)]

pub mod control;
pub mod costs;
pub mod design;
pub mod direct;
pub mod error;
pub mod export;
pub mod motion;
pub mod network;
pub mod optimize;
pub mod pipeline;
pub mod plot;
pub mod safety;
pub mod spectrum;
pub mod target;

pub use error::{ModelError, SpectrumError, TargetError, TargetProblem};
pub use network::{Formation, Metric, NetworkModel};
pub use spectrum::Spectrum;
pub use target::{Constraints, Target, Workspace};
