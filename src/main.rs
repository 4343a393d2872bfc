fn main() -> std::process::ExitCode {
    lampshade::cli::main()
}
