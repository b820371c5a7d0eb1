//! Links the system OpenBLAS, which provides the BLAS and LAPACK that Clarabel's PSD cone
//! and `model::spectrum`'s large eigendecompositions call (Cargo.toml says why this is
//! not left to `openblas-src`). pkg-config finds it where it is installed off the linker's
//! default path (and prints the link lines itself); otherwise `-lopenblas` is tried as
//! is, which finds Debian's libopenblas-dev.
fn main() {
    println!("cargo::rerun-if-changed=build.rs");
    if pkg_config::Config::new().probe("openblas").is_err() {
        println!("cargo::rustc-link-lib=dylib=openblas");
    }
}
