//! `agent`: one ClusterComm agent process — its own learner, on the bus.

mod node;

use agent::config::Origin;
use anyhow::Result;
use clap::parser::ValueSource;
use clap::{CommandFactory, FromArgMatches};

fn main() -> Result<()> {
    bus::init_tracing("info,zenoh=warn");
    let matches = node::Args::command().get_matches();
    let args = node::Args::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    // Where --comm came from, for the message of an agent that does not fit its run.
    let comm = match matches.value_source("comm") {
        Some(ValueSource::CommandLine) => Origin::Flag,
        _ => Origin::Default,
    };
    node::run(args, comm)
}
