//! No build step: the script exists so that `[build-dependencies]` can align the
//! features of `syn` with the toolkit's test build (Cargo.toml says why).
fn main() {}
