//! The `lampshade` command: the command line is the binary's own (clap and indicatif stay out of the
//! library's API); everything it runs lives in the library.

mod cli;

fn main() -> std::process::ExitCode {
    cli::main()
}
