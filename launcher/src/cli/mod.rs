//! The launcher's command line: its flags and one function per subcommand; the binary
//! parses and calls [`run`].

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use crate::experiment::{self, default_copies, default_steps, EnvSpec};
use crate::faults::{Fault, FaultPlan};
use crate::paper::{SeedPlan, PAPER_ENVS};
use crate::progress::Progress;
use crate::run::{self, Outcome, RunConfig};
use crate::settings::check_training_budget;
use crate::summary;
use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use env_server::cli::EnvArgs;
use protocol::CommMode;
use protocol::Keys;

mod analyze;
mod eval;
mod grid;
mod replay;
mod router;
mod up;

use analyze::AnalyzeArgs;
use eval::EvalArgs;
use grid::{CompactArgs, ExperimentArgs};
use replay::ReplayArgs;
use router::RouterArgs;
pub(crate) use up::endpoints;
use up::{run_id, ExtraArgs, FaultArgs, UpArgs};

#[derive(Parser)]
#[command(
    name = "launcher",
    version = bus::build_info::version(env!("CARGO_PKG_VERSION")),
    about = "Train and evaluate ClusterComm teams: one env-server process and one process per agent on a zenoh bus"
)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
    /// On an error, print its causes one per line and where it came from (a backtrace);
    /// also CLUSTERCOMM_DEBUG=1. Without it an error is one message, whatever
    /// RUST_BACKTRACE says.
    #[arg(long, global = true)]
    verbose: bool,
}

#[derive(Subcommand)]
enum Command {
    /// Train a team, evaluate it, and write the run folder.
    Up(Box<UpArgs>),
    /// Evaluate the trained agents of a run folder (each in its own process, no learning).
    Eval(EvalArgs),
    /// Let the trained agents of a run play a few episodes (separate processes,
    /// read-only checkpoints) and draw them: an animated GIF and PNG frames.
    Replay(ReplayArgs),
    /// What each message means: the trained agents play evaluation episodes (separate
    /// processes, read-only checkpoints) and analysis.md, analysis.json and figures give
    /// per agent codebook usage, message entropy and the mutual information (bias
    /// corrected, with a permutation null) between its message and each ground-truth
    /// variable of the environment.
    Analyze(AnalyzeArgs),
    /// Run a grid of environments × communication modes × seeds (each cell a real
    /// multi-process run), resumably, and write results.md/.csv/.json and the curves.
    Experiment(Box<ExperimentArgs>),
    /// Write the compact records of an experiment's finished runs (config, summary, the
    /// binned training curve, reduced agent metrics: a few KB a run) to another folder, from
    /// which `experiment --report-only --out DEST` rebuilds the tables and curves.
    Compact(CompactArgs),
    /// A zenoh router for runs across hosts (what `zenohd -c FILE` runs, from the same
    /// zenoh as the binaries, for hosts without zenohd): e.g. `launcher router
    /// --zenoh-config deploy/zenohd.json5`, then every process `--mode client --connect
    /// tcp/<router>:7447`.
    Router(RouterArgs),
    // --- launcher bench (launcher/src/bench.rs) ---
    /// Measure this machine: raw zenoh round trip, lock-step latency and acting throughput,
    /// training throughput, PPO update time, peak memory, against the targets.
    Bench(crate::bench::BenchArgs),
    /// The far end of the bench's raw zenoh round trip (started by `launcher bench`).
    #[command(hide = true)]
    ZenohEcho(crate::bench::EchoArgs),
    // --- end launcher bench ---
}

impl Cli {
    /// Parses the process's arguments (exits with clap's message on an error): as
    /// `Cli::parse`, except that `up --resume` needs no `--env` (the run's folder has it).
    pub fn parse_args() -> Self {
        use clap::{CommandFactory, FromArgMatches};
        let cmd = Self::command().mut_subcommand("up", |up| {
            up.mut_arg("env", |a| {
                // Required, as clap's own `required` would say it, unless resuming.
                a.required(false)
                    .required_unless_present("resume")
                    .default_value("")
            })
        });
        let matches = cmd.get_matches();
        Self::from_arg_matches(&matches).unwrap_or_else(|e| e.exit())
    }
}

/// Whether errors are shown with their details: `--verbose` or `CLUSTERCOMM_DEBUG` set
/// (to anything but `0` or nothing).
fn debug_errors(verbose: bool) -> bool {
    verbose || std::env::var_os("CLUSTERCOMM_DEBUG").is_some_and(|v| !v.is_empty() && v != "0")
}

/// An error as the user reads it: `error: ` and the message with its causes on one line
/// (the messages carry their hints); with `debug`, anyhow's report: the causes one per
/// line and the backtrace.
pub fn error_report(e: &anyhow::Error, debug: bool) -> String {
    if debug {
        format!("Error: {e:?}")
    } else {
        format!("error: {e:#}")
    }
}

/// The binary's `main`: runs `cli` and prints an error as [`error_report`] does, exit
/// status 1.
pub fn main(cli: Cli) -> std::process::ExitCode {
    let debug = debug_errors(cli.verbose);
    if debug && std::env::var_os("RUST_LIB_BACKTRACE").is_none() {
        // Before any thread starts: anyhow captures backtraces from here on.
        std::env::set_var("RUST_LIB_BACKTRACE", "1");
    }
    match run(cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{}", error_report(&e, debug));
            std::process::ExitCode::FAILURE
        }
    }
}

/// Runs the command line `cli`: installs the zenoh thread layout, logging and signal
/// handlers, then the subcommand.
pub fn run(cli: Cli) -> Result<()> {
    // Everything the launcher starts runs on this machine: the one-thread receive path
    // (bus::LOCKSTEP_RUNTIME) for it and, by inheritance, for its children.
    let runtime = bus::init_zenoh_runtime();
    bus::init_tracing("warn,zenoh=error");
    tracing::debug!(zenoh_runtime = %runtime, "zenoh thread layout");
    let cancel = Arc::new(AtomicBool::new(false));
    let c = cancel.clone();
    bus::on_signals(move || c.store(true, Ordering::Relaxed))
        .context("installing signal handlers")?;
    match cli.command {
        Command::Up(a) => up::up(*a, &cancel),
        Command::Eval(a) => eval::eval(a, &cancel),
        Command::Replay(a) => replay::replay(a, &cancel),
        Command::Analyze(a) => analyze::analyze(a, &cancel),
        Command::Experiment(a) => grid::experiment(*a, &cancel),
        Command::Compact(a) => grid::compact(&a),
        Command::Router(a) => router::router(a, &cancel),
        // --- launcher bench ---
        Command::Bench(a) => crate::bench::run(&a, &cancel),
        Command::ZenohEcho(a) => crate::bench::echo(&a, &cancel),
        // --- end launcher bench ---
    }
}

pub(super) fn run_with_progress(
    cfg: &RunConfig,
    cancel: &Arc<AtomicBool>,
    quiet: bool,
) -> Result<Outcome> {
    let keys = Keys::new(&cfg.run_id)?;
    // The launcher watches the run from its own zenoh peer, connected to the env server.
    let session = bus::open(&bus::ZenohArgs {
        connect: vec![cfg.listen.clone()],
        ..Default::default()
    })
    .ok();
    let mut progress = Progress::new(session.as_ref(), &keys, cfg.steps, cfg.eval_episodes, quiet);
    let outcome = run::launch(cfg, cancel, &mut progress);
    drop(progress);
    if let Some(s) = session {
        bus::close(s, Duration::from_secs(1));
    }
    outcome
}

/// `YYYYmmdd-HHMMSS` in UTC, without a date crate.
pub(super) fn chrono_like_now() -> String {
    let secs = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs())
        .unwrap_or(0);
    let (days, rem) = (secs / 86_400, secs % 86_400);
    let (h, m, s) = (rem / 3600, rem % 3600 / 60, rem % 60);
    // Civil date from days since 1970-01-01 (Howard Hinnant's algorithm).
    let z = days as i64 + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let y = yoe + era * 400;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let mo = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = if mo <= 2 { y + 1 } else { y };
    format!("{y:04}{mo:02}{d:02}-{h:02}{m:02}{s:02}")
}

/// `--device`: `cpu`, `cuda` or `cuda:N` (the agents check that libtorch sees that GPU).
pub(super) fn parse_device(s: &str) -> Result<String, String> {
    let gpu = s.strip_prefix("cuda:").map(|n| n.parse::<usize>().is_ok());
    if s == "cpu" || s == "cuda" || gpu == Some(true) {
        Ok(s.to_owned())
    } else {
        Err(format!(
            "expected cpu, cuda or cuda:N (N a GPU index), got {s:?}"
        ))
    }
}

/// The agents' `--device` flag, if not the default.
pub(super) fn device_arg(device: &str) -> Option<String> {
    (device != "cpu").then(|| format!("--device={device}"))
}

#[cfg(test)]
mod tests {
    use super::eval::check_checkpoints;
    use super::{device_arg, parse_device, RunConfig};

    #[test]
    fn an_agent_without_a_checkpoint_is_named_before_an_evaluation() {
        let dir = tempfile::tempdir().unwrap();
        let cfg: RunConfig = serde_json::from_value(serde_json::json!({
            "run_id": "x", "env": env_server::cli::EnvArgs::named("closedrooms", Some(2)),
            "agents": 2, "comm": "cluster", "steps": 512, "copies": 16, "seed": 0,
            "eval_episodes": 10, "listen": "tcp/127.0.0.1:1", "agent_listen": [],
            "run_dir": dir.path(), "agent_args": [], "env_args": [], "resume": false,
            "bin_dir": "/"
        }))
        .unwrap();
        let ckpt = |k: usize| {
            let d = dir
                .path()
                .join(format!("agent-{k}/checkpoints/ckpt-00000001"));
            std::fs::create_dir_all(&d).unwrap();
            for f in [protocol::layout::TENSORS, protocol::layout::STATE] {
                std::fs::write(d.join(f), b"x").unwrap();
            }
        };
        let msg = check_checkpoints(&cfg).unwrap_err().to_string();
        assert!(msg.contains("agent 0, agent 1 have no checkpoint"), "{msg}");
        ckpt(0);
        let msg = check_checkpoints(&cfg).unwrap_err().to_string();
        assert!(msg.contains("agent 1 has no checkpoint"), "{msg}");
        assert!(!msg.contains("agent 0"), "{msg}");
        assert!(msg.contains("agent-1/checkpoints"), "{msg}");
        assert!(msg.contains("launcher up"), "{msg}");
        ckpt(1);
        check_checkpoints(&cfg).expect("both agents have a checkpoint");
    }

    #[test]
    fn an_unknown_mode_is_refused_with_the_known_ones() {
        use clap::Parser;
        for args in [
            &[
                "launcher",
                "up",
                "--env",
                "closedrooms",
                "--comm",
                "telepathy",
            ][..],
            &[
                "launcher",
                "experiment",
                "--comm",
                "cluster,telepathy",
                "--out",
                "x",
            ],
            &["launcher", "bench", "--comm", "clusters"],
        ] {
            let err = super::Cli::try_parse_from(args)
                .err()
                .expect("refused")
                .to_string();
            assert!(
                err.contains("telepathy") || err.contains("clusters"),
                "{args:?}: {err}"
            );
            assert!(err.contains("cluster-spherical"), "{args:?}: {err}");
        }
    }

    #[test]
    fn a_user_error_is_one_message_without_a_backtrace() {
        let e = anyhow::anyhow!("No space left on device")
            .context("writing /r/agent-0/metrics.csv")
            .context("the run failed");
        let plain = super::error_report(&e, false);
        assert_eq!(
            plain,
            "error: the run failed: writing /r/agent-0/metrics.csv: No space left on device"
        );
        let debug = super::error_report(&e, true);
        assert!(debug.contains("Caused by:"), "{debug}");
        assert!(debug.lines().count() > 3, "{debug}");
    }

    #[test]
    fn device_values_are_checked_and_the_default_is_not_passed_on() {
        for ok in ["cpu", "cuda", "cuda:0", "cuda:3"] {
            assert_eq!(parse_device(ok).as_deref(), Ok(ok));
        }
        for bad in ["gpu", "cuda:", "cuda:-1", "CPU", ""] {
            assert!(parse_device(bad).is_err(), "{bad:?}");
        }
        assert_eq!(device_arg("cpu"), None);
        assert_eq!(device_arg("cuda:1").as_deref(), Some("--device=cuda:1"));
    }
}
