//! `launcher`: run ClusterComm teams on one machine.

use clap::Parser;

fn main() -> std::process::ExitCode {
    launcher::cli::main(launcher::cli::Cli::parse())
}
