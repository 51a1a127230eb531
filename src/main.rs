fn main() -> std::process::ExitCode {
    mopo_rex::cli::main()
}
