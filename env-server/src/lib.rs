//! The ClusterComm environment server: a small gridworld engine, the four environments of
//! the paper ([`envs`]), B copies stepped together ([`vec_env::VecEnv`]), random-policy
//! rollouts and benchmarks ([`rollout`]), the lock-step server ([`server`]) that
//! serves them to agent processes over zenoh, and pictures of their states
//! ([`picture`]).
//!
//! Everything but [`zenoh_bus`] works in-process without zenoh; a [`server::Server`] takes
//! its transport as a [`server::ServerBus`] (outgoing) and [`server::Event`]s handed to
//! [`server::Server::handle`] (incoming).

// A library logs through `tracing`; printing is for the binaries, and a stray debug print
// fails clippy.
#![cfg_attr(not(test), deny(clippy::print_stdout, clippy::print_stderr))]

pub mod cli;
pub mod envs;
pub mod error;
pub mod latency;
pub mod picture;
pub mod rollout;
pub mod server;
pub mod vec_env;
pub mod zenoh_bus;

pub use error::{Error, Result};
