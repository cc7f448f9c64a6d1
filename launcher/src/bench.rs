//! `launcher bench`: the system's performance figures on this machine, measured in one run.
//!
//! [`run`] measures, one after the other and with nothing else of ours running:
//!
//! 1. the raw zenoh round trip between two processes on loopback ([`zenoh_rtt`]): this
//!    process pings a `launcher zenoh-echo` child ([`echo`]) with an observation-sized
//!    payload and times the action-sized reply, one in flight, no encoding — the floor of
//!    one lock-step;
//! 2. acting only (agents started fresh, evaluation phase, nobody learns) on Bottleneck for
//!    each agents × copies of the grid: the lock-step latency (obs published → all actions
//!    in, measured by the env server) and env steps per second;
//! 3. short training runs on Bottleneck with 2 agents: env steps per second over the
//!    training phase (`summary.json`'s figure) and the PPO update time of each agent
//!    (`time/update_ms` of its `metrics.csv`);
//! 4. the peak resident memory (`VmHWM`) of every process: the env server reports its own
//!    in `env-stats.json`; the agents' is sampled from `/proc` while they run.
//!
//! Every run is a real one: [`crate::run::launch`] starts the `env-server` and `agent`
//! binaries, which talk only over zenoh. [`BenchReport`] holds the figures under stable
//! JSON keys (`--json`); [`BenchReport::table`] is the human form, with the targets of the
//! issue next to the figures.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::RecvTimeoutError;
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime};

use anyhow::{bail, Context, Result};
use bus::zenoh::Wait;
use env_server::cli::EnvArgs;
use env_server::server::ServeReport;
use protocol::{encode, Act, Control, Keys, Obs, Phase, Role};
use serde::Serialize;

use crate::progress::Progress;
use crate::run::{self, Outcome, RunConfig};
use crate::summary;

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
    /// A short run (well under a minute): acting with 2 agents at 16 and 64 copies, one
    /// training run at 64 copies, shorter phases; the figures are noisier.
    #[arg(long)]
    pub quick: bool,
    /// Communication mode of the agents in every run (the targets are for `cluster`, the
    /// project's own; `none` shows what the agent-to-agent messages cost).
    #[arg(long, default_value = "cluster")]
    pub comm: String,
    /// Seconds of each acting-only measurement [default: 4; --quick: 1.5].
    #[arg(long, value_name = "SECONDS")]
    pub acting_seconds: Option<f64>,
    /// Env steps of each training measurement [default: 100000; --quick: 20000].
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
    /// Length of each reply in bytes (at least 8: the ping's sequence number).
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
#[derive(Clone, Debug, Serialize)]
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

/// Peak resident memory of the processes of one run, MB (10^6 bytes).
#[derive(Clone, Debug, Default, Serialize)]
pub struct RunRss {
    /// The env server (its own `VmHWM` at the end of the run).
    pub env_server: f64,
    /// Each agent, by id (`VmHWM` sampled every 50 ms while it ran).
    pub agents: Vec<f64>,
}

/// CPU time of the processes of one run.
#[derive(Clone, Debug, Default, Serialize)]
pub struct RunCpu {
    /// The env server.
    pub env_server: f64,
    /// Each agent, by id.
    pub agents: Vec<f64>,
}

/// One acting-only measurement.
#[derive(Clone, Debug, Serialize)]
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
    /// Peak resident memory of the run's processes.
    pub peak_rss_mb: RunRss,
}

/// One training measurement.
#[derive(Clone, Debug, Serialize)]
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
#[derive(Clone, Debug, Default, Serialize)]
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
    /// Median raw zenoh round trip, µs.
    pub zenoh_rtt_us_p50: f64,
    /// 99th percentile of the same, µs.
    pub zenoh_rtt_us_p99: f64,
    /// How the round trip was measured.
    pub zenoh_rtt: RttSetup,
    /// Median raw zenoh fan-out round trip: one ping to each of 2 echo processes, until
    /// both replied, µs. The bus's own floor for a lock-step of 2 agents (no env, no
    /// learner, no encoding).
    pub zenoh_fanout_us_p50: f64,
    /// 99th percentile of the same, µs.
    pub zenoh_fanout_us_p99: f64,
    /// How the fan-out round trip was measured.
    pub zenoh_fanout: RttSetup,
    /// Acting-only figures, one per agents × copies.
    pub acting: Vec<ActingFigure>,
    /// Training figures, one per copies.
    pub training: Vec<TrainingFigure>,
    /// Largest peak resident memory per kind of process.
    pub peak_rss_mb: PeakRss,
    /// The issue's targets.
    pub targets: Vec<Target>,
    /// Wall time of the whole bench, seconds.
    pub wall_seconds: f64,
}

/// What one bench measures: the grids and the lengths of the phases.
#[derive(Clone, Debug, PartialEq)]
struct Plan {
    pings: usize,
    acting: Vec<(usize, usize)>,
    acting_seconds: f64,
    training: Vec<(usize, usize)>,
    train_steps: u64,
}

impl Plan {
    fn new(a: &BenchArgs) -> Result<Self> {
        crate::experiment::check_comm(&a.comm)?;
        let (acting, training) = if a.quick {
            (vec![(2, 16), (2, 64)], vec![(2, 64)])
        } else {
            (
                [2, 4]
                    .iter()
                    .flat_map(|&n| [1, 16, 64].map(|b| (n, b)))
                    .collect(),
                vec![(2, 16), (2, 64)],
            )
        };
        let p = Self {
            pings: a.pings.unwrap_or(5000),
            acting,
            acting_seconds: a.acting_seconds.unwrap_or(if a.quick { 1.5 } else { 4.0 }),
            training,
            train_steps: a
                .train_steps
                .unwrap_or(if a.quick { 20_000 } else { 100_000 }),
        };
        if p.pings == 0 {
            bail!("--pings must be at least 1");
        }
        if !(p.acting_seconds.is_finite() && p.acting_seconds > 0.0 && p.acting_seconds <= 3600.0) {
            bail!(
                "--acting-seconds must be between 0 and 3600, got {}",
                p.acting_seconds
            );
        }
        // A training phase shorter than one rollout (the agents' defaults: the training
        // runs pass no --num-steps) has no update to time.
        let copies = p.training.iter().map(|t| t.1).max().unwrap_or(1);
        crate::settings::Rollout::of(ENV, &[], copies)?.check(
            "--train-steps",
            p.train_steps,
            "no update time could be measured",
            "",
        )?;
        Ok(p)
    }

    fn stages(&self) -> usize {
        2 + self.acting.len() + self.training.len()
    }
}

/// Where the runs of one bench live, and what they share.
struct Ctx<'a> {
    dir: PathBuf,
    bin_dir: PathBuf,
    zenoh_config: Option<PathBuf>,
    comm: String,
    cancel: &'a Arc<AtomicBool>,
    stage: usize,
    stages: usize,
}

impl Ctx<'_> {
    fn announce(&mut self, what: &str) {
        self.stage += 1;
        eprintln!("bench [{}/{}] {what}", self.stage, self.stages);
    }
}

/// `launcher bench`: measures everything, prints the tables (or the JSON object with
/// `--json`) on stdout and the progress on stderr.
pub fn run(a: &BenchArgs, cancel: &Arc<AtomicBool>) -> Result<()> {
    let plan = Plan::new(a)?;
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
        comm: a.comm.clone(),
        cancel,
        stage: 0,
        stages: plan.stages(),
    };
    match measure(&plan, a.quick, &mut ctx) {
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

fn measure(plan: &Plan, quick: bool, ctx: &mut Ctx) -> Result<BenchReport> {
    let start = Instant::now();
    let loadavg_start = loadavg();
    eprintln!(
        "bench: {} stages on {} CPUs (load average {loadavg_start:.2}); run folders in {}",
        plan.stages(),
        nproc(),
        ctx.dir.display()
    );
    if loadavg_start > 0.5 * nproc() as f64 {
        eprintln!(
            "bench: warning: other processes keep the CPUs busy (load average {loadavg_start:.2} on {} CPUs); every figure will be lower than on an idle machine",
            nproc()
        );
    }
    ctx.announce(&format!(
        "raw zenoh round trip, 2 processes on loopback, {} pings",
        plan.pings
    ));
    let (rtt, rtt_setup) = zenoh_rtt(ctx, plan.pings, 1)?;
    eprintln!("        p50 {:.0} µs, p99 {:.0} µs", rtt.p50, rtt.p99);
    ctx.announce(&format!(
        "raw zenoh fan-out round trip, 1 + 2 processes on loopback, {} rounds",
        plan.pings
    ));
    let (fan, fan_setup) = zenoh_rtt(ctx, plan.pings, 2)?;
    eprintln!("        p50 {:.0} µs, p99 {:.0} µs", fan.p50, fan.p99);
    let mut acting = Vec::new();
    for &(n, b) in &plan.acting {
        ctx.announce(&format!(
            "acting only, {n} agents, {b} copies, {:.1} s",
            plan.acting_seconds
        ));
        let f = acting_run(ctx, n, b, plan.acting_seconds)?;
        eprintln!(
            "        lock-step p50 {:.0} µs, p99 {:.0} µs; {} env steps/s",
            f.lockstep_us_p50,
            f.lockstep_us_p99,
            thousands(f.acting_env_steps_per_sec)
        );
        acting.push(f);
    }
    let mut training = Vec::new();
    for &(n, b) in &plan.training {
        ctx.announce(&format!(
            "training, {n} agents, {b} copies, {} env steps",
            thousands(plan.train_steps as f64)
        ));
        let f = training_run(ctx, n, b, plan.train_steps)?;
        eprintln!(
            "        {} env steps/s; PPO update {:.1} ms",
            thousands(f.training_env_steps_per_sec),
            f.ppo_update_ms
        );
        training.push(f);
    }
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
    let targets = targets(rtt.p50, &acting, &training);
    Ok(BenchReport {
        machine: Machine {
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
        },
        quick,
        env: ENV.into(),
        comm: ctx.comm.clone(),
        zenoh_rtt_us_p50: rtt.p50,
        zenoh_rtt_us_p99: rtt.p99,
        zenoh_rtt: rtt_setup,
        zenoh_fanout_us_p50: fan.p50,
        zenoh_fanout_us_p99: fan.p99,
        zenoh_fanout: fan_setup,
        acting,
        training,
        peak_rss_mb: peak,
        targets,
        wall_seconds: start.elapsed().as_secs_f64(),
    })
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
        });
    }
    out
}

// ---------------------------------------------------------------------------------------
// The raw round trip.

/// Median and 99th percentile of a set of samples.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Percentiles {
    p50: f64,
    p99: f64,
}

/// Nearest-rank percentiles (the env server's rule: index round((n − 1)·p)).
fn percentiles(samples: &mut [f64]) -> Percentiles {
    if samples.is_empty() {
        return Percentiles::default();
    }
    samples.sort_unstable_by(f64::total_cmp);
    let q = |p: f64| samples[((samples.len() - 1) as f64 * p).round() as usize];
    Percentiles {
        p50: q(0.5),
        p99: q(0.99),
    }
}

/// A child process that is killed and reaped when dropped.
struct Reaped(Child);

impl Drop for Reaped {
    fn drop(&mut self) {
        if let Ok(None) = self.0.try_wait() {
            let _ = self.0.kill();
        }
        let _ = self.0.wait();
    }
}

/// Sizes of a lock-step's payloads: an observation of `agents` agents' Bottleneck with
/// `copies` copies, and the action message that answers it.
fn payload_sizes(agents: usize, copies: usize) -> Result<(usize, usize)> {
    let spec = EnvArgs::named(ENV, Some(agents)).to_config()?.spec();
    let obs = Obs {
        step: 1,
        phase: Phase::Eval,
        obs: vec![0; copies * spec.obs_dim],
        rewards: vec![0.0; copies],
        dones: vec![false; copies],
        successes: vec![false; copies],
        missed: false,
    };
    let act = Act {
        step: 1,
        actions: vec![0; copies],
    };
    Ok((encode(&obs).len(), encode(&act).len()))
}

/// Times `pings` round trips to `echoes` `launcher zenoh-echo` children (1: the plain
/// round trip; 2: the fan-out of a 2-agent lock-step): each round puts one ping on every
/// echo's observation key of a bench-only run and ends when every echo has replied on its
/// action key. Bytes only (the first 8 carry a sequence number), published with the
/// lock-step publishers' settings; the clock starts when the last put returns (as the env
/// server's lock-step clock does) and stops when the last reply reaches the main thread
/// through a channel (as actions reach the env server's step loop).
fn zenoh_rtt(ctx: &Ctx, pings: usize, echoes: usize) -> Result<(Percentiles, RttSetup)> {
    let (ping_bytes, pong_bytes) = payload_sizes(2, 16)?;
    let keys = Keys::new(&format!("bench-rtt-{:08x}", rand::random::<u32>()))?;
    let endpoint = format!(
        "tcp/127.0.0.1:{}",
        bus::free_port().context("finding a free port")?
    );
    let session = bus::open(&bus::ZenohArgs {
        config: ctx.zenoh_config.clone(),
        listen: vec![endpoint.clone()],
        ..Default::default()
    })
    .context("opening the bench's zenoh session")?;
    let shape = PingShape {
        pings,
        echoes,
        ping_bytes,
        pong_bytes,
    };
    let result = ping_echo(ctx, &session, &keys, &endpoint, &shape);
    bus::close(session, Duration::from_secs(1));
    let mut samples = result?;
    Ok((
        percentiles(&mut samples),
        RttSetup {
            echoes,
            samples: pings,
            ping_bytes,
            pong_bytes,
        },
    ))
}

/// What [`ping_echo`] sends.
struct PingShape {
    pings: usize,
    echoes: usize,
    ping_bytes: usize,
    pong_bytes: usize,
}

fn ping_echo(
    ctx: &Ctx,
    session: &bus::zenoh::Session,
    keys: &Keys,
    endpoint: &str,
    shape: &PingShape,
) -> Result<Vec<f64>> {
    let n = shape.echoes;
    let (tx, rx) = std::sync::mpsc::channel::<(usize, u64)>();
    let mut replies = Vec::with_capacity(n);
    for k in 0..n {
        let tx = tx.clone();
        replies.push(
            session
                .declare_subscriber(keys.act(k))
                .callback(move |sample| {
                    if let Some(seq) = read_seq(&sample.payload().to_bytes()) {
                        let _ = tx.send((k, seq));
                    }
                })
                .wait()
                .map_err(z)?,
        );
    }
    let up = Arc::new(std::sync::Mutex::new(vec![false; n]));
    let u = up.clone();
    let _watch = bus::watch_agents(session, keys, n, move |k, alive| {
        if let Ok(mut u) = u.lock() {
            u[k] = alive;
        }
    })?;
    let all_up = || up.lock().map(|u| u.iter().all(|&a| a)).unwrap_or(false);
    let publishers = (0..n)
        .map(|k| bus::publisher(session, keys.obs(k)))
        .collect::<bus::Result<Vec<_>>>()?;
    let control = bus::publisher(session, keys.control())?;

    let exe = std::env::current_exe().context("locating the launcher binary")?;
    let mut children = Vec::with_capacity(n);
    let mut logs = Vec::with_capacity(n);
    for k in 0..n {
        let log = ctx.dir.join(format!("zenoh-echo-{n}-{k}.log"));
        let out =
            std::fs::File::create(&log).with_context(|| format!("creating {}", log.display()))?;
        let mut cmd = Command::new(&exe);
        cmd.args([
            "zenoh-echo",
            "--run",
            keys.run(),
            "--connect",
            endpoint,
            "--agent",
            &k.to_string(),
            "--pong-bytes",
            &shape.pong_bytes.to_string(),
        ]);
        if let Some(c) = &ctx.zenoh_config {
            cmd.arg("--zenoh-config").arg(c);
        }
        children.push(Reaped(
            cmd.stdin(Stdio::null())
                .stdout(out.try_clone()?)
                .stderr(out)
                .spawn()
                .context("starting a zenoh echo process")?,
        ));
        logs.push(log);
    }
    let joined = Instant::now();
    while !all_up() {
        if ctx.cancel.load(Ordering::Relaxed) {
            bail!("interrupted");
        }
        for (child, log) in children.iter_mut().zip(&logs) {
            if let Ok(Some(status)) = child.0.try_wait() {
                bail!(
                    "a zenoh echo process exited at start ({status}):\n{}",
                    run::tail(log, 20)
                );
            }
        }
        if joined.elapsed() > Duration::from_secs(30) {
            bail!("the zenoh echo processes did not appear on the bus within 30 s");
        }
        std::thread::sleep(Duration::from_millis(10));
    }

    let mut ping = vec![0u8; shape.ping_bytes.max(8)];
    let mut seq = 0u64;
    let mut round = |seq: u64, timeout: Duration| -> Result<Option<Instant>> {
        ping[..8].copy_from_slice(&seq.to_le_bytes());
        for p in &publishers {
            p.put(ping.clone()).wait().map_err(z)?;
        }
        let sent = Instant::now();
        Ok(await_all(&rx, n, seq, timeout)?.then_some(sent))
    };
    // Warm-up: a ping may be lost while the declarations are still propagating, so an
    // unanswered round is sent again.
    let mut answered = 0;
    while answered < WARMUP_PINGS {
        if ctx.cancel.load(Ordering::Relaxed) {
            bail!("interrupted");
        }
        if joined.elapsed() > Duration::from_secs(60) {
            bail!(
                "the zenoh echo processes answered only {answered} of the first rounds within 60 s"
            );
        }
        seq += 1;
        if round(seq, Duration::from_millis(500))?.is_some() {
            answered += 1;
        }
    }
    let mut samples = Vec::with_capacity(shape.pings);
    for _ in 0..shape.pings {
        if ctx.cancel.load(Ordering::Relaxed) {
            bail!("interrupted");
        }
        seq += 1;
        let Some(sent) = round(seq, Duration::from_secs(2))? else {
            bail!("the zenoh echo processes did not all answer ping {seq} within 2 s");
        };
        samples.push(sent.elapsed().as_secs_f64() * 1e6);
    }
    bus::put(
        &control,
        &encode(&Control::Shutdown {
            reason: "bench done".into(),
        }),
    );
    let end = Instant::now();
    while end.elapsed() < Duration::from_secs(3) {
        if children
            .iter_mut()
            .all(|c| matches!(c.0.try_wait(), Ok(Some(_))))
        {
            break;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
    Ok(samples)
}

fn z(e: impl std::fmt::Display) -> anyhow::Error {
    anyhow::anyhow!("zenoh: {e}")
}

/// Waits until each of the `n` echoes has sent the reply numbered `seq` (older ones are
/// skipped); false on timeout.
fn await_all(
    rx: &std::sync::mpsc::Receiver<(usize, u64)>,
    n: usize,
    seq: u64,
    timeout: Duration,
) -> Result<bool> {
    let end = Instant::now() + timeout;
    let mut got = 0u64;
    let all = (1u64 << n) - 1;
    while got != all {
        let left = end.saturating_duration_since(Instant::now());
        match rx.recv_timeout(left) {
            Ok((k, s)) if s == seq && k < n => got |= 1 << k,
            Ok(_) => {}
            Err(RecvTimeoutError::Timeout) => return Ok(false),
            Err(RecvTimeoutError::Disconnected) => bail!("the reply subscription closed"),
        }
    }
    Ok(true)
}

fn read_seq(bytes: &[u8]) -> Option<u64> {
    let head: [u8; 8] = bytes.get(..8)?.try_into().ok()?;
    Some(u64::from_le_bytes(head))
}

/// `launcher zenoh-echo`: answers every ping on agent `--agent`'s observation key of run `--run`
/// with `--pong-bytes` bytes on its action key, straight from the subscriber callback;
/// leaves at the run's shutdown message, a signal, or after `--lifetime-s`.
pub fn echo(a: &EchoArgs, cancel: &AtomicBool) -> Result<()> {
    let keys = Keys::new(&a.run)?;
    let session = bus::open(&bus::ZenohArgs {
        config: a.zenoh_config.clone(),
        connect: vec![a.connect.clone()],
        ..Default::default()
    })
    .context("opening the zenoh session")?;
    let publisher = Arc::new(bus::publisher(&session, keys.act(a.agent))?);
    let pong_len = a.pong_bytes.max(8);
    let p = publisher.clone();
    let pings = session
        .declare_subscriber(keys.obs(a.agent))
        .callback(move |sample| {
            let mut pong = vec![0u8; pong_len];
            if let Some(seq) = read_seq(&sample.payload().to_bytes()) {
                pong[..8].copy_from_slice(&seq.to_le_bytes());
            }
            if let Err(e) = p.put(pong).wait() {
                tracing::warn!(error = %e, "echo reply failed");
            }
        })
        .wait()
        .map_err(z)?;
    let done = Arc::new(AtomicBool::new(false));
    let d = done.clone();
    let faults = Arc::new(bus::FaultLog::new("zenoh-echo", Duration::from_secs(2)));
    let _control = bus::subscribe(
        &session,
        keys.control(),
        protocol::Expect::default(),
        faults,
        move |_, _: Control| d.store(true, Ordering::Relaxed),
    )?;
    let token = bus::alive(&session, keys.alive(Role::Agent(a.agent)))?;
    let start = Instant::now();
    let lifetime = Duration::from_secs(a.lifetime_s);
    while !cancel.load(Ordering::Relaxed)
        && !done.load(Ordering::Relaxed)
        && start.elapsed() < lifetime
    {
        std::thread::sleep(Duration::from_millis(20));
    }
    drop(token);
    drop(pings);
    bus::close(session, Duration::from_secs(1));
    Ok(())
}

// ---------------------------------------------------------------------------------------
// Acting and training runs.

fn endpoint() -> Result<String> {
    Ok(format!(
        "tcp/127.0.0.1:{}",
        bus::free_port().context("finding a free port")?
    ))
}

fn run_config(ctx: &Ctx, name: &str, agents: usize, copies: usize) -> Result<RunConfig> {
    let run_dir = ctx.dir.join(name);
    let zenoh_arg = ctx
        .zenoh_config
        .as_ref()
        .map(|c| format!("--zenoh-config={}", c.display()));
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    Ok(RunConfig {
        run_id: format!("bench-{name}-{:08x}", rand::random::<u32>()),
        env: EnvArgs::named(ENV, Some(agents)),
        agents,
        comm: ctx.comm.clone(),
        steps: 0,
        copies,
        seed: 0,
        eval_episodes: 0,
        listen: endpoint()?,
        agent_listen: (0..agents).map(|_| endpoint()).collect::<Result<_>>()?,
        run_dir,
        agent_args: zenoh_arg.clone().into_iter().collect(),
        env_args: zenoh_arg.into_iter().collect(),
        resume: false,
        bin_dir: ctx.bin_dir.clone(),
        env_out: None,
        faults: Default::default(),
    })
}

/// What one launched run left behind.
struct Launched {
    /// The env server's `env-stats.json`.
    report: ServeReport,
    /// Each agent's peak resident memory, MB, by id.
    agent_rss: Vec<f64>,
    /// CPU seconds (user + system) of the env server and of each agent within the
    /// measured phase: the window of wall time that ended when the env server wrote its
    /// report and lasted as long as the phase (0 where the samples do not cover it).
    cpu: RunCpu,
}

/// Runs `cfg` as `launcher up` would (a quiet progress watcher on the bus included) while
/// sampling the memory and CPU time of the children; their CPU time is measured over the
/// last `phase(report)` seconds before the env server wrote its report.
fn launch(ctx: &Ctx, cfg: &RunConfig, phase: fn(&ServeReport) -> f64) -> Result<Launched> {
    summary::write_json(&cfg.run_dir.join("config.json"), cfg)?;
    let keys = Keys::new(&cfg.run_id)?;
    let session = bus::open(&bus::ZenohArgs {
        connect: vec![cfg.listen.clone()],
        ..Default::default()
    })
    .ok();
    let sampler = Sampler::start(1 + cfg.agents);
    let mut progress = Progress::new(session.as_ref(), &keys, cfg.steps, cfg.eval_episodes, true);
    let outcome = run::launch(cfg, ctx.cancel, &mut progress);
    drop(progress);
    let procs = sampler.stop();
    if let Some(s) = session {
        bus::close(s, Duration::from_secs(1));
    }
    if outcome? == Outcome::Interrupted {
        bail!("interrupted");
    }
    let path = cfg.run_dir.join("env-stats.json");
    let text =
        std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    let report: ServeReport =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    // The report is written the moment the measured phase ends.
    let secs = phase(&report);
    let window = std::fs::metadata(&path)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|end| {
            let len = Duration::try_from_secs_f64(secs).ok()?;
            Some((end.checked_sub(len)?, end))
        });
    let mut agent_rss = vec![0.0; cfg.agents];
    let mut cpu = RunCpu {
        env_server: 0.0,
        agents: vec![0.0; cfg.agents],
    };
    for p in procs.values() {
        let used = window.and_then(|(a, b)| Some(cpu_at(&p.cpu, b)? - cpu_at(&p.cpu, a)?));
        match p.kind {
            Some(ChildKind::Agent(k)) if k < cfg.agents => {
                agent_rss[k] = kb_to_mb(p.kb).max(agent_rss[k]);
                cpu.agents[k] = used.unwrap_or(0.0);
            }
            Some(_) => cpu.env_server = used.unwrap_or(0.0),
            None => {}
        }
    }
    Ok(Launched {
        report,
        agent_rss,
        cpu,
    })
}

/// CPU seconds at time `t`, interpolated linearly between the samples around it; `None`
/// when `t` is outside the samples.
fn cpu_at(samples: &[(SystemTime, f64)], t: SystemTime) -> Option<f64> {
    let i = samples.iter().position(|(at, _)| *at >= t)?;
    let (t1, c1) = samples[i];
    if i == 0 {
        return (t1 == t).then_some(c1);
    }
    let (t0, c0) = samples[i - 1];
    let span = t1.duration_since(t0).ok()?.as_secs_f64();
    let part = t.duration_since(t0).ok()?.as_secs_f64();
    Some(if span > 0.0 {
        c0 + (c1 - c0) * part / span
    } else {
        c1
    })
}

fn acting_run(ctx: &Ctx, agents: usize, copies: usize, seconds: f64) -> Result<ActingFigure> {
    let mut cfg = run_config(ctx, &format!("acting-{agents}a-{copies}c"), agents, copies)?;
    // Fresh agents in the evaluation phase: they act (and speak) but never learn; the
    // episode count is out of reach, the time limit ends the phase.
    cfg.eval_episodes = 1_000_000_000;
    cfg.env_args
        .extend(["--eval-seconds".into(), seconds.to_string()]);
    let l = launch(ctx, &cfg, |r| r.eval_seconds)?;
    let r = &l.report;
    if r.eval_lock_steps == 0 || r.eval_seconds <= 0.0 || r.lockstep.samples == 0 {
        bail!(
            "the acting run {} timed nothing (lock-steps {}, {} s)",
            cfg.run_dir.display(),
            r.eval_lock_steps,
            r.eval_seconds
        );
    }
    Ok(ActingFigure {
        agents,
        copies,
        lock_steps: r.eval_lock_steps,
        seconds: r.eval_seconds,
        lockstep_us_p50: r.lockstep.p50_us,
        lockstep_us_p99: r.lockstep.p99_us,
        acting_env_steps_per_sec: (r.eval_lock_steps * copies as u64) as f64 / r.eval_seconds,
        missed_actions: r.counters.missed_actions.iter().sum(),
        cpu_us_per_lock_step: RunCpu {
            env_server: l.cpu.env_server * 1e6 / r.eval_lock_steps as f64,
            agents: l
                .cpu
                .agents
                .iter()
                .map(|c| c * 1e6 / r.eval_lock_steps as f64)
                .collect(),
        },
        peak_rss_mb: RunRss {
            env_server: kb_to_mb(r.peak_rss_kb),
            agents: l.agent_rss.clone(),
        },
    })
}

fn training_run(ctx: &Ctx, agents: usize, copies: usize, steps: u64) -> Result<TrainingFigure> {
    let mut cfg = run_config(ctx, &format!("train-{agents}a-{copies}c"), agents, copies)?;
    cfg.steps = steps;
    let start = Instant::now();
    let Launched {
        report: r,
        agent_rss,
        cpu,
    } = launch(ctx, &cfg, |r| r.train_seconds)?;
    let per_step = |c: f64| c * 1e6 / r.train_env_steps.max(1) as f64;
    // The same figure `launcher up` reports, from the same file.
    let s = summary::write(&cfg, start.elapsed().as_secs_f64())?;
    let mut all = Vec::new();
    let mut per_agent = Vec::new();
    let mut updates = Vec::new();
    let mut share = 0.0;
    for k in 0..agents {
        let path = cfg.run_dir.join(format!("agent-{k}")).join("metrics.csv");
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading {}", path.display()))?;
        let mut ms = csv_column(&text, "time/update_ms")
            .with_context(|| format!("{} has no time/update_ms column", path.display()))?;
        if ms.is_empty() {
            bail!("{} has no update rows", path.display());
        }
        share += ms.iter().sum::<f64>() / 1e3 / r.train_seconds.max(1e-9);
        all.extend_from_slice(&ms);
        updates.push(ms.len() as u64);
        per_agent.push(percentiles(&mut ms).p50);
    }
    Ok(TrainingFigure {
        agents,
        copies,
        env_steps: s.env_steps,
        seconds: r.train_seconds,
        training_env_steps_per_sec: s.env_steps_per_sec,
        ppo_update_ms: percentiles(&mut all).p50,
        ppo_update_ms_per_agent: per_agent,
        updates_per_agent: updates,
        update_share: share / agents.max(1) as f64,
        lockstep_us_p50: r.lockstep.p50_us,
        lockstep_us_p99: r.lockstep.p99_us,
        missed_actions: r.counters.missed_actions.iter().sum(),
        cpu_us_per_env_step: RunCpu {
            env_server: per_step(cpu.env_server),
            agents: cpu.agents.iter().map(|&c| per_step(c)).collect(),
        },
        peak_rss_mb: RunRss {
            env_server: kb_to_mb(r.peak_rss_kb),
            agents: agent_rss,
        },
    })
}

/// The finite values of column `name` of a CSV text with a header line (empty cells, as
/// `metrics.csv` writes NaN, are skipped); `None` without such a column.
fn csv_column(text: &str, name: &str) -> Option<Vec<f64>> {
    let mut lines = text.lines();
    let col = lines.next()?.split(',').position(|c| c == name)?;
    Some(
        lines
            .filter_map(|l| l.split(',').nth(col)?.trim().parse::<f64>().ok())
            .filter(|v| v.is_finite())
            .collect(),
    )
}

// ---------------------------------------------------------------------------------------
// Peak resident memory.

/// What a child process runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum ChildKind {
    /// An agent with this `--id`.
    Agent(usize),
    /// Anything else (the env server).
    Other,
}

/// What the sampler saw of one child process.
#[derive(Clone, Debug, Default)]
struct ProcSamples {
    /// `None` until the child has exec'd its binary (a fresh fork still runs ours).
    kind: Option<ChildKind>,
    /// Peak resident memory, KiB.
    kb: u64,
    /// (when, CPU seconds so far), every sample while it ran.
    cpu: Vec<(SystemTime, f64)>,
}

/// Samples `VmHWM` and the CPU time of this process's children every 50 ms on a thread
/// of its own (`VmHWM` is a high-water mark, so a sample just before the exit is the peak
/// up to then).
struct Sampler {
    stop: Arc<AtomicBool>,
    handle: JoinHandle<BTreeMap<u32, ProcSamples>>,
}

impl Sampler {
    /// Starts sampling; the children are looked up in /proc until `expected` are found.
    fn start(expected: usize) -> Self {
        let stop = Arc::new(AtomicBool::new(false));
        let s = stop.clone();
        let handle = std::thread::spawn(move || {
            let me = std::process::id();
            let own = std::fs::read("/proc/self/cmdline").unwrap_or_default();
            let tick = clock_tick();
            let mut procs: BTreeMap<u32, ProcSamples> = BTreeMap::new();
            while !s.load(Ordering::Relaxed) {
                if procs.len() < expected {
                    for pid in children_of(me) {
                        procs.entry(pid).or_default();
                    }
                }
                for (pid, p) in procs.iter_mut() {
                    if p.kind.is_none() {
                        p.kind = std::fs::read(format!("/proc/{pid}/cmdline"))
                            .ok()
                            .and_then(|c| classify(&c, &own));
                    }
                    if p.kind.is_none() {
                        continue;
                    }
                    if let Some(kb) = vm_hwm_kb(&pid.to_string()) {
                        p.kb = p.kb.max(kb);
                    }
                    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"));
                    if let Some(ticks) = stat.ok().as_deref().and_then(cpu_ticks) {
                        p.cpu.push((SystemTime::now(), ticks as f64 / tick));
                    }
                }
                std::thread::sleep(Duration::from_millis(50));
            }
            procs
        });
        Self { stop, handle }
    }

    /// Stops sampling and returns what was seen, by pid.
    fn stop(self) -> BTreeMap<u32, ProcSamples> {
        self.stop.store(true, Ordering::Relaxed);
        self.handle.join().unwrap_or_default()
    }
}

/// Clock ticks per second of the CPU times in /proc/<pid>/stat.
fn clock_tick() -> f64 {
    // SAFETY: sysconf only reads a configuration value.
    let t = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if t > 0 {
        t as f64
    } else {
        100.0
    }
}

/// utime + stime (clock ticks, every thread of the process) in the text of
/// /proc/<pid>/stat.
fn cpu_ticks(stat: &str) -> Option<u64> {
    let rest = &stat[stat.rfind(')')? + 1..];
    let mut f = rest.split_whitespace().skip(11);
    let utime: u64 = f.next()?.parse().ok()?;
    let stime: u64 = f.next()?.parse().ok()?;
    Some(utime + stime)
}

/// Pids whose parent is `parent` (from /proc/<pid>/stat).
fn children_of(parent: u32) -> Vec<u32> {
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    dir.filter_map(|e| e.ok()?.file_name().to_str()?.parse::<u32>().ok())
        .filter(|pid| {
            std::fs::read_to_string(format!("/proc/{pid}/stat"))
                .ok()
                .and_then(|s| parent_pid(&s))
                == Some(parent)
        })
        .collect()
}

/// The parent pid in the text of /proc/<pid>/stat (`pid (comm) state ppid …`; the command
/// name may hold spaces and parentheses, so the fields are read after the last `)`).
fn parent_pid(stat: &str) -> Option<u32> {
    let rest = &stat[stat.rfind(')')? + 1..];
    rest.split_whitespace().nth(1)?.parse().ok()
}

/// What a child runs, from its NUL-separated command line: an `agent` binary with its
/// `--id`, or something else; `None` while it is still a fork of this process (`own`, our
/// command line) or has no command line.
fn classify(cmdline: &[u8], own: &[u8]) -> Option<ChildKind> {
    if cmdline.is_empty() || cmdline == own {
        return None;
    }
    let args: Vec<&[u8]> = cmdline.split(|&b| b == 0).collect();
    let exe = Path::new(std::str::from_utf8(args.first()?).ok()?);
    if exe.file_name().is_none_or(|n| n != "agent") {
        return Some(ChildKind::Other);
    }
    let id = args
        .iter()
        .position(|a| *a == b"--id")
        .and_then(|i| std::str::from_utf8(args.get(i + 1)?).ok()?.parse().ok());
    Some(id.map_or(ChildKind::Other, ChildKind::Agent))
}

/// `VmHWM` of /proc/<pid>/status in KiB (`pid` may be `self`); `None` when the process is
/// gone, a zombie, or the kernel does not say.
fn vm_hwm_kb(pid: &str) -> Option<u64> {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status_kb(&s, "VmHWM:")
}

fn status_kb(status: &str, field: &str) -> Option<u64> {
    status
        .lines()
        .find_map(|l| l.strip_prefix(field))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()
}

fn kb_to_mb(kb: u64) -> f64 {
    kb as f64 * 1024.0 / 1e6
}

// ---------------------------------------------------------------------------------------
// The machine and the human output.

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

/// `1234567.8` → `1,234,568`.
fn thousands(x: f64) -> String {
    if !x.is_finite() {
        return "–".into();
    }
    let digits = format!("{:.0}", x.abs());
    let mut out = String::new();
    for (i, c) in digits.chars().enumerate() {
        if i > 0 && (digits.len() - i).is_multiple_of(3) {
            out.push(',');
        }
        out.push(c);
    }
    if x < 0.0 && digits != "0" {
        out.insert(0, '-');
    }
    out
}

fn mbs(xs: &[f64]) -> String {
    xs.iter()
        .map(|x| format!("{x:.0}"))
        .collect::<Vec<_>>()
        .join(" / ")
}

impl BenchReport {
    /// The figures as Markdown tables, the machine first and the targets last.
    pub fn table(&self) -> String {
        let m = &self.machine;
        let mut o = String::new();
        o.push_str(&format!(
            "launcher bench{}: {} CPUs ({}), load average {:.2} at the start and {:.2} at the end; launcher {} build; binaries from {}\n\n",
            if self.quick { " --quick" } else { "" },
            m.nproc,
            m.cpu_model,
            m.loadavg_start,
            m.loadavg_end,
            m.launcher_profile,
            m.bin_dir.display()
        ));
        o.push_str(&format!(
            "Raw zenoh round trip, 2 processes on loopback, one in flight ({} timed; {} B out, {} B back): p50 {:.0} µs, p99 {:.0} µs\n\n",
            self.zenoh_rtt.samples,
            self.zenoh_rtt.ping_bytes,
            self.zenoh_rtt.pong_bytes,
            self.zenoh_rtt_us_p50,
            self.zenoh_rtt_us_p99
        ));
        o.push_str(&format!(
            "Raw zenoh fan-out round trip, one ping to each of {} echo processes until all replied ({} timed, same bytes): p50 {:.0} µs, p99 {:.0} µs (the bus's own floor for a lock-step of {} agents)\n\n",
            self.zenoh_fanout.echoes,
            self.zenoh_fanout.samples,
            self.zenoh_fanout_us_p50,
            self.zenoh_fanout_us_p99,
            self.zenoh_fanout.echoes
        ));
        o.push_str(&format!(
            "Acting only ({}, comm {}, fresh agents in the evaluation phase, nobody learns):\n\n",
            self.env, self.comm
        ));
        o.push_str("| agents | copies | lock-steps | lock-step p50 µs | lock-step p99 µs | env steps/s | missed actions | CPU µs per lock-step env-server; agents | peak RSS MB env-server; agents |\n");
        o.push_str("|---:|---:|---:|---:|---:|---:|---:|---|---|\n");
        for f in &self.acting {
            o.push_str(&format!(
                "| {} | {} | {} | {:.0} | {:.0} | {} | {} | {:.0}; {} | {:.0}; {} |\n",
                f.agents,
                f.copies,
                thousands(f.lock_steps as f64),
                f.lockstep_us_p50,
                f.lockstep_us_p99,
                thousands(f.acting_env_steps_per_sec),
                f.missed_actions,
                f.cpu_us_per_lock_step.env_server,
                mbs(&f.cpu_us_per_lock_step.agents),
                f.peak_rss_mb.env_server,
                mbs(&f.peak_rss_mb.agents)
            ));
        }
        o.push_str(&format!(
            "\nTraining ({}, comm {}, defaults of `launcher up`):\n\n",
            self.env, self.comm
        ));
        o.push_str("| agents | copies | env steps | env steps/s | PPO update ms, median (per agent) | updates per agent | time in updates | lock-step p50 / p99 µs | CPU µs per env step env-server; agents | peak RSS MB env-server; agents |\n");
        o.push_str("|---:|---:|---:|---:|---|---|---:|---|---|---|\n");
        for f in &self.training {
            o.push_str(&format!(
                "| {} | {} | {} | {} | {:.1} ({}) | {} | {:.0}% | {:.0} / {:.0} | {:.1}; {} | {:.0}; {} |\n",
                f.agents,
                f.copies,
                thousands(f.env_steps as f64),
                thousands(f.training_env_steps_per_sec),
                f.ppo_update_ms,
                f.ppo_update_ms_per_agent
                    .iter()
                    .map(|x| format!("{x:.1}"))
                    .collect::<Vec<_>>()
                    .join(" / "),
                f.updates_per_agent
                    .iter()
                    .map(|x| x.to_string())
                    .collect::<Vec<_>>()
                    .join(" / "),
                f.update_share * 100.0,
                f.lockstep_us_p50,
                f.lockstep_us_p99,
                f.cpu_us_per_env_step.env_server,
                f.cpu_us_per_env_step
                    .agents
                    .iter()
                    .map(|x| format!("{x:.1}"))
                    .collect::<Vec<_>>()
                    .join(" / "),
                f.peak_rss_mb.env_server,
                mbs(&f.peak_rss_mb.agents)
            ));
        }
        let p = &self.peak_rss_mb;
        o.push_str(&format!(
            "\nPeak resident memory (VmHWM), largest over the runs: launcher {:.0} MB, env-server {:.0} MB, agent {:.0} MB\n\n",
            p.launcher, p.env_server, p.agent
        ));
        o.push_str("| target | agents | copies | measured | goal | result |\n");
        o.push_str("|---|---:|---:|---:|---:|---|\n");
        for t in &self.targets {
            let (measured, goal) = if t.kind == "max" {
                (format!("{:.2}×", t.measured), format!("≤ {:.2}×", t.goal))
            } else {
                (thousands(t.measured), format!("≥ {}", thousands(t.goal)))
            };
            o.push_str(&format!(
                "| {} | {} | {} | {measured} | {goal} | {} |\n",
                t.name,
                t.agents,
                t.copies,
                if t.pass { "pass" } else { "FAIL" }
            ));
        }
        if let Some(f) = self
            .acting
            .iter()
            .find(|f| f.agents == self.zenoh_fanout.echoes && f.copies == 16)
        {
            o.push_str(&format!(
                "\nLock-step p50 at {} agents, 16 copies, against the bus's fan-out floor: {:.2}× ({:.0} / {:.0} µs); the fan-out floor against the round trip: {:.2}×.\n",
                f.agents,
                f.lockstep_us_p50 / self.zenoh_fanout_us_p50.max(1e-9),
                f.lockstep_us_p50,
                self.zenoh_fanout_us_p50,
                self.zenoh_fanout_us_p50 / self.zenoh_rtt_us_p50.max(1e-9)
            ));
        }
        o.push_str(&format!("\nWall time {:.0} s.", self.wall_seconds));
        o
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_use_the_nearest_rank() {
        let mut v: Vec<f64> = (1..=100).rev().map(f64::from).collect();
        let p = percentiles(&mut v);
        // Index round(99 · 0.5) = 50 → 51; round(99 · 0.99) = 98 → 99.
        assert_eq!(p.p50, 51.0);
        assert_eq!(p.p99, 99.0);
        assert_eq!(percentiles(&mut []), Percentiles::default());
    }

    #[test]
    fn thousands_groups_digits() {
        assert_eq!(thousands(0.4), "0");
        assert_eq!(thousands(999.0), "999");
        assert_eq!(thousands(1000.0), "1,000");
        assert_eq!(thousands(1_234_567.8), "1,234,568");
        assert_eq!(thousands(-12_345.0), "-12,345");
        assert_eq!(thousands(f64::NAN), "–");
    }

    #[test]
    fn csv_column_skips_empty_cells() {
        let text = "global_step,update,time/update_ms\n1024,1,12.5\n2048,2,\n3072,3,10\n";
        assert_eq!(csv_column(text, "time/update_ms"), Some(vec![12.5, 10.0]));
        assert_eq!(csv_column(text, "nope"), None);
        assert_eq!(csv_column("", "time/update_ms"), None);
    }

    #[test]
    fn proc_fields_are_read_after_the_command_name() {
        assert_eq!(parent_pid("42 (a (b) c) S 7 42 42 0"), Some(7));
        assert_eq!(parent_pid("garbage"), None);
        let stat = "42 (my prog) S 1 42 42 0 -1 4194560 100 0 0 0 250 30 0 0 20 0 9";
        assert_eq!(cpu_ticks(stat), Some(280));
        assert_eq!(cpu_ticks("42 (x) S 1"), None);
        let status = "Name:\tagent\nVmPeak:\t 1000 kB\nVmHWM:\t  151932 kB\n";
        assert_eq!(status_kb(status, "VmHWM:"), Some(151_932));
        assert_eq!(status_kb(status, "VmRSS:"), None);
        assert!(vm_hwm_kb("self").is_some_and(|kb| kb > 0));
    }

    #[test]
    fn children_are_classified_once_they_run_their_binary() {
        let own = b"/bin/launcher\0bench\0";
        assert_eq!(classify(own, own), None, "a fork that has not exec'd yet");
        assert_eq!(classify(b"", own), None);
        assert_eq!(
            classify(b"/x/agent\0--run\0r\0--id\x003\0", own),
            Some(ChildKind::Agent(3))
        );
        assert_eq!(
            classify(b"/x/env-server\0serve\0--id\x003\0", own),
            Some(ChildKind::Other)
        );
        assert_eq!(
            classify(b"/x/agent\0--id\0x\0", own),
            Some(ChildKind::Other)
        );
    }

    #[test]
    fn echo_payloads_carry_the_sequence_number() {
        assert_eq!(read_seq(&7u64.to_le_bytes()), Some(7));
        assert_eq!(read_seq(&[1, 2, 3]), None);
        let (ping, pong) = payload_sizes(2, 16).expect("bottleneck has 2 agents");
        assert!(ping > 16 * 25 && pong > 16, "{ping} {pong}");
    }

    #[test]
    fn cpu_time_is_interpolated_between_samples() {
        let t0 = SystemTime::UNIX_EPOCH + Duration::from_secs(100);
        let at = |ms: u64| t0 + Duration::from_millis(ms);
        let samples = [(at(0), 1.0), (at(100), 1.5), (at(200), 1.5)];
        assert_eq!(cpu_at(&samples, at(0)), Some(1.0));
        assert_eq!(cpu_at(&samples, at(50)), Some(1.25));
        assert_eq!(cpu_at(&samples, at(150)), Some(1.5));
        assert_eq!(cpu_at(&samples, at(300)), None, "after the last sample");
        assert_eq!(cpu_at(&samples, at(0) - Duration::from_millis(1)), None);
    }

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
            peak_rss_mb: RunRss::default(),
        }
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
            comm: "cluster".into(),
        };
        let p = Plan::new(&a).expect("defaults are valid");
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
        assert!(p.training.iter().any(|&(n, _)| n == 2));
        let full = Plan::new(&BenchArgs {
            quick: false,
            ..a.clone()
        })
        .expect("valid");
        assert_eq!(full.acting.len(), 6);
        assert_eq!(full.stages(), 10);
        assert!(Plan::new(&BenchArgs {
            acting_seconds: Some(0.0),
            ..a.clone()
        })
        .is_err());
        let err = Plan::new(&BenchArgs {
            comm: "clusters".into(),
            ..a
        })
        .expect_err("an unknown mode is refused before anything starts");
        assert!(err.to_string().contains("clusters"), "{err}");
    }
}
