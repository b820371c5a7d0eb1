//! The shared mathematics and data: robots and their network ([`network`]), spectra and
//! moments ([`spectrum`]), target files ([`target`]) and the errors of reading them
//! ([`error`]). Every stage of the pipeline builds on these; none of them knows about a
//! stage.

pub mod error;
pub mod neighbours;
pub mod network;
pub(crate) mod qp;
pub mod spectrum;
pub mod target;
