//! The `jm2d-service` command line, built inside this package so that the integration tests can
//! find it with `env!("CARGO_BIN_EXE_jm2d-test-service")` (cargo only exposes a package's own
//! binaries to its tests). Same `main` as `jm2d-service`: `jm2d_service::cli::run`.
fn main() -> anyhow::Result<()> {
    jm2d_service::cli::run(std::env::args_os())
}
