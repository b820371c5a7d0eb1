//! Motion: how robots get to a formation.
//!
//! - [`costs`]: the spectral costs and their gradients (the paper's moment cost and
//!   barrier, weighted moments, eigenvalues).
//! - [`flow`]: the paper's gradient controller `u = −∇(f_s + b_s)` ([`Controller`]).
//! - [`decentralized`]: the same law computed robot by robot from neighbours' messages
//!   and consensus on the moments.
//! - [`direct`]: design-then-go: align the designed formation, assign robots, drive.
//! - [`safety`]: the control-barrier-function filter both motions can run through.
//! - [`motion`]: the integration loop they share (stiff and explicit methods, sampled
//!   trajectories, path statistics over every step).

pub mod costs;
pub mod decentralized;
pub mod direct;
pub mod flow;
mod lu;
pub mod motion;
pub mod safety;

pub use costs::SpectralCost;
pub use flow::{Controller, CostKind, FlowError, FlowReport, FlowSettings};
pub use motion::{Ending, Integrator, MotionReport};
pub use safety::SafetyFilter;
