//! `agent`: one ClusterComm agent process — its own learner, on the bus.

mod node;

use anyhow::Result;
use clap::Parser;

fn main() -> Result<()> {
    bus::init_tracing("info,zenoh=warn");
    node::run(node::Args::parse())
}
