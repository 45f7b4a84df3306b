//! The `jm2d-service` command line built inside the sim package, so the sim's integration tests
//! can point `JM2D_SERVICE_BIN` at it via `env!("CARGO_BIN_EXE_jm2d-sim-service")` (cargo only
//! builds a package's own binaries for its tests). Same `main` as `jm2d-service`.
fn main() -> anyhow::Result<()> {
    jm2d_service::cli::run(std::env::args_os())
}
