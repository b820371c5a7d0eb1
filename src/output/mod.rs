//! Output: files written atomically ([`export`]) and SVG charts ([`plot`]).

pub mod export;
pub mod plot;
