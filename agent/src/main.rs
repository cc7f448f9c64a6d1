//! `agent`: one ClusterComm agent process — its own learner, on the bus.

use std::sync::Arc;
use std::time::Duration;

use agent::config::Origin;
use agent::node::{Args, Cancel, ZenohAgentBus};
use anyhow::{Context, Result};
use clap::parser::ValueSource;
use clap::{CommandFactory, FromArgMatches};

fn main() -> Result<()> {
    // Before anything else (threads, libtorch): the numerics are pinned by the
    // environment the libraries read when they start, so this may restart the process.
    agent::numerics::pin_or_reexec().context("restarting with pinned numerics")?;
    bus::init_tracing("info,zenoh=warn");
    let matches = Args::command().get_matches();
    let args = Args::from_arg_matches(&matches).unwrap_or_else(|e| e.exit());
    // Where --comm came from, for the message of an agent that does not fit its run.
    let comm = match matches.value_source("comm") {
        Some(ValueSource::CommandLine) => Origin::Flag,
        _ => Origin::Default,
    };
    bus::build_info::log_start("agent");
    agent::numerics::log_start();
    let cancel = Cancel::new();
    let on_signal = cancel.clone();
    bus::on_signals(move || on_signal.cancel()).context("installing signal handlers")?;
    let bus = Arc::new(ZenohAgentBus::open(&args.zenoh, &args.run, args.id)?);
    let result = agent::node::run(args.to_config(comm), bus.clone(), &cancel);
    bus.close(Duration::from_secs(2));
    Ok(result?)
}
