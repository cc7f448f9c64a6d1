//! `launcher`: run ClusterComm teams on one machine.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use env_server::cli::EnvArgs;
use launcher::experiment::{self, check_comm, default_copies, default_steps, EnvSpec};
use launcher::faults::{Fault, FaultPlan};
use launcher::paper::{SeedPlan, PAPER_ENVS};
use launcher::progress::Progress;
use launcher::run::{self, Outcome, RunConfig};
use launcher::settings::check_training_budget;
use launcher::summary;
use protocol::Keys;

#[derive(Parser)]
#[command(
    name = "launcher",
    version = bus::build_info::version(env!("CARGO_PKG_VERSION")),
    about = "Train and evaluate ClusterComm teams: one env-server process and one process per agent on a zenoh bus"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train a team, evaluate it, and write the run folder.
    Up(Box<UpArgs>),
    /// Evaluate the trained agents of a run folder (each in its own process, no learning).
    Eval(EvalArgs),
    /// Run a grid of environments × communication modes × seeds (each cell a real
    /// multi-process run), resumably, and write results.md/.csv/.json and the curves.
    Experiment(Box<ExperimentArgs>),
    /// Write the compact records of an experiment's finished runs (config, summary, the
    /// binned training curve, reduced agent metrics: a few KB a run) to another folder, from
    /// which `experiment --report-only --out DEST` rebuilds the tables and curves.
    Compact(CompactArgs),
    // --- launcher bench (launcher/src/bench.rs) ---
    /// Measure this machine: raw zenoh round trip, lock-step latency and acting throughput,
    /// training throughput, PPO update time, peak memory, against the targets.
    Bench(launcher::bench::BenchArgs),
    /// The far end of the bench's raw zenoh round trip (started by `launcher bench`).
    #[command(hide = true)]
    ZenohEcho(launcher::bench::EchoArgs),
    // --- end launcher bench ---
}

#[derive(clap::Args)]
struct UpArgs {
    #[command(flatten)]
    env: EnvArgs,
    /// Communication mode: none, latent, cluster, cluster-spherical, centroid, random.
    #[arg(long, default_value = "cluster")]
    comm: String,
    /// Training budget in env steps = lock-steps × copies [default: per env: closedrooms
    /// 50k, bottleneck 2/3/4 agents 400k/1.5M/1.5M, redbluedoors 3M, lbf 3M]; k and M
    /// suffixes, e.g. 3M.
    #[arg(long, value_parser = bus::parse_steps)]
    steps: Option<u64>,
    /// Parallel env copies B (stepped together, one payload per agent per step)
    /// [default: 16 for closedrooms and bottleneck with 2 agents, 64 otherwise].
    #[arg(long)]
    copies: Option<usize>,
    /// Seed of the environments and of the agents.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Run folder [default: runs/<env>-<agents>a-<comm>-s<seed>-<time>].
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Evaluation episodes after training.
    #[arg(long, default_value_t = 1000)]
    eval_episodes: u64,
    /// Where the env server listens [default: tcp/127.0.0.1:<free port>]; recorded in
    /// config.json so outside zenoh tools can attach to the run.
    #[arg(long)]
    listen: Option<String>,
    /// Folder of the env-server and agent binaries [default: the launcher's own folder].
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// Where the agents run their PPO updates: cpu, or cuda / cuda:N (a CUDA libtorch,
    /// `CLUSTERCOMM_TORCH=cuda ./run.sh …`, on a machine with a GPU). Acting stays on the
    /// CPU.
    #[arg(long, default_value = "cpu", value_parser = parse_device)]
    device: String,
    #[command(flatten)]
    extra: ExtraArgs,
    #[command(flatten)]
    faults: FaultArgs,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

/// Flags passed on to the children of a run.
#[derive(clap::Args, Clone, Default)]
struct ExtraArgs {
    /// Extra argument for every agent, e.g. --agent-arg=--learning-rate=1e-3 (repeatable).
    #[arg(long = "agent-arg", allow_hyphen_values = true)]
    agent_args: Vec<String>,
    /// Extra argument for the env server, e.g. --env-arg=--step-deadline-ms=1000 (repeatable).
    #[arg(long = "env-arg", allow_hyphen_values = true)]
    env_args: Vec<String>,
}

/// Fault injection flags (times in training env steps, `k`/`M` suffixes).
#[derive(clap::Args, Clone, Default)]
struct FaultArgs {
    /// SIGKILL agent AGENT at env step T, e.g. --kill 1@20k (it stays away; repeatable).
    #[arg(long, value_name = "AGENT@T")]
    kill: Vec<String>,
    /// At env step T, kill agent AGENT if it runs and start it again from its newest
    /// checkpoint, e.g. --restart 1@30k (repeatable).
    #[arg(long, value_name = "AGENT@T")]
    restart: Vec<String>,
    /// Freeze agent AGENT (SIGSTOP) from env step FROM to TO, then let it go on (SIGCONT),
    /// e.g. --pause 0@20k..25k (repeatable).
    #[arg(long, value_name = "AGENT@FROM..TO")]
    pause: Vec<String>,
    /// Hold agent AGENT's outgoing messages and actions back by MS milliseconds, for the
    /// whole run or from FROM to TO, e.g. --delay 1=50@10k..20k.
    #[arg(long, value_name = "AGENT=MS[@FROM..TO]")]
    delay: Vec<String>,
    /// Lose a share P of agent AGENT's messages, e.g. --drop 0=0.5@10k..20k.
    #[arg(long, value_name = "AGENT=P[@FROM..TO]")]
    drop: Vec<String>,
}

impl FaultArgs {
    fn plan(&self, agents: usize) -> Result<FaultPlan> {
        let mut v = Vec::new();
        for (flag, list) in [
            ("kill", &self.kill),
            ("restart", &self.restart),
            ("pause", &self.pause),
        ] {
            for x in list {
                v.push(Fault::parse_at(flag, x)?);
            }
        }
        for (flag, list) in [("delay", &self.delay), ("drop", &self.drop)] {
            for x in list {
                v.push(Fault::parse_rate(flag, x)?);
            }
        }
        FaultPlan::new(v, agents)
    }

    /// The same flags for a child `launcher up`.
    fn to_args(&self) -> Vec<String> {
        let mut out = Vec::new();
        for (flag, list) in [
            ("kill", &self.kill),
            ("restart", &self.restart),
            ("pause", &self.pause),
            ("delay", &self.delay),
            ("drop", &self.drop),
        ] {
            for x in list {
                out.push(format!("--{flag}={x}"));
            }
        }
        out
    }
}

#[derive(clap::Args)]
struct ExperimentArgs {
    /// Environments, comma-separated, with the team size after ':' where it varies:
    /// e.g. closedrooms,bottleneck:3.
    #[arg(
        long,
        value_delimiter = ',',
        required_unless_present = "preset",
        conflicts_with = "preset"
    )]
    env: Vec<String>,
    /// The paper's whole grid: its six configurations × its six methods, 10 seeds for
    /// ClosedRooms, 2-agent Bottleneck and Random, 5 elsewhere, with the frozen defaults;
    /// also writes paper.md (ours beside the paper's Tables 1 and 2).
    #[arg(long, value_enum)]
    preset: Option<Preset>,
    /// With --preset: only these of its environments, comma-separated (e.g. closedrooms,lbf).
    #[arg(long, value_delimiter = ',', requires = "preset")]
    only: Vec<String>,
    /// Communication modes, comma-separated (none, latent, cluster, cluster-spherical,
    /// centroid, random); rows follow the paper's order [default: none,latent,cluster; all
    /// six with --preset paper].
    #[arg(long, value_delimiter = ',')]
    comm: Vec<String>,
    /// Seeds of every cell: N for 0..N, or A..B for A up to B excluded (e.g. tuning seeds
    /// 100..102) [default: 3; the paper's counts with --preset paper].
    #[arg(long)]
    seeds: Option<SeedPlan>,
    /// Output folder (runs/, results.md, results.csv, results.json, curves-*.png/svg).
    #[arg(long)]
    out: PathBuf,
    /// Runs at a time [default: one per two cores, at least 1].
    #[arg(long)]
    jobs: Option<usize>,
    /// Training budget in env steps for every cell [default: per env, as `up`]; k and M
    /// suffixes, e.g. 3M.
    #[arg(long, value_parser = bus::parse_steps)]
    steps: Option<u64>,
    /// Parallel env copies for every cell [default: per env, as `up`].
    #[arg(long)]
    copies: Option<usize>,
    /// Evaluation episodes per cell.
    #[arg(long, default_value_t = 1000)]
    eval_episodes: u64,
    #[command(flatten)]
    extra: ExtraArgs,
    #[command(flatten)]
    faults: FaultArgs,
    /// Folder of the env-server and agent binaries [default: the launcher's own folder].
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
    /// Run nothing: write results.md/.csv/.json and the curves from the cells finished so far.
    #[arg(long)]
    report_only: bool,
    /// Aggregate runs built from different git commits into one cell of the tables
    /// (refused otherwise); results.md then lists each cell's commits.
    #[arg(long)]
    allow_mixed: bool,
}

#[derive(clap::Args)]
struct CompactArgs {
    /// An experiment's output folder (its runs/ are read).
    from: PathBuf,
    /// Where the records go (runs/<env>/<comm>/seed-<s>/ as in FROM; replaced if present).
    to: PathBuf,
}

fn compact(a: &CompactArgs) -> Result<()> {
    let c = launcher::records::compact(&a.from, &a.to)?;
    for (dir, why) in &c.skipped {
        eprintln!("left out {}: {why}", dir.display());
    }
    println!(
        "{} run records ({:.1} KB) in {}",
        c.runs,
        c.bytes as f64 / 1024.0,
        a.to.join("runs").display()
    );
    Ok(())
}

#[derive(clap::Args)]
struct EvalArgs {
    /// A run folder written by `launcher up`.
    run_dir: PathBuf,
    /// Evaluation episodes.
    #[arg(long, default_value_t = 1000)]
    episodes: u64,
    /// Print one JSON object {episodes, mean_reward, success_rate, mean_steps}.
    #[arg(long)]
    json: bool,
    /// Extra argument for every agent, after the run's own (repeatable), e.g.
    /// --agent-arg=--centroid-eval=vectors.
    #[arg(long = "agent-arg", allow_hyphen_values = true)]
    agent_args: Vec<String>,
    /// Folder of the env-server and agent binaries [default: the launcher's own folder].
    #[arg(long)]
    bin_dir: Option<PathBuf>,
    /// No progress bar.
    #[arg(long)]
    quiet: bool,
}

fn main() -> Result<()> {
    // Everything the launcher starts runs on this machine: the one-thread receive path
    // (bus::LOCKSTEP_RUNTIME) for it and, by inheritance, for its children.
    let runtime = bus::init_zenoh_runtime();
    bus::init_tracing("warn,zenoh=error");
    tracing::debug!(zenoh_runtime = %runtime, "zenoh thread layout");
    let cancel = Arc::new(AtomicBool::new(false));
    let c = cancel.clone();
    bus::on_signals(move || c.store(true, Ordering::Relaxed))
        .context("installing signal handlers")?;
    match Cli::parse().command {
        Command::Up(a) => up(*a, &cancel),
        Command::Eval(a) => eval(a, &cancel),
        Command::Experiment(a) => experiment(*a, &cancel),
        Command::Compact(a) => compact(&a),
        // --- launcher bench ---
        Command::Bench(a) => launcher::bench::run(&a, &cancel),
        Command::ZenohEcho(a) => launcher::bench::echo(&a, &cancel),
        // --- end launcher bench ---
    }
}

fn endpoint() -> Result<String> {
    Ok(format!(
        "tcp/127.0.0.1:{}",
        bus::free_port().context("finding a free port")?
    ))
}

fn run_id(dir: &std::path::Path) -> String {
    let base: String = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '-'
            }
        })
        .take(40)
        .collect();
    // A leading '-' would make the children read the id as a flag.
    let base = match base.trim_start_matches('-') {
        "" => "run",
        b => b,
    };
    format!("{base}-{:08x}", rand::random::<u32>())
}

fn up(a: UpArgs, cancel: &Arc<AtomicBool>) -> Result<()> {
    let env_cfg = a.env.to_config()?;
    let spec = env_cfg.spec();
    check_comm(&a.comm)?;
    let faults = a.faults.plan(spec.agents)?;
    let copies = a
        .copies
        .unwrap_or_else(|| default_copies(spec.name.as_str(), spec.agents));
    if copies == 0 || copies > protocol::MAX_COPIES {
        bail!(
            "--copies must be between 1 and {}, got {copies}",
            protocol::MAX_COPIES
        );
    }
    let steps = a
        .steps
        .unwrap_or_else(|| default_steps(spec.name.as_str(), spec.agents));
    if steps == 0 && a.eval_episodes == 0 {
        bail!("nothing to do: --steps and --eval-episodes are both 0");
    }
    let agent_args: Vec<String> = device_arg(&a.device)
        .into_iter()
        .chain(a.extra.agent_args.iter().cloned())
        .collect();
    check_training_budget(spec.name.as_str(), &a.comm, steps, copies, &agent_args)?;
    let run_dir = a.run_dir.clone().unwrap_or_else(|| {
        let t = chrono_like_now();
        PathBuf::from("runs").join(format!(
            "{}-{}a-{}-s{}-{t}",
            spec.name.as_str(),
            spec.agents,
            a.comm,
            a.seed
        ))
    });
    std::fs::create_dir_all(&run_dir).with_context(|| format!("creating {}", run_dir.display()))?;
    let mut env = a.env.clone();
    env.agents = Some(spec.agents);
    let cfg = RunConfig {
        run_id: run_id(&run_dir),
        env,
        agents: spec.agents,
        comm: a.comm.clone(),
        steps,
        copies,
        seed: a.seed,
        eval_episodes: a.eval_episodes,
        listen: match &a.listen {
            Some(l) => l.clone(),
            None => endpoint()?,
        },
        agent_listen: (0..spec.agents)
            .map(|_| endpoint())
            .collect::<Result<_>>()?,
        run_dir: run_dir.clone(),
        agent_args,
        env_args: a.extra.env_args.clone(),
        resume: false,
        bin_dir: match &a.bin_dir {
            Some(d) => d.clone(),
            None => run::default_bin_dir()?,
        },
        env_out: None,
        faults,
        build: bus::build_info::current(),
    };
    summary::write_json(&run_dir.join("config.json"), &cfg)?;
    eprintln!(
        "training {} agents on {} with comm {} for {} env steps ({} copies); run folder {}",
        cfg.agents,
        spec.name.as_str(),
        cfg.comm,
        steps,
        cfg.copies,
        run_dir.display()
    );
    let start = Instant::now();
    let outcome = run_with_progress(&cfg, cancel, a.quiet)?;
    let wall = start.elapsed().as_secs_f64();
    if outcome == Outcome::Interrupted {
        eprintln!(
            "interrupted; checkpoints and metrics so far are in {}",
            run_dir.display()
        );
        std::process::exit(130);
    }
    let s = summary::write(&cfg, wall)?;
    println!("{}", summary::table(&s));
    println!(
        "{} env steps in {:.1} s ({:.0} env steps/s while training); summary: {}",
        s.env_steps,
        wall,
        s.env_steps_per_sec,
        run_dir.join("summary.json").display()
    );
    Ok(())
}

/// A named experiment grid.
#[derive(Clone, Copy, Debug, clap::ValueEnum)]
enum Preset {
    /// The paper's Tables 1 and 2.
    Paper,
}

fn experiment(a: ExperimentArgs, cancel: &Arc<AtomicBool>) -> Result<()> {
    let paper = matches!(a.preset, Some(Preset::Paper));
    if !paper && !a.only.is_empty() {
        bail!("--only picks environments of a --preset; without one, name them with --env");
    }
    let env_names: Vec<String> = if paper {
        let mut only = Vec::new();
        for o in &a.only {
            let label = EnvSpec::parse(o)
                .with_context(|| format!("--only {o:?}"))?
                .label();
            if !PAPER_ENVS.contains(&label.as_str()) {
                bail!(
                    "--only {o:?}: not one of the paper's configurations ({})",
                    PAPER_ENVS.join(", ")
                );
            }
            only.push(label);
        }
        PAPER_ENVS
            .iter()
            .filter(|e| only.is_empty() || only.iter().any(|o| o == *e))
            .map(|e| e.to_string())
            .collect()
    } else {
        a.env.clone()
    };
    let envs = env_names
        .iter()
        .map(|e| EnvSpec::parse(e))
        .collect::<Result<Vec<_>>>()?;
    let comms: Vec<String> = match (a.comm.is_empty(), paper) {
        (false, _) => a.comm.clone(),
        (true, true) => experiment::COMM_MODES.map(String::from).to_vec(),
        (true, false) => ["none", "latent", "cluster"].map(String::from).to_vec(),
    };
    for c in &comms {
        check_comm(c)?;
    }
    let seeds = match (&a.seeds, paper) {
        (Some(s), _) => s.clone(),
        (None, true) => SeedPlan::Paper,
        (None, false) => SeedPlan::Range(0..3),
    };
    // Fault flags are checked against every env's team size before anything runs.
    for e in &envs {
        a.faults.plan(e.agents)?;
    }
    let cores = std::thread::available_parallelism().map_or(2, |n| n.get());
    let mut up_args = Vec::new();
    for x in &a.extra.agent_args {
        up_args.push(format!("--agent-arg={x}"));
    }
    for x in &a.extra.env_args {
        up_args.push(format!("--env-arg={x}"));
    }
    up_args.extend(a.faults.to_args());
    let cfg = experiment::ExperimentConfig {
        envs,
        comms,
        seeds,
        paper,
        out: a.out.clone(),
        jobs: a.jobs.unwrap_or((cores / 2).max(1)),
        steps: a.steps,
        copies: a.copies,
        eval_episodes: a.eval_episodes,
        up_args,
        launcher: std::env::current_exe().context("locating the launcher binary")?,
        bin_dir: a.bin_dir.clone(),
        quiet: a.quiet,
        report_only: a.report_only,
        allow_mixed: a.allow_mixed,
    };
    if !cfg.report_only {
        // Every cell's budget against its rollout, before any cell runs.
        let mut seen = std::collections::BTreeSet::new();
        for cell in experiment::cells(&cfg)
            .iter()
            .filter(|c| seen.insert((c.env.label(), c.comm.clone())))
        {
            check_training_budget(
                &cell.env.name,
                &cell.comm,
                cell.steps,
                cell.copies,
                &a.extra.agent_args,
            )
            .map_err(|e| anyhow::anyhow!("{} × {}: {e}", cell.env.label(), cell.comm))?;
        }
    }
    let r = experiment::run(&cfg, cancel)?;
    if r.interrupted {
        eprintln!(
            "interrupted; finished cells are kept in {} and skipped next time",
            a.out.display()
        );
        std::process::exit(130);
    }
    if let Ok(md) = std::fs::read_to_string(a.out.join("results.md")) {
        println!("{md}");
    }
    for f in &r.files {
        eprintln!("wrote {}", f.display());
    }
    if !r.failed.is_empty() {
        for (cell, why) in &r.failed {
            eprintln!("FAILED {cell}: {why}");
        }
        bail!(
            "{} of {} cells failed; rerun the same command to retry them (finished cells are skipped)",
            r.failed.len(),
            r.records.len() + r.failed.len()
        );
    }
    Ok(())
}

fn run_with_progress(cfg: &RunConfig, cancel: &Arc<AtomicBool>, quiet: bool) -> Result<Outcome> {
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

fn eval(a: EvalArgs, cancel: &Arc<AtomicBool>) -> Result<()> {
    let path = a.run_dir.join("config.json");
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "reading {}: is {} a run folder of `launcher up`?",
            path.display(),
            a.run_dir.display()
        )
    })?;
    let trained: RunConfig =
        serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
    if a.episodes == 0 {
        bail!("--episodes must be at least 1");
    }
    check_checkpoints(&trained)?;
    let eval_dir = a.run_dir.join(format!("eval-{}", chrono_like_now()));
    std::fs::create_dir_all(&eval_dir)?;
    // Agents read their checkpoints from the trained run's agent folders.
    let mut cfg = trained.clone();
    cfg.run_id = run_id(&eval_dir);
    cfg.steps = 0;
    cfg.eval_episodes = a.episodes;
    cfg.resume = true;
    // Evaluation never updates: its agents need no GPU, whatever the training used (a
    // user's own --agent-arg=--device=… after this one still wins).
    cfg.agent_args.push("--device=cpu".into());
    cfg.agent_args.extend(a.agent_args.iter().cloned());
    // Faults belong to the training run, not to its evaluation; the build is this one.
    cfg.faults = Default::default();
    cfg.build = bus::build_info::current();
    cfg.listen = endpoint()?;
    cfg.agent_listen = (0..cfg.agents).map(|_| endpoint()).collect::<Result<_>>()?;
    if let Some(d) = a.bin_dir {
        cfg.bin_dir = d;
    } else {
        cfg.bin_dir = run::default_bin_dir()?;
    }
    // The env server writes its files into the eval folder; agents keep their own folders.
    cfg.env_out = Some(eval_dir.clone());
    summary::write_json(&eval_dir.join("config.json"), &cfg)?;
    let start = Instant::now();
    let outcome = run_with_progress(&cfg, cancel, a.quiet || a.json)?;
    if outcome == Outcome::Interrupted {
        std::process::exit(130);
    }
    let mut report_cfg = cfg.clone();
    report_cfg.run_dir = eval_dir.clone();
    let mut s = summary::write(&report_cfg, start.elapsed().as_secs_f64())?;
    // The agents wrote their evaluation counters into their own (trained) folders.
    if let Some(bw) = summary::bandwidth(&cfg) {
        s.bandwidth = Some(bw);
        summary::write_json(&eval_dir.join("summary.json"), &s)?;
    }
    let e = s
        .eval
        .clone()
        .context("the env server wrote no evaluation")?;
    if a.json {
        println!("{}", serde_json::to_string(&e)?);
    } else {
        println!("{}", summary::table(&s));
    }
    Ok(())
}

/// Refuses to evaluate a run in which an agent has no checkpoint: its process would
/// evaluate freshly initialised weights as if they were the trained ones.
fn check_checkpoints(trained: &RunConfig) -> Result<()> {
    let agent_dir = |k: usize| trained.run_dir.join(format!("agent-{k}"));
    let missing: Vec<usize> = (0..trained.agents)
        .filter(|&k| {
            protocol::layout::checkpoints(&agent_dir(k).join(protocol::layout::CHECKPOINTS))
                .is_empty()
        })
        .collect();
    if missing.is_empty() {
        return Ok(());
    }
    let names: Vec<String> = missing.iter().map(|k| format!("agent {k}")).collect();
    let folders: Vec<String> = missing
        .iter()
        .map(|&k| {
            agent_dir(k)
                .join(protocol::layout::CHECKPOINTS)
                .display()
                .to_string()
        })
        .collect();
    bail!(
        "cannot evaluate {}: {} {} no checkpoint (nothing in {}), so {} would evaluate \
         untrained weights. Train the run first (`launcher up`; a run with --steps 0 trains \
         nothing); if it was cut before its first checkpoint, train it again",
        trained.run_dir.display(),
        names.join(", "),
        if missing.len() == 1 { "has" } else { "have" },
        folders.join(", "),
        if missing.len() == 1 { "it" } else { "they" },
    )
}

/// `YYYYmmdd-HHMMSS` in UTC, without a date crate.
fn chrono_like_now() -> String {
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
fn parse_device(s: &str) -> Result<String, String> {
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
fn device_arg(device: &str) -> Option<String> {
    (device != "cpu").then(|| format!("--device={device}"))
}

#[cfg(test)]
mod tests {
    use super::{check_checkpoints, device_arg, parse_device, RunConfig};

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
