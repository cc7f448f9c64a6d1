//! `launcher`: run ClusterComm teams on one machine.

fn main() -> std::process::ExitCode {
    launcher::cli::main(launcher::cli::Cli::parse_args())
}
