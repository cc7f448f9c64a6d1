//! The launcher: starts and supervises ClusterComm runs.
//!
//! [`run::launch`] starts one env-server process and N agent processes on an embedded
//! loopback zenoh setup (free ports, no multicast), follows the run on the bus for a
//! progress bar ([`progress`]), stops every child on Ctrl-C, reports a child's crash with
//! the tail of its log, and writes the run folder ([`summary`]). The launcher never takes
//! a shortcut around the bus: the children talk only over zenoh.

pub mod bench;
pub mod checkpoints;
pub mod child;
pub mod cli;
pub mod experiment;
pub mod faults;
pub mod folder;
pub mod paper;
pub mod pettingzoo;
pub mod progress;
pub mod records;
pub mod replay;
pub mod report;
pub mod resume;
pub mod run;
pub mod settings;
pub mod stats;
pub mod summary;
