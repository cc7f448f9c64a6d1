//! `launcher bench`: the system's performance figures on this machine, measured in one run.
//!
//! [`run`] measures, one after the other and with nothing else of ours running:
//!
//! 1. the raw zenoh round trip between two processes on loopback ([`zenoh_rtt`]): this
//!    process pings a `launcher zenoh-echo` child ([`echo`]) with an observation-sized
//!    payload and times the action-sized reply, one in flight, no encoding — the floor of
//!    one lock-step — and the CPU time each end spends per round trip; then the same with
//!    two echoes (the fan-out of a 2-agent lock-step);
//! 2. acting only (agents started fresh, evaluation phase, nobody learns) on Bottleneck for
//!    each agents × copies of the grid: the lock-step latency (obs published → all actions
//!    in, measured by the env server), env steps per second, and each process's CPU time
//!    per lock-step (also as a multiple of the echo's per round trip);
//! 3. short training runs on Bottleneck with 2 agents, and the first rollouts of the
//!    README's job (`launcher up --agents 4 --env bottleneck`, its default 64 copies): env
//!    steps per second over the training phase (`summary.json`'s figure) and the PPO
//!    update time of each agent (`time/update_ms` of its `metrics.csv`);
//! 4. the peak resident memory (`VmHWM`) of every process: the env server reports its own
//!    in `env-stats.json`; the agents' is sampled from `/proc` while they run.
//!
//! Every run is a real one: [`crate::run::launch`] starts the `env-server` and `agent`
//! binaries, which talk only over zenoh. `--repeat R` measures it all R times and reports
//! every figure's median and range; `--baseline BIN_DIR` runs another build's bench after
//! each run and compares (`bench/baseline.rs`). [`BenchReport`] holds the figures under
//! stable JSON keys (`--json`); [`BenchReport::table`] is the human form, with the targets
//! of the issue next to the figures.

use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::run;
use crate::summary;

mod baseline;
mod procfs;
mod rtt;
mod runs;
mod stats;
mod table;
mod team;

use baseline::Baseline;
pub use baseline::{BaselineReport, Comparison, Range};
use procfs::{kb_to_mb, vm_hwm_kb};
pub use rtt::echo;
use rtt::zenoh_rtt;
use runs::{acting_run, training_run};
use stats::Pick;
use table::thousands;
pub use team::TeamFigure;

/// The environment every measurement runs on.
const ENV: &str = "bottleneck";
/// Round trips sent before the timed ones (connections, allocators and caches warm up).
const WARMUP_PINGS: usize = 200;
/// Target: lock-step latency (2 agents, B = 16) at most this multiple of the raw round trip.
const TARGET_LOCKSTEP_RATIO: f64 = 2.0;
/// Target: acting-only env steps per second with 2 agents and B = 64.
const TARGET_ACTING: f64 = 100_000.0;
/// Target: whole-system training env steps per second on Bottleneck with 2 agents.
const TARGET_TRAINING: f64 = 20_000.0;

/// Flags of `launcher bench`.
#[derive(clap::Args, Clone, Debug)]
pub struct BenchArgs {
    /// Print one JSON object with every figure instead of the tables.
    #[arg(long)]
    pub json: bool,
    /// A short run (well under a minute): acting with 2 agents at 16 and 64 copies,
    /// training with 2 agents at 64 copies and 2 rollouts of the 4-agent job, shorter
    /// phases; the figures are noisier.
    #[arg(long)]
    pub quick: bool,
    /// Communication mode of the agents in every run (the targets are for `cluster`, the
    /// project's own; `none` shows what the agent-to-agent messages cost).
    #[arg(long, value_enum, default_value = "cluster")]
    pub comm: protocol::CommMode,
    /// Seconds of each acting-only measurement [default: 4; --quick: 1.5].
    #[arg(long, value_name = "SECONDS")]
    pub acting_seconds: Option<f64>,
    /// Env steps of each 2-agent training measurement [default: 100000; --quick: 20000]
    /// (the 4-agent row trains for 3 rollouts, 2 with --quick).
    #[arg(long, value_name = "STEPS", value_parser = bus::parse_steps)]
    pub train_steps: Option<u64>,
    /// Timed round trips of the raw zenoh figure, the reference of the lock-step target
    /// [default: 5000, also with --quick: on a noisy machine a shorter sample can give a
    /// lower median, see docs/PERFORMANCE.md].
    #[arg(long, value_name = "N")]
    pub pings: Option<usize>,
    /// Keep the run folders of the measurements and bench.json in this new or empty
    /// folder [default: a temporary folder, removed at the end unless the bench fails].
    #[arg(long)]
    pub dir: Option<PathBuf>,
    /// Folder of the env-server and agent binaries [default: the launcher's own folder].
    #[arg(long)]
    pub bin_dir: Option<PathBuf>,
    /// A zenoh configuration file (JSON5) for every measured process (env server, agents,
    /// both ends of the round trip), to compare transport settings; the launcher's own
    /// progress watcher keeps the defaults.
    #[arg(long = "zenoh-config", value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Run the whole bench (or --quick) this many times and report every figure's median
    /// and its range over the runs; the targets are judged on the medians.
    #[arg(long, value_name = "R", default_value_t = 1)]
    pub repeat: usize,
    /// Team sizes of the big-team rows: LBF training runs, NoComm and ClusterComm, with
    /// the messages' deliveries per lock-step and CPU per delivery [default: 8,16; with
    /// --quick: none, unless given].
    #[arg(long, value_name = "N,N", value_delimiter = ',')]
    pub team: Option<Vec<usize>>,
    /// Env steps of each big-team run [default: 3 rollouts, 24576 at 64 copies; --quick:
    /// 2 rollouts].
    #[arg(long, value_name = "STEPS", value_parser = bus::parse_steps)]
    pub team_steps: Option<u64>,
    /// Measure only the big-team rows (no round trip, acting or training rows).
    #[arg(long)]
    pub team_only: bool,
    /// Folder of another build's launcher, env-server and agent binaries: run the same
    /// bench with them too (through their own `launcher bench`, alternating with this
    /// build's runs under --repeat) and compare figure by figure.
    #[arg(long, value_name = "BIN_DIR")]
    pub baseline: Option<PathBuf>,
}

/// Flags of the hidden `launcher zenoh-echo`: the far end of the raw round trip.
#[derive(clap::Args, Clone, Debug)]
pub struct EchoArgs {
    /// Run id of the bench (keys under cc/<run>/).
    #[arg(long)]
    pub run: String,
    /// The pinging process's endpoint.
    #[arg(long)]
    pub connect: String,
    /// Length of each reply in bytes (at least 16: the ping's sequence number and, where
    /// the ping asks for it, the echo's CPU time).
    #[arg(long)]
    pub pong_bytes: usize,
    /// Which agent's keys to answer on (the fan-out round trip starts one echo per agent).
    #[arg(long, default_value_t = 0)]
    pub agent: usize,
    /// Leave after this many seconds whatever happens (no orphan outlives a dead bench).
    #[arg(long, default_value_t = 120)]
    pub lifetime_s: u64,
    /// A zenoh configuration file (JSON5).
    #[arg(long = "zenoh-config", value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
}

/// The machine the figures were measured on.
#[derive(Clone, Debug, Serialize)]
pub struct Machine {
    /// CPUs this process may use.
    pub nproc: usize,
    /// `model name` of the first CPU in /proc/cpuinfo.
    pub cpu_model: String,
    /// 1-minute load average when the bench started (other work skews every figure).
    pub loadavg_start: f64,
    /// The same when it ended.
    pub loadavg_end: f64,
    /// Build profile of the launcher (`release` or `debug`).
    pub launcher_profile: String,
    /// Where the env-server and agent binaries came from.
    pub bin_dir: PathBuf,
    /// The zenoh configuration file of the measured processes (`None`: the defaults).
    pub zenoh_config: Option<PathBuf>,
    /// `ZENOH_RUNTIME` (zenoh's thread pools) as the children inherited it, if set.
    pub zenoh_runtime: Option<String>,
}

/// The raw round trip's setup.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RttSetup {
    /// Echo processes pinged at once (1: the plain round trip).
    pub echoes: usize,
    /// Timed round trips.
    pub samples: usize,
    /// Bytes of each ping (an encoded observation of 2 agents' Bottleneck with 16 copies).
    pub ping_bytes: usize,
    /// Bytes of each reply (an encoded action message for 16 copies).
    pub pong_bytes: usize,
}

/// CPU time (user + system, all threads) per round trip of the processes of a raw round
/// trip, µs, over the timed round trips (getrusage in each process).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct RttCpu {
    /// This process, which pinged, waited for the replies and timed them.
    pub pinger: f64,
    /// Each echo process (by agent key), which answered straight from its subscriber
    /// callback: a receive and a put, the least a lock-step costs an agent on the bus.
    pub echoes: Vec<f64>,
}

/// Peak resident memory of the processes of one run, MB (10^6 bytes).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct RunRss {
    /// The env server (its own `VmHWM` at the end of the run).
    pub env_server: f64,
    /// Each agent, by id (`VmHWM` sampled every 50 ms while it ran).
    pub agents: Vec<f64>,
}

/// CPU time of the processes of one run.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct RunCpu {
    /// The env server.
    pub env_server: f64,
    /// Each agent, by id.
    pub agents: Vec<f64>,
}

/// One acting-only measurement.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ActingFigure {
    /// Agents N.
    pub agents: usize,
    /// Copies B.
    pub copies: usize,
    /// Lock-steps timed.
    pub lock_steps: u64,
    /// Seconds timed.
    pub seconds: f64,
    /// Median lock-step latency (obs published → all actions in), µs.
    pub lockstep_us_p50: f64,
    /// 99th percentile of the same, µs.
    pub lockstep_us_p99: f64,
    /// Env steps (lock-steps × copies) per second.
    pub acting_env_steps_per_sec: f64,
    /// Actions that missed the env server's deadline (each costs a whole deadline).
    pub missed_actions: u64,
    /// CPU time (user + system, all threads) per timed lock-step, µs: what the lock-step
    /// costs whatever else runs on the machine.
    pub cpu_us_per_lock_step: RunCpu,
    /// `cpu_us_per_lock_step` of each process divided by the echo's CPU time per raw
    /// round trip (`zenoh_rtt_cpu_us_per_round_trip.echoes[0]`): how many times the bus's
    /// own floor each process spends per lock-step (0 where either was not measured).
    pub cpu_multiple_of_echo: RunCpu,
    /// Peak resident memory of the run's processes.
    pub peak_rss_mb: RunRss,
}

/// One training measurement.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TrainingFigure {
    /// Agents N.
    pub agents: usize,
    /// Copies B.
    pub copies: usize,
    /// Training env steps done.
    pub env_steps: u64,
    /// Seconds of the training phase.
    pub seconds: f64,
    /// Env steps per second over the training phase, updates included (`summary.json`).
    pub training_env_steps_per_sec: f64,
    /// Median PPO update time over every update of every agent, ms.
    pub ppo_update_ms: f64,
    /// Median PPO update time of each agent, ms.
    pub ppo_update_ms_per_agent: Vec<f64>,
    /// Updates each agent ran.
    pub updates_per_agent: Vec<u64>,
    /// Share of the training phase each agent spent in updates (mean over the agents).
    pub update_share: f64,
    /// Lock-step latency while everyone acted during training, median, µs.
    pub lockstep_us_p50: f64,
    /// The same, 99th percentile, µs.
    pub lockstep_us_p99: f64,
    /// Actions that missed the env server's deadline.
    pub missed_actions: u64,
    /// CPU time (user + system, all threads) per training env step, µs, updates
    /// included: what training costs whatever else runs on the machine.
    pub cpu_us_per_env_step: RunCpu,
    /// Peak resident memory of the run's processes.
    pub peak_rss_mb: RunRss,
}

/// The largest peak resident memory of each kind of process over the whole bench, MB.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct PeakRss {
    /// This process (the launcher, which also pinged and watched every run).
    pub launcher: f64,
    /// The largest env server.
    pub env_server: f64,
    /// The largest agent.
    pub agent: f64,
}

/// A target of the issue and how the figure measured here compares.
#[derive(Clone, Debug, Serialize)]
pub struct Target {
    /// What is compared.
    pub name: String,
    /// Agents N of the figure.
    pub agents: usize,
    /// Copies B of the figure.
    pub copies: usize,
    /// The figure.
    pub measured: f64,
    /// The bound.
    pub goal: f64,
    /// `max` (measured ≤ goal) or `min` (measured ≥ goal).
    pub kind: String,
    /// Whether the figure meets the bound.
    pub pass: bool,
    /// How many runs of the bench met the bound with their own figures (in a run's own
    /// targets: 1 or 0).
    pub runs_passing: usize,
}

/// The figures of one run of the bench; in [`BenchReport`] also their medians, minima and
/// maxima over the runs, under the same keys.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Figures {
    /// Median raw zenoh round trip, µs.
    pub zenoh_rtt_us_p50: f64,
    /// 99th percentile of the same, µs.
    pub zenoh_rtt_us_p99: f64,
    /// How the round trip was measured.
    pub zenoh_rtt: RttSetup,
    /// CPU time per round trip of the pinging and the echo process, µs.
    pub zenoh_rtt_cpu_us_per_round_trip: RttCpu,
    /// Median raw zenoh fan-out round trip: one ping to each of 2 echo processes, until
    /// both replied, µs. The bus's own floor for a lock-step of 2 agents (no env, no
    /// learner, no encoding).
    pub zenoh_fanout_us_p50: f64,
    /// 99th percentile of the same, µs.
    pub zenoh_fanout_us_p99: f64,
    /// How the fan-out round trip was measured.
    pub zenoh_fanout: RttSetup,
    /// CPU time per fan-out round of the pinging and each echo process, µs.
    pub zenoh_fanout_cpu_us_per_round_trip: RttCpu,
    /// Acting-only figures, one per agents × copies.
    pub acting: Vec<ActingFigure>,
    /// Training figures, one per agents × copies.
    pub training: Vec<TrainingFigure>,
    /// Big-team training figures (LBF), one per team size × method (none with --quick).
    #[serde(default)]
    pub team: Vec<TeamFigure>,
    /// Largest peak resident memory per kind of process.
    pub peak_rss_mb: PeakRss,
}

/// One run of the bench.
#[derive(Clone, Debug, Serialize)]
pub struct RunReport {
    /// Its figures.
    #[serde(flatten)]
    pub figures: Figures,
    /// The targets, judged on this run's figures.
    pub targets: Vec<Target>,
    /// 1-minute load average when the run started.
    pub loadavg_start: f64,
    /// Wall time of the run, seconds.
    pub wall_seconds: f64,
}

/// The smallest and the largest value of every figure over the runs.
#[derive(Clone, Debug, Serialize)]
pub struct Spread {
    /// Every figure's minimum.
    pub min: Figures,
    /// Every figure's maximum.
    pub max: Figures,
}

/// Everything `launcher bench` measured.
#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    /// The machine.
    pub machine: Machine,
    /// Whether this was `--quick`.
    pub quick: bool,
    /// Environment of the acting and training runs.
    pub env: String,
    /// Communication mode of the agents.
    pub comm: String,
    /// How many times the bench ran (`--repeat`).
    pub repeat: usize,
    /// Every figure, the median over the runs (with one run, that run's own): the keys of
    /// [`Figures`] at the top level.
    #[serde(flatten)]
    pub figures: Figures,
    /// The range of every figure over the runs.
    pub spread: Spread,
    /// The issue's targets, judged on the medians.
    pub targets: Vec<Target>,
    /// Each run's own figures and targets, in the order they ran.
    pub runs: Vec<RunReport>,
    /// The baseline's figures and the comparison (`--baseline`; null without one).
    pub baseline: Option<BaselineReport>,
    /// Wall time of the whole bench, seconds.
    pub wall_seconds: f64,
}

impl BenchReport {
    /// The report of `runs` (at least one): every figure's median, minimum and maximum over
    /// them, the targets judged on the medians; with a baseline, its runs' reports
    /// combined the same way and compared.
    fn of_runs(
        machine: Machine,
        quick: bool,
        comm: &str,
        runs: Vec<RunReport>,
        baseline: Option<(&Baseline, Vec<serde_json::Value>)>,
        wall_seconds: f64,
    ) -> Result<Self> {
        let values = runs
            .iter()
            .map(|r| serde_json::to_value(&r.figures))
            .collect::<Result<Vec<_>, _>>()?;
        let values: Vec<&serde_json::Value> = values.iter().collect();
        let pick = |p: Pick| -> Result<Figures> {
            serde_json::from_value(stats::combine(&values, p))
                .context("combining the figures of the runs")
        };
        let figures = pick(Pick::Median)?;
        let spread = Spread {
            min: pick(Pick::Min)?,
            max: pick(Pick::Max)?,
        };
        let baseline = match baseline {
            Some((b, reports)) => {
                let [median, min, max] = [
                    serde_json::to_value(&figures)?,
                    serde_json::to_value(&spread.min)?,
                    serde_json::to_value(&spread.max)?,
                ];
                Some(b.report(reports, [&median, &min, &max]))
            }
            None => None,
        };
        let mut targets = targets(figures.zenoh_rtt_us_p50, &figures.acting, &figures.training);
        targets.extend(team::targets(&figures.team));
        for t in &mut targets {
            t.runs_passing = runs
                .iter()
                .filter(|r| {
                    r.targets.iter().any(|u| {
                        u.name == t.name && u.agents == t.agents && u.copies == t.copies && u.pass
                    })
                })
                .count();
        }
        Ok(Self {
            machine,
            quick,
            env: ENV.into(),
            comm: comm.into(),
            repeat: runs.len(),
            spread,
            figures,
            targets,
            runs,
            baseline,
            wall_seconds,
        })
    }
}

/// Lock-steps of a Bottleneck agent's rollout: the agent's default `--num-steps` for
/// Bottleneck (`agent/src/config.rs`), which the training runs keep. A training phase
/// shorter than one rollout has no update to time.
const BOTTLENECK_ROLLOUT: u64 = 64;

/// Team size of the README's job, `launcher up --agents 4 --env bottleneck`.
const JOB_AGENTS: usize = 4;

/// One training measurement of a plan.
#[derive(Clone, Copy, Debug, PartialEq)]
struct TrainRow {
    agents: usize,
    copies: usize,
    /// Training budget, env steps.
    steps: u64,
}

/// What one bench measures: the grids and the lengths of the phases.
#[derive(Clone, Debug, PartialEq)]
struct Plan {
    repeat: usize,
    pings: usize,
    acting: Vec<(usize, usize)>,
    acting_seconds: f64,
    /// Budget of the 2-agent training rows, env steps.
    train_steps: u64,
    training: Vec<TrainRow>,
    /// Big-team rows: team size and method, in order.
    team: Vec<(usize, protocol::CommMode)>,
    /// Budget of each big-team row, env steps.
    team_steps: u64,
    /// Only the big-team rows (`--team-only`).
    team_only: bool,
}

impl Plan {
    fn new(a: &BenchArgs) -> Result<Self> {
        let (acting, pairs): (Vec<_>, &[usize]) = if a.quick {
            (vec![(2, 16), (2, 64)], &[64])
        } else {
            (
                [2, 4]
                    .iter()
                    .flat_map(|&n| [1, 16, 64].map(|b| (n, b)))
                    .collect(),
                &[16, 64],
            )
        };
        let train_steps = a
            .train_steps
            .unwrap_or(if a.quick { 20_000 } else { 100_000 });
        // The README's job: a few PPO updates are enough for its steady rate.
        let job_copies = crate::experiment::default_copies(ENV, JOB_AGENTS);
        let job_rollouts = if a.quick { 2 } else { 3 };
        let training = pairs
            .iter()
            .map(|&copies| TrainRow {
                agents: 2,
                copies,
                steps: train_steps,
            })
            .chain([TrainRow {
                agents: JOB_AGENTS,
                copies: job_copies,
                steps: job_rollouts * BOTTLENECK_ROLLOUT * job_copies as u64,
            }])
            .collect();
        let sizes = match &a.team {
            Some(s) => s.clone(),
            None if a.quick && !a.team_only => Vec::new(),
            None => team::TEAM_SIZES.to_vec(),
        };
        if let Some(&n) = sizes.iter().find(|&&n| !(2..=16).contains(&n)) {
            bail!("--team takes LBF team sizes from 2 to 16, got {n}");
        }
        if a.team_only && sizes.is_empty() {
            bail!("--team-only needs at least one --team size");
        }
        let team_copies = crate::experiment::default_copies(team::TEAM_ENV, 16) as u64;
        let team_rollout = protocol::defaults::rollout_steps(team::TEAM_ENV) as u64 * team_copies;
        let team_steps = a
            .team_steps
            .unwrap_or(if a.quick { 2 } else { 3 } * team_rollout);
        let p = Self {
            team: sizes
                .iter()
                .flat_map(|&n| team::TEAM_COMMS.map(|c| (n, c)))
                .collect(),
            team_steps,
            team_only: a.team_only,
            repeat: a.repeat,
            pings: a.pings.unwrap_or(5000),
            acting,
            acting_seconds: a.acting_seconds.unwrap_or(if a.quick { 1.5 } else { 4.0 }),
            train_steps,
            training,
        };
        if p.pings == 0 {
            bail!("--pings must be at least 1");
        }
        if p.repeat == 0 {
            bail!("--repeat must be at least 1");
        }
        if !(p.acting_seconds.is_finite() && p.acting_seconds > 0.0 && p.acting_seconds <= 3600.0) {
            bail!(
                "--acting-seconds must be between 0 and 3600, got {}",
                p.acting_seconds
            );
        }
        // A training phase shorter than one rollout (the agents' defaults: the training
        // runs pass no --num-steps) has no update to time.
        let copies = pairs.iter().copied().max().unwrap_or(1);
        crate::settings::Rollout::of(ENV, &[], copies)?.check(
            "--train-steps",
            train_steps,
            "no update time could be measured",
            "",
        )?;
        if !p.team.is_empty() {
            crate::settings::Rollout::of(team::TEAM_ENV, &[], team_copies as usize)?.check(
                "--team-steps",
                team_steps,
                "no big-team update would be measured",
                "",
            )?;
        }
        Ok(p)
    }

    fn stages(&self) -> usize {
        if self.team_only {
            return self.team.len();
        }
        2 + self.acting.len() + self.training.len() + self.team.len()
    }
}

/// Where the runs of one bench live, and what they share.
struct Ctx<'a> {
    dir: PathBuf,
    bin_dir: PathBuf,
    zenoh_config: Option<PathBuf>,
    comm: protocol::CommMode,
    cancel: &'a Arc<AtomicBool>,
    /// Which run of several this is (` run 2/3`), empty for a single run.
    label: String,
    stage: usize,
    stages: usize,
}

impl Ctx<'_> {
    fn announce(&mut self, what: &str) {
        self.stage += 1;
        eprintln!(
            "bench{} [{}/{}] {what}",
            self.label, self.stage, self.stages
        );
    }
}

/// `launcher bench`: measures everything, prints the tables (or the JSON object with
/// `--json`) on stdout and the progress on stderr.
pub fn run(a: &BenchArgs, cancel: &Arc<AtomicBool>) -> Result<()> {
    let plan = Plan::new(a)?;
    let baseline = a
        .baseline
        .as_deref()
        .map(|d| Baseline::new(d, a, &plan))
        .transpose()?;
    let (dir, temporary) = match &a.dir {
        Some(d) => {
            // Agents append to an existing metrics.csv: old rows would count as new.
            if std::fs::read_dir(d).is_ok_and(|mut e| e.next().is_some()) {
                bail!(
                    "--dir {} is not empty: give a new or empty folder",
                    d.display()
                );
            }
            (d.clone(), false)
        }
        None => (
            std::env::temp_dir().join(format!(
                "cc-bench-{}-{:08x}",
                std::process::id(),
                rand::random::<u32>()
            )),
            true,
        ),
    };
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let bin_dir = match &a.bin_dir {
        Some(d) => d.clone(),
        None => run::default_bin_dir()?,
    };
    let mut ctx = Ctx {
        dir: dir.clone(),
        bin_dir,
        zenoh_config: a.zenoh_config.clone(),
        comm: a.comm,
        cancel,
        label: String::new(),
        stage: 0,
        stages: plan.stages(),
    };
    match measure_all(&plan, a.quick, &dir, baseline.as_ref(), &mut ctx) {
        Ok(report) => {
            if temporary {
                let _ = std::fs::remove_dir_all(&dir);
            } else {
                summary::write_json(&dir.join("bench.json"), &report)?;
            }
            if a.json {
                println!("{}", serde_json::to_string_pretty(&report)?);
            } else {
                println!("{}", report.table());
            }
            Ok(())
        }
        Err(e) => Err(e.context(format!(
            "the bench failed; its run folders and logs are in {}",
            dir.display()
        ))),
    }
}

/// Runs the bench `plan.repeat` times, each followed by a run of the baseline where there is
/// one (each run in a folder of its own under `dir` when there are several: `run-<i>`,
/// `baseline-<i>`), and combines the runs.
fn measure_all(
    plan: &Plan,
    quick: bool,
    dir: &Path,
    baseline: Option<&Baseline>,
    ctx: &mut Ctx,
) -> Result<BenchReport> {
    let start = Instant::now();
    let loadavg_start = loadavg();
    let mut what = if plan.repeat > 1 {
        format!("{} runs of {} stages", plan.repeat, plan.stages())
    } else {
        format!("{} stages", plan.stages())
    };
    if baseline.is_some() {
        what.push_str(", each run followed by one of the baseline");
    }
    let nested = plan.repeat > 1 || baseline.is_some();
    eprintln!(
        "bench: {what} on {} CPUs (load average {loadavg_start:.2}); run folders in {}",
        nproc(),
        dir.display()
    );
    if loadavg_start > 0.5 * nproc() as f64 {
        eprintln!(
            "bench: warning: other processes keep the CPUs busy (load average {loadavg_start:.2} on {} CPUs); every figure will be lower than on an idle machine",
            nproc()
        );
    }
    let mut runs = Vec::with_capacity(plan.repeat);
    let mut baseline_runs = Vec::with_capacity(plan.repeat);
    for i in 1..=plan.repeat {
        if nested {
            ctx.dir = dir.join(format!("run-{i}"));
            ctx.label = format!(" run {i}/{}", plan.repeat);
            std::fs::create_dir_all(&ctx.dir)
                .with_context(|| format!("creating {}", ctx.dir.display()))?;
        }
        ctx.stage = 0;
        runs.push(measure(plan, ctx)?);
        if let Some(b) = baseline {
            let label = format!(" baseline run {i}/{}", plan.repeat);
            baseline_runs.push(b.run(&dir.join(format!("baseline-{i}")), &label, ctx.cancel)?);
        }
    }
    let machine = Machine {
        nproc: nproc(),
        cpu_model: cpu_model(),
        loadavg_start,
        loadavg_end: loadavg(),
        launcher_profile: if cfg!(debug_assertions) {
            "debug"
        } else {
            "release"
        }
        .into(),
        bin_dir: ctx.bin_dir.clone(),
        zenoh_config: ctx.zenoh_config.clone(),
        zenoh_runtime: std::env::var("ZENOH_RUNTIME").ok(),
    };
    BenchReport::of_runs(
        machine,
        quick,
        ctx.comm.as_str(),
        runs,
        baseline.map(|b| (b, baseline_runs)),
        start.elapsed().as_secs_f64(),
    )
}

/// One run of the bench, in `ctx.dir`.
fn measure(plan: &Plan, ctx: &mut Ctx) -> Result<RunReport> {
    let start = Instant::now();
    let loadavg_start = loadavg();
    if plan.team_only {
        return measure_teams(plan, ctx, start, loadavg_start);
    }
    ctx.announce(&format!(
        "raw zenoh round trip, 2 processes on loopback, {} pings",
        plan.pings
    ));
    let (rtt, rtt_setup, rtt_cpu) = zenoh_rtt(ctx, plan.pings, 1)?;
    eprintln!(
        "        p50 {:.0} µs, p99 {:.0} µs; CPU per round trip: pinger {:.1} µs, echo {}",
        rtt.p50,
        rtt.p99,
        rtt_cpu.pinger,
        table::us_list(&rtt_cpu.echoes)
    );
    ctx.announce(&format!(
        "raw zenoh fan-out round trip, 1 + 2 processes on loopback, {} rounds",
        plan.pings
    ));
    let (fan, fan_setup, fan_cpu) = zenoh_rtt(ctx, plan.pings, 2)?;
    eprintln!(
        "        p50 {:.0} µs, p99 {:.0} µs; CPU per round: pinger {:.1} µs, echoes {}",
        fan.p50,
        fan.p99,
        fan_cpu.pinger,
        table::us_list(&fan_cpu.echoes)
    );
    let echo_cpu = rtt_cpu.echoes.first().copied().unwrap_or(0.0);
    let mut acting = Vec::new();
    for &(n, b) in &plan.acting {
        ctx.announce(&format!(
            "acting only, {n} agents, {b} copies, {:.1} s",
            plan.acting_seconds
        ));
        let mut f = acting_run(ctx, n, b, plan.acting_seconds)?;
        f.cpu_multiple_of_echo = multiple_of(&f.cpu_us_per_lock_step, echo_cpu);
        eprintln!(
            "        lock-step p50 {:.0} µs, p99 {:.0} µs; {} env steps/s",
            f.lockstep_us_p50,
            f.lockstep_us_p99,
            thousands(f.acting_env_steps_per_sec)
        );
        acting.push(f);
    }
    let mut training = Vec::new();
    for t in &plan.training {
        let job = if t.agents == JOB_AGENTS {
            format!(
                " ({} rollouts of `launcher up --agents {JOB_AGENTS} --env {ENV}`)",
                t.steps / (BOTTLENECK_ROLLOUT * t.copies as u64)
            )
        } else {
            String::new()
        };
        ctx.announce(&format!(
            "training, {} agents, {} copies, {} env steps{job}",
            t.agents,
            t.copies,
            thousands(t.steps as f64)
        ));
        let f = training_run(ctx, t.agents, t.copies, t.steps)?;
        eprintln!(
            "        {} env steps/s; PPO update {:.1} ms",
            thousands(f.training_env_steps_per_sec),
            f.ppo_update_ms
        );
        training.push(f);
    }
    let team = team_rows(plan, ctx)?;
    let runs = acting
        .iter()
        .map(|f| &f.peak_rss_mb)
        .chain(training.iter().map(|f| &f.peak_rss_mb));
    let mut peak = PeakRss {
        launcher: kb_to_mb(vm_hwm_kb("self").unwrap_or(0)),
        ..Default::default()
    };
    for r in runs {
        peak.env_server = peak.env_server.max(r.env_server);
        peak.agent = r.agents.iter().copied().fold(peak.agent, f64::max);
    }
    let mut targets = targets(rtt.p50, &acting, &training);
    targets.extend(team::targets(&team));
    Ok(RunReport {
        figures: Figures {
            zenoh_rtt_us_p50: rtt.p50,
            zenoh_rtt_us_p99: rtt.p99,
            zenoh_rtt: rtt_setup,
            zenoh_rtt_cpu_us_per_round_trip: rtt_cpu,
            zenoh_fanout_us_p50: fan.p50,
            zenoh_fanout_us_p99: fan.p99,
            zenoh_fanout: fan_setup,
            zenoh_fanout_cpu_us_per_round_trip: fan_cpu,
            acting,
            training,
            team,
            peak_rss_mb: peak,
        },
        targets,
        loadavg_start,
        wall_seconds: start.elapsed().as_secs_f64(),
    })
}

/// The big-team rows of `plan`, with their CPU per delivery.
fn team_rows(plan: &Plan, ctx: &mut Ctx) -> Result<Vec<TeamFigure>> {
    let copies = crate::experiment::default_copies(team::TEAM_ENV, 16);
    let mut rows = Vec::new();
    for &(n, comm) in &plan.team {
        ctx.announce(&format!(
            "big team, {n} {} players, {}, {copies} copies, {} env steps",
            team::TEAM_ENV,
            comm.paper_name(),
            thousands(plan.team_steps as f64)
        ));
        let f = runs::team_run(ctx, n, comm, copies, plan.team_steps)?;
        eprintln!(
            "        {} env steps/s; lock-step p50 {:.0} µs; {:.0} deliveries per lock-step",
            thousands(f.training_env_steps_per_sec),
            f.lockstep_us_p50,
            f.deliveries_per_lock_step
        );
        rows.push(f);
    }
    team::fill_cpu_per_delivery(&mut rows);
    Ok(rows)
}

/// `--team-only`: a run of the big-team rows alone; the other figures stay empty (0).
fn measure_teams(
    plan: &Plan,
    ctx: &mut Ctx,
    start: Instant,
    loadavg_start: f64,
) -> Result<RunReport> {
    let team = team_rows(plan, ctx)?;
    let setup = RttSetup {
        echoes: 0,
        samples: 0,
        ping_bytes: 0,
        pong_bytes: 0,
    };
    let mut peak = PeakRss {
        launcher: kb_to_mb(vm_hwm_kb("self").unwrap_or(0)),
        ..Default::default()
    };
    for f in &team {
        peak.env_server = peak.env_server.max(f.peak_rss_mb.env_server);
        peak.agent = f
            .peak_rss_mb
            .agents
            .iter()
            .copied()
            .fold(peak.agent, f64::max);
    }
    Ok(RunReport {
        targets: team::targets(&team),
        figures: Figures {
            zenoh_rtt_us_p50: 0.0,
            zenoh_rtt_us_p99: 0.0,
            zenoh_rtt: setup.clone(),
            zenoh_rtt_cpu_us_per_round_trip: RttCpu::default(),
            zenoh_fanout_us_p50: 0.0,
            zenoh_fanout_us_p99: 0.0,
            zenoh_fanout: setup,
            zenoh_fanout_cpu_us_per_round_trip: RttCpu::default(),
            acting: Vec::new(),
            training: Vec::new(),
            team,
            peak_rss_mb: peak,
        },
        loadavg_start,
        wall_seconds: start.elapsed().as_secs_f64(),
    })
}

/// Each process's CPU time in `cpu` as a multiple of `unit` (0 where either is 0 or not
/// finite: not measured).
fn multiple_of(cpu: &RunCpu, unit: f64) -> RunCpu {
    let x = |c: f64| {
        let m = c / unit;
        if c > 0.0 && m.is_finite() {
            m
        } else {
            0.0
        }
    };
    RunCpu {
        env_server: x(cpu.env_server),
        agents: cpu.agents.iter().map(|&c| x(c)).collect(),
    }
}

fn targets(rtt_p50: f64, acting: &[ActingFigure], training: &[TrainingFigure]) -> Vec<Target> {
    let mut out = Vec::new();
    if let Some(f) = acting.iter().find(|f| f.agents == 2 && f.copies == 16) {
        let ratio = f.lockstep_us_p50 / rtt_p50.max(1e-9);
        out.push(Target {
            name: "lock-step p50 / raw zenoh round trip p50".into(),
            agents: 2,
            copies: 16,
            measured: ratio,
            goal: TARGET_LOCKSTEP_RATIO,
            kind: "max".into(),
            pass: ratio <= TARGET_LOCKSTEP_RATIO,
            runs_passing: usize::from(ratio <= TARGET_LOCKSTEP_RATIO),
        });
    }
    if let Some(f) = acting.iter().find(|f| f.agents == 2 && f.copies == 64) {
        out.push(Target {
            name: "acting-only env steps/s".into(),
            agents: 2,
            copies: 64,
            measured: f.acting_env_steps_per_sec,
            goal: TARGET_ACTING,
            kind: "min".into(),
            pass: f.acting_env_steps_per_sec >= TARGET_ACTING,
            runs_passing: usize::from(f.acting_env_steps_per_sec >= TARGET_ACTING),
        });
    }
    if let Some(f) = training.iter().filter(|f| f.agents == 2).max_by(|x, y| {
        x.training_env_steps_per_sec
            .total_cmp(&y.training_env_steps_per_sec)
    }) {
        out.push(Target {
            name: "training env steps/s, Bottleneck (best copies)".into(),
            agents: 2,
            copies: f.copies,
            measured: f.training_env_steps_per_sec,
            goal: TARGET_TRAINING,
            kind: "min".into(),
            pass: f.training_env_steps_per_sec >= TARGET_TRAINING,
            runs_passing: usize::from(f.training_env_steps_per_sec >= TARGET_TRAINING),
        });
    }
    out
}

// ---------------------------------------------------------------------------------------
// The machine.

fn nproc() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown".into())
}

fn loadavg() -> f64 {
    std::fs::read_to_string("/proc/loadavg")
        .ok()
        .and_then(|s| s.split_whitespace().next()?.parse().ok())
        .unwrap_or(f64::NAN)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn figure(agents: usize, copies: usize, p50: f64, sps: f64) -> ActingFigure {
        ActingFigure {
            agents,
            copies,
            lock_steps: 1,
            seconds: 1.0,
            lockstep_us_p50: p50,
            lockstep_us_p99: p50,
            acting_env_steps_per_sec: sps,
            missed_actions: 0,
            cpu_us_per_lock_step: RunCpu::default(),
            cpu_multiple_of_echo: RunCpu::default(),
            peak_rss_mb: RunRss::default(),
        }
    }

    #[test]
    fn cpu_is_counted_in_echo_round_trips() {
        let cpu = RunCpu {
            env_server: 60.0,
            agents: vec![45.0, 0.0],
        };
        let m = multiple_of(&cpu, 15.0);
        assert_eq!(m.env_server, 4.0);
        assert_eq!(m.agents, vec![3.0, 0.0], "an unmeasured process stays 0");
        let m = multiple_of(&cpu, 0.0);
        assert_eq!(m.env_server, 0.0, "no echo figure: no multiple");
    }

    fn setup() -> RttSetup {
        RttSetup {
            echoes: 1,
            samples: 10,
            ping_bytes: 4509,
            pong_bytes: 22,
        }
    }

    fn run_of(rtt: f64, p50: f64, sps: f64) -> RunReport {
        let figures = Figures {
            zenoh_rtt_us_p50: rtt,
            zenoh_rtt_us_p99: 2.0 * rtt,
            zenoh_rtt: setup(),
            zenoh_rtt_cpu_us_per_round_trip: RttCpu {
                pinger: rtt / 2.0,
                echoes: vec![rtt / 4.0],
            },
            zenoh_fanout_us_p50: rtt,
            zenoh_fanout_us_p99: rtt,
            zenoh_fanout: setup(),
            zenoh_fanout_cpu_us_per_round_trip: RttCpu::default(),
            acting: vec![figure(2, 16, p50, 10_000.0), figure(2, 64, p50, sps)],
            training: Vec::new(),
            team: Vec::new(),
            peak_rss_mb: PeakRss::default(),
        };
        RunReport {
            targets: targets(rtt, &figures.acting, &figures.training),
            figures,
            loadavg_start: f64::NAN,
            wall_seconds: 1.0,
        }
    }

    fn machine() -> Machine {
        Machine {
            nproc: 2,
            cpu_model: "test".into(),
            loadavg_start: 0.5,
            loadavg_end: 0.5,
            launcher_profile: "release".into(),
            bin_dir: PathBuf::from("/bin"),
            zenoh_config: None,
            zenoh_runtime: None,
        }
    }

    #[test]
    fn repeated_runs_report_medians_and_ranges_and_judge_the_medians() {
        let runs = vec![
            run_of(100.0, 190.0, 150_000.0),
            run_of(100.0, 210.0, 90_000.0),
            run_of(50.0, 150.0, 120_000.0),
        ];
        let r =
            BenchReport::of_runs(machine(), true, "cluster", runs, None, 9.0).expect("combines");
        assert_eq!(r.repeat, 3);
        assert_eq!(r.figures.zenoh_rtt_us_p50, 100.0);
        assert_eq!(r.figures.zenoh_rtt_cpu_us_per_round_trip.echoes, vec![25.0]);
        assert_eq!(r.figures.acting[0].lockstep_us_p50, 190.0);
        assert_eq!(r.figures.acting[1].acting_env_steps_per_sec, 120_000.0);
        assert_eq!(r.spread.min.zenoh_rtt_us_p50, 50.0);
        assert_eq!(r.spread.max.acting[0].lockstep_us_p50, 210.0);
        assert_eq!(r.spread.min.acting[1].acting_env_steps_per_sec, 90_000.0);
        // Judged on the medians: 190 / 100 = 1.9 passes, though only the first run's own
        // ratio (1.9; then 2.1, 3.0) did; 120k passes, as two runs did on their own.
        assert!(r.targets[0].pass && (r.targets[0].measured - 1.9).abs() < 1e-12);
        assert_eq!(r.targets[0].runs_passing, 1);
        assert!(r.targets[1].pass);
        assert_eq!(r.targets[1].runs_passing, 2);
        let table = r.table();
        assert!(table.contains("median of 3 runs"), "{table}");
        assert!(table.contains("| 190 (150–210) |"), "{table}");
        assert!(table.contains("| 1 of 3 |"), "{table}");
        // The JSON keeps the single run's keys at the top, the medians, and every run.
        let v = serde_json::to_value(&r).expect("serializes");
        assert_eq!(v["zenoh_rtt_us_p50"], 100.0);
        assert_eq!(v["spread"]["max"]["zenoh_rtt_us_p50"], 100.0);
        assert_eq!(v["runs"][2]["zenoh_rtt_us_p50"], 50.0);
        assert_eq!(v["runs"][1]["targets"][0]["pass"], false);
        assert_eq!(v["acting"][0]["lock_steps"], 1, "integers stay integers");
        // One run: its own figures, no ranges in the table.
        let one = BenchReport::of_runs(
            machine(),
            true,
            "cluster",
            vec![run_of(40.0, 70.0, 1e5)],
            None,
            3.0,
        )
        .expect("combines");
        assert_eq!(one.figures.acting[0].lockstep_us_p50, 70.0);
        assert!(one.table().contains("| 70 |"), "{}", one.table());
    }

    #[test]
    fn targets_compare_against_the_issue() {
        let acting = [
            figure(2, 16, 190.0, 50_000.0),
            figure(2, 64, 400.0, 99_999.0),
        ];
        let t = targets(100.0, &acting, &[]);
        assert_eq!(t.len(), 2);
        assert!(t[0].pass, "1.9 × is within 2 ×");
        assert!((t[0].measured - 1.9).abs() < 1e-12);
        assert!(!t[1].pass, "99,999 env steps/s is below 100,000");
        let t = targets(90.0, &acting, &[]);
        assert!(!t[0].pass, "190 / 90 > 2");
    }

    #[test]
    fn quick_plan_measures_every_target() {
        let a = BenchArgs {
            json: true,
            quick: true,
            acting_seconds: None,
            train_steps: None,
            pings: None,
            dir: None,
            bin_dir: None,
            zenoh_config: None,
            comm: protocol::CommMode::Cluster,
            repeat: 1,
            baseline: None,
            team: None,
            team_steps: None,
            team_only: false,
        };
        let p = Plan::new(&a).expect("defaults are valid");
        assert!(Plan::new(&BenchArgs {
            repeat: 0,
            ..a.clone()
        })
        .is_err_and(|e| e.to_string().contains("--repeat must be at least 1")));
        assert_eq!(
            p.pings, 5000,
            "the reference round trip is as long as the full bench's"
        );
        assert!(p.acting.contains(&(2, 16)) && p.acting.contains(&(2, 64)));
        let err = Plan::new(&BenchArgs {
            train_steps: Some(4095),
            ..a.clone()
        })
        .expect_err("a training phase shorter than one rollout times no update");
        assert!(err.to_string().contains("at least 4096"), "{err}");
        assert!(Plan::new(&BenchArgs {
            train_steps: Some(4096),
            ..a.clone()
        })
        .is_ok());
        assert!(p
            .training
            .iter()
            .any(|t| t.agents == 2 && t.steps == 20_000));
        // The README's job: 4 agents at its default copies, a few rollouts.
        let job = p.training.last().copied().expect("a training row");
        assert_eq!((job.agents, job.copies, job.steps), (4, 64, 2 * 64 * 64));
        let full = Plan::new(&BenchArgs {
            quick: false,
            ..a.clone()
        })
        .expect("valid");
        assert_eq!(full.acting.len(), 6);
        // The big-team rows: 8 and 16 players, NoComm and ClusterComm, 3 LBF rollouts;
        // --quick leaves them out unless asked.
        assert_eq!(
            full.team,
            [8, 16]
                .iter()
                .flat_map(
                    |&n| [protocol::CommMode::None, protocol::CommMode::Cluster].map(|c| (n, c))
                )
                .collect::<Vec<_>>()
        );
        assert_eq!(full.team_steps, 3 * 128 * 64);
        assert_eq!(full.stages(), 15);
        assert!(p.team.is_empty(), "--quick has no big-team rows");
        let quick16 = Plan::new(&BenchArgs {
            team: Some(vec![16]),
            ..a.clone()
        })
        .expect("valid");
        assert_eq!(quick16.team.len(), 2);
        assert_eq!(quick16.team_steps, 2 * 128 * 64);
        assert_eq!(quick16.stages(), p.stages() + 2);
        let only = Plan::new(&BenchArgs {
            team_only: true,
            team: Some(vec![16]),
            ..a.clone()
        })
        .expect("valid");
        assert_eq!(only.stages(), 2, "--team-only: the team rows alone");
        assert!(Plan::new(&BenchArgs {
            team: Some(vec![17]),
            ..a.clone()
        })
        .is_err());
        assert!(Plan::new(&BenchArgs {
            team_steps: Some(8191),
            team: Some(vec![8]),
            ..a.clone()
        })
        .is_err_and(|e| e.to_string().contains("--team-steps")));
        assert_eq!(full.training.len(), 3);
        assert_eq!(full.training[2].steps, 3 * 64 * 64);
        assert!(Plan::new(&BenchArgs {
            acting_seconds: Some(0.0),
            ..a
        })
        .is_err());
    }
}
