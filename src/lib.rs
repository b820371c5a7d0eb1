//! # spectral-design
//!
//! Design mobile-robot formations whose communication network has a chosen adjacency
//! spectrum, after Zavlanos, Preciado and Jadbabaie, *Spectral Control of Mobile Robot
//! Networks*.
//!
//! The crate follows the pipeline, with the shared mathematics written once in
//! [`model`]:
//!
//! ```text
//!  target file ──► model::target ──► model::spectrum ──► design::check ──► verdict
//!                                                            │
//!                                          design::Designer ◄┘ (realizable or unknown)
//!                                                 │ formation
//!              control::flow (gradient flow) ◄────┼────► control::direct (design-then-go)
//!                         └──────── control::motion, control::safety ───────┘
//!                                                 │ motions
//!                                     pipeline (compare) ──► output (JSON, CSV, SVG)
//! ```
//!
//! | module | holds |
//! |---|---|
//! | [`model`] | robots and their network, spectra and moments (and the parallelism of their linear algebra, [`Parallelism`]), nearby pairs, target files, their errors |
//! | [`design`] | realizability check ([`design::check`]) and the offline designer ([`design::Designer`]) |
//! | [`control`] | spectral costs, the paper's controller ([`control::Controller`]), design-then-go, the safety filter, the integration loop |
//! | [`pipeline`] | the whole job on one target ([`pipeline::run`]) and sweeps over seeds |
//! | [`output`] | output files, written atomically, and SVG charts |
//!
//! The binary (`src/cli/`) is a thin layer over [`pipeline`] and the stages.
//!
//! ```
//! use spectral_design::{Target, Verdict, check};
//! let t = Target::from_json(r#"{"dim": 2, "c": 1, "metric": "l2",
//!     "formation": [[0, 0], [1, 0], [0, 1]]}"#).unwrap();
//! let report = check(&t);
//! assert_eq!(report.verdict, Verdict::Realizable);
//! ```
#![warn(missing_docs)]

pub mod control;
pub mod design;
pub mod model;
pub mod output;
pub mod pipeline;

pub use control::{Controller, FlowReport, FlowSettings, Integrator, SafetyFilter};
pub use design::{
    CheckReport, DesignReport, DesignSettings, Designer, TargetSpectrum, Verdict, check,
};
pub use model::error::{ModelError, SpectrumError, TargetError, TargetProblem};
pub use model::network::{Formation, Metric, NetworkMatrix, NetworkModel};
pub use model::spectrum::{Parallelism, Spectrum};
pub use model::target::{Constraints, Target, Workspace};
pub use pipeline::{PipelineReport, PipelineSettings};
