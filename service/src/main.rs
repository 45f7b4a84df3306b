fn main() -> anyhow::Result<()> {
    jm2d_service::cli::run(std::env::args_os())
}
