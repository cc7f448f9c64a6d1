//! `launcher`: run ClusterComm teams on one machine.

use clap::Parser;

fn main() -> anyhow::Result<()> {
    launcher::cli::run(launcher::cli::Cli::parse())
}
