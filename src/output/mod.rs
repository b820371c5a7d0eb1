//! Output: files written atomically ([`export`]), SVG charts ([`plot`]) and the animated
//! viewer ([`viewer`]).

pub mod export;
pub mod plot;
pub mod viewer;
