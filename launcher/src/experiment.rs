//! `launcher experiment`: a grid of environments × communication modes × seeds, each cell
//! a real multi-process run (`launcher up` in a child process, its own run id on the bus),
//! resumable, followed by one progress bar, and reported as tables, CSV, JSON and curves.
//!
//! Layout: `OUT/runs/<env-dir>/<comm>/seed-<s>/` is the run folder of one cell (with its
//! `up.log`); a cell whose `summary.json` holds an evaluation is finished and is skipped
//! on the next call; anything else in its folder is cleared and the cell runs again.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use env_server::cli::EnvArgs;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use runfiles::metrics::MetricsTable;

use protocol::CommMode;

use crate::paper::{self, SeedPlan};
use crate::report::{self, RunRecord};
use crate::run::RunConfig;
use crate::summary::Summary;

/// Default training budget in env steps for an environment and team size.
pub fn default_steps(env: &str, agents: usize) -> u64 {
    match (env, agents) {
        ("closedrooms", _) => 50_000,
        ("bottleneck", 2) => 400_000,
        ("bottleneck", _) => 1_500_000,
        _ => 3_000_000,
    }
}

/// Default number of parallel env copies for an environment and team size.
pub fn default_copies(env: &str, agents: usize) -> usize {
    match (env, agents) {
        ("closedrooms", _) | ("bottleneck", 2) => 16,
        _ => 64,
    }
}

/// One environment of the grid: `closedrooms`, `bottleneck:3`, ...
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EnvSpec {
    /// Environment name.
    pub name: String,
    /// Team size.
    pub agents: usize,
    /// Whether the label carries `:N`: always for Bottleneck (the paper's three teams),
    /// and for any other env whose team is not its default size (LBF beyond 2 players),
    /// so that two team sizes never share a folder.
    pub sized: bool,
}

impl EnvSpec {
    /// Parses `name` or `name:agents` and validates it against the env server's rules.
    pub fn parse(s: &str) -> Result<Self> {
        let (name, agents) = match s.trim().split_once(':') {
            Some((n, a)) => {
                let a: usize = a.parse().with_context(|| {
                    format!("{s:?}: the number after ':' is a team size, e.g. bottleneck:3")
                })?;
                (n.trim().to_owned(), Some(a))
            }
            None => (s.trim().to_owned(), None),
        };
        let cfg = EnvArgs::named(&name, agents)
            .to_config()
            .with_context(|| format!("--env {s:?}"))?;
        let spec = cfg.spec();
        let default_team = EnvArgs::named(&name, None)
            .to_config()
            .map(|c| c.spec().agents)
            .ok();
        Ok(Self {
            name: spec.name.as_str().to_owned(),
            agents: spec.agents,
            sized: spec.name.as_str() == "bottleneck" || default_team != Some(spec.agents),
        })
    }

    /// The label in tables and records: `closedrooms`, `bottleneck:3`.
    pub fn label(&self) -> String {
        if self.sized {
            format!("{}:{}", self.name, self.agents)
        } else {
            self.name.clone()
        }
    }

    /// The folder name: `closedrooms`, `bottleneck-3`.
    pub fn dir(&self) -> String {
        self.label().replace(':', "-")
    }
}

/// What an experiment runs.
#[derive(Clone, Debug)]
pub struct ExperimentConfig {
    /// Environments.
    pub envs: Vec<EnvSpec>,
    /// Communication modes.
    pub comms: Vec<CommMode>,
    /// The seeds of each cell.
    pub seeds: SeedPlan,
    /// Whether this is the paper's grid (`--preset paper`): then `paper.md` is written too.
    pub paper: bool,
    /// Output folder.
    pub out: PathBuf,
    /// Runs at a time.
    pub jobs: usize,
    /// Budget override (env steps) for every cell.
    pub steps: Option<u64>,
    /// Copies override for every cell.
    pub copies: Option<usize>,
    /// Evaluation episodes per cell.
    pub eval_episodes: u64,
    /// Extra flags for every `launcher up` (agent args, env args, faults).
    pub up_args: Vec<String>,
    /// The launcher binary to start cells with.
    pub launcher: PathBuf,
    /// Folder of the env-server and agent binaries.
    pub bin_dir: Option<PathBuf>,
    /// No progress bar.
    pub quiet: bool,
    /// Run nothing: write the reports from the cells finished so far.
    pub report_only: bool,
    /// Aggregate runs built from different commits into one cell (else an error).
    pub allow_mixed: bool,
    /// The channel axes (`--k`, `--msg-indices`): codebook sizes and indices per message
    /// that the codebook modes' cells range over (empty: the agents' defaults, one cell).
    pub ks: Vec<usize>,
    /// Indices per message M of the cluster modes' cells (empty: 1 when `ks` is given).
    pub msg_indices: Vec<usize>,
}

impl ExperimentConfig {
    /// Whether the grid has channel axes (then the frontier is written).
    pub fn has_channel_axes(&self) -> bool {
        !self.ks.is_empty() || !self.msg_indices.is_empty()
    }

    /// The channel points of `comm`'s cells in `env`: K × M for the cluster modes, K for
    /// CentroidComm (one centroid per message), none for the other modes or without axes.
    fn channel_points(&self, env: &EnvSpec, comm: CommMode) -> Vec<Option<ChannelPoint>> {
        if !self.has_channel_axes() || !comm.uses_codebook() {
            return vec![None];
        }
        let ks = match self.ks.as_slice() {
            [] => vec![protocol::defaults::codebook_size(&env.name)],
            ks => ks.to_vec(),
        };
        let ms = match self.msg_indices.as_slice() {
            ms if comm.discrete() && !ms.is_empty() => ms.to_vec(),
            _ => vec![1],
        };
        let mut out = Vec::new();
        for &k in &ks {
            for &m in &ms {
                let p = Some(ChannelPoint { k, m });
                if !out.contains(&p) {
                    out.push(p);
                }
            }
        }
        out
    }
}

/// One point on the channel axes: codebook size K and indices per message M, so
/// M·⌈log2 K⌉ bits per agent per env step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ChannelPoint {
    /// Codebook size K.
    pub k: usize,
    /// Indices per message M.
    pub m: usize,
}

impl ChannelPoint {
    /// Bits of content per agent per env step: M·⌈log2 K⌉.
    pub fn bits(&self) -> u32 {
        self.m as u32 * protocol::bits_for(self.k)
    }
}

/// One cell of the grid.
#[derive(Clone, Debug)]
pub struct Cell {
    /// Environment.
    pub env: EnvSpec,
    /// Communication mode.
    pub comm: CommMode,
    /// Seed.
    pub seed: u64,
    /// K and M where the grid has channel axes.
    pub channel: Option<ChannelPoint>,
    /// Training budget (env steps).
    pub steps: u64,
    /// Copies.
    pub copies: usize,
    /// Run folder.
    pub dir: PathBuf,
}

impl Cell {
    fn name(&self) -> String {
        format!("{}/{}/seed-{}", self.env.dir(), self.method(), self.seed)
    }

    /// The row of the cell in the tables and its folder: the mode (`cluster`), with K and
    /// M on channel axes (`cluster-k8-m2`).
    pub fn method(&self) -> String {
        match self.channel {
            Some(p) => format!("{}-k{}-m{}", self.comm, p.k, p.m),
            None => self.comm.to_string(),
        }
    }

    /// Whether the cell has a finished run that matches this experiment.
    fn finished(&self) -> Result<bool> {
        let Ok(s) = Summary::read(&self.dir) else {
            return Ok(false);
        };
        if s.eval.is_none() {
            return Ok(false);
        }
        let cfg = RunConfig::read(&self.dir)?;
        if cfg.steps != self.steps || cfg.copies != self.copies || cfg.comm != self.comm {
            bail!(
                "{} holds a finished run with {} env steps, {} copies and comm {}, but this experiment asks for {} env steps, {} copies and comm {}: use another --out, or delete that folder to run it again",
                self.dir.display(),
                cfg.steps,
                cfg.copies,
                cfg.comm,
                self.steps,
                self.copies,
                self.comm
            );
        }
        Ok(true)
    }

    fn record(&self) -> Result<RunRecord> {
        let s = Summary::read(&self.dir)
            .with_context(|| format!("{}: no summary.json", self.dir.display()))?;
        if s.eval.is_none() {
            bail!("{}: summary.json has no evaluation", self.dir.display());
        }
        let mut r = RunRecord::of(&self.env.label(), &self.dir, &s);
        r.comm = self.method();
        r.seed = self.seed;
        Ok(r)
    }

    /// Env steps done so far (from agent 0's last metrics row).
    fn progress(&self) -> u64 {
        last_global_step(&self.dir.join("agent-0").join("metrics.csv")).unwrap_or(0)
    }
}

fn last_global_step(metrics: &Path) -> Option<u64> {
    let step = MetricsTable::read(metrics).ok()?.last("global_step")?;
    Some(step as u64)
}

/// Every cell of the grid, environments first, then methods in the paper's order, then seeds.
pub fn cells(cfg: &ExperimentConfig) -> Vec<Cell> {
    let mut comms = cfg.comms.clone();
    comms.sort();
    comms.dedup();
    let mut out = Vec::new();
    for env in &cfg.envs {
        for (comm, channel) in comms
            .iter()
            .flat_map(|&c| cfg.channel_points(env, c).into_iter().map(move |p| (c, p)))
        {
            for seed in cfg.seeds.for_cell(&env.label(), comm.as_str()) {
                let mut cell = Cell {
                    env: env.clone(),
                    comm,
                    seed,
                    channel,
                    steps: cfg
                        .steps
                        .unwrap_or_else(|| default_steps(&env.name, env.agents)),
                    copies: cfg
                        .copies
                        .unwrap_or_else(|| default_copies(&env.name, env.agents)),
                    dir: PathBuf::new(),
                };
                cell.dir = cfg
                    .out
                    .join("runs")
                    .join(env.dir())
                    .join(cell.method())
                    .join(format!("seed-{seed}"));
                out.push(cell);
            }
        }
    }
    out
}

/// How an experiment ended.
#[derive(Debug)]
pub struct ExperimentReport {
    /// Records of every finished cell.
    pub records: Vec<RunRecord>,
    /// Cells that failed, with the reason.
    pub failed: Vec<(String, String)>,
    /// Cells that were already finished and skipped.
    pub skipped: usize,
    /// Files written.
    pub files: Vec<PathBuf>,
    /// Whether the user interrupted it.
    pub interrupted: bool,
}

struct Running {
    cell: Cell,
    child: Child,
    started: Instant,
}

/// Runs the experiment: every unfinished cell, `jobs` at a time; then the reports.
pub fn run(cfg: &ExperimentConfig, cancel: &AtomicBool) -> Result<ExperimentReport> {
    if cfg.envs.is_empty() || cfg.comms.is_empty() || cfg.seeds.is_empty() {
        bail!("nothing to run: give at least one --env, one --comm and --seeds ≥ 1");
    }
    std::fs::create_dir_all(&cfg.out).with_context(|| format!("creating {}", cfg.out.display()))?;
    let all = cells(cfg);
    let mut todo = VecDeque::new();
    let mut skipped = 0;
    for c in &all {
        if c.finished()? {
            skipped += 1;
        } else if !cfg.report_only {
            todo.push_back(c.clone());
        }
    }
    if !cfg.allow_mixed {
        check_commits(cfg, &all, &todo)?;
    }
    let total_steps: u64 = todo.iter().map(|c| c.steps).sum();
    let bar = ProgressBar::new(total_steps.max(1));
    if cfg.quiet {
        bar.set_draw_target(ProgressDrawTarget::hidden());
    }
    bar.set_style(
        ProgressStyle::with_template(
            "{spinner} [{elapsed_precise}] {bar:30} {human_pos}/{human_len} env steps, ETA {eta} | {msg}",
        )
        .expect("valid template"),
    );
    bar.enable_steady_tick(Duration::from_millis(500));
    tracing::info!(
        cells = all.len(),
        skipped,
        to_run = todo.len(),
        jobs = cfg.jobs,
        "experiment"
    );
    eprintln!(
        "experiment: {} cells ({} finished before, {} to run, {} at a time) in {}",
        all.len(),
        skipped,
        todo.len(),
        cfg.jobs,
        cfg.out.display()
    );
    let n_todo = todo.len();
    let mut running: Vec<Running> = Vec::new();
    let mut done_steps = 0u64;
    let mut done = 0usize;
    let mut failed = Vec::new();
    let mut interrupted = false;
    while !todo.is_empty() || !running.is_empty() {
        if cancel.load(Ordering::Relaxed) && !interrupted {
            interrupted = true;
            todo.clear();
            for r in &running {
                // SAFETY: kill(2) on our own child; the child stops its own processes.
                unsafe {
                    libc::kill(r.child.id() as i32, libc::SIGTERM);
                }
            }
        }
        while running.len() < cfg.jobs.max(1) {
            let Some(cell) = todo.pop_front() else { break };
            match start(cfg, &cell) {
                Ok(child) => running.push(Running {
                    cell,
                    child,
                    started: Instant::now(),
                }),
                Err(e) => failed.push((cell.name(), format!("{e:#}"))),
            }
        }
        let mut i = 0;
        while i < running.len() {
            match running[i].child.try_wait() {
                Ok(Some(status)) => {
                    let r = running.swap_remove(i);
                    done += 1;
                    done_steps += r.cell.steps;
                    let secs = r.started.elapsed().as_secs_f64();
                    if status.success() {
                        let line = match r.cell.record() {
                            Ok(rec) => format!(
                                "{}: success {:.3}, reward {:.3}, {:.2} steps ({secs:.0} s)",
                                r.cell.name(),
                                rec.eval.success_rate,
                                rec.eval.mean_reward,
                                rec.eval.mean_steps
                            ),
                            Err(e) => format!("{}: {e:#}", r.cell.name()),
                        };
                        say(&bar, cfg.quiet, line);
                    } else if !interrupted {
                        let log = r.cell.dir.join("up.log");
                        let why = format!(
                            "{status}; last lines of {}:\n{}",
                            log.display(),
                            crate::run::tail(&log, 12)
                        );
                        say(&bar, cfg.quiet, format!("{} FAILED: {why}", r.cell.name()));
                        failed.push((r.cell.name(), why));
                    }
                }
                Ok(None) => i += 1,
                Err(e) => {
                    let r = running.swap_remove(i);
                    failed.push((r.cell.name(), format!("waiting for it: {e}")));
                }
            }
        }
        let partial: u64 = running
            .iter()
            .map(|r| r.cell.progress().min(r.cell.steps))
            .sum();
        bar.set_position(done_steps + partial);
        let names: Vec<String> = running.iter().map(|r| r.cell.name()).collect();
        bar.set_message(format!(
            "cells {done}/{n_todo} | running {}",
            names.join(", ")
        ));
        std::thread::sleep(Duration::from_millis(200));
    }
    bar.finish_and_clear();
    let mut records = Vec::new();
    for c in &all {
        if let Ok(r) = c.record() {
            records.push(r);
        }
    }
    let mut files = if records.is_empty() {
        Vec::new()
    } else {
        report::write_all(&cfg.out, &records, cfg.allow_mixed)?
    };
    if cfg.has_channel_axes() && !records.is_empty() {
        files.extend(report::write_frontier(&cfg.out, &records)?);
    }
    if cfg.paper && !records.is_empty() {
        let path = cfg.out.join("paper.md");
        report::write_atomic(&path, paper::paper_markdown(&records).as_bytes())?;
        files.push(path);
    }
    Ok(ExperimentReport {
        records,
        failed,
        skipped,
        files,
        interrupted,
    })
}

/// Refuses, before anything runs, a grid whose finished cells and the cells about to run
/// (built by this launcher) would put runs of different commits into one cell.
fn check_commits(cfg: &ExperimentConfig, all: &[Cell], todo: &VecDeque<Cell>) -> Result<()> {
    let finished: Vec<RunRecord> = all
        .iter()
        .filter(|c| !todo.iter().any(|t| t.dir == c.dir))
        .filter_map(|c| c.record().ok())
        .collect();
    let this = bus::build_info::current();
    let labels: Vec<(String, String)> = todo.iter().map(|c| (c.env.label(), c.method())).collect();
    let runs = finished
        .iter()
        .map(|r| {
            (
                r.env.as_str(),
                r.comm.as_str(),
                r.seed,
                r.build.commit.as_str(),
            )
        })
        .chain(
            todo.iter()
                .zip(&labels)
                .map(|(c, (l, m))| (l.as_str(), m.as_str(), c.seed, this.commit.as_str())),
        );
    let mixed = report::mixed_cells(runs);
    if mixed.is_empty() {
        return Ok(());
    }
    Err(report::mixed_error(&cfg.out, &mixed).context(format!(
        "nothing was run: the cells still to run would be built from this launcher's commit {}",
        this.short()
    )))
}

/// A line above the bar, or on stderr when the bar is hidden.
fn say(bar: &ProgressBar, quiet: bool, line: String) {
    if quiet {
        eprintln!("{line}");
    } else {
        bar.println(line);
    }
}

fn start(cfg: &ExperimentConfig, cell: &Cell) -> Result<Child> {
    if cell.dir.exists() {
        // An unfinished cell starts over: a half-trained run cannot be told apart from a
        // finished one by its metrics, and the env server does not resume.
        std::fs::remove_dir_all(&cell.dir)
            .with_context(|| format!("clearing the unfinished run {}", cell.dir.display()))?;
    }
    std::fs::create_dir_all(&cell.dir)
        .with_context(|| format!("creating {}", cell.dir.display()))?;
    let mut args: Vec<String> = vec!["up".into(), "--env".into(), cell.env.name.clone()];
    args.extend(["--agents".into(), cell.env.agents.to_string()]);
    args.extend(["--comm".into(), cell.comm.to_string()]);
    args.extend(["--seed".into(), cell.seed.to_string()]);
    args.extend(["--steps".into(), cell.steps.to_string()]);
    args.extend(["--copies".into(), cell.copies.to_string()]);
    args.extend(["--eval-episodes".into(), cfg.eval_episodes.to_string()]);
    args.extend(["--run-dir".into(), cell.dir.display().to_string()]);
    args.push("--quiet".into());
    if let Some(b) = &cfg.bin_dir {
        args.extend(["--bin-dir".into(), b.display().to_string()]);
    }
    args.extend(cfg.up_args.iter().cloned());
    if let Some(p) = cell.channel {
        args.push(format!("--agent-arg=--k={}", p.k));
        args.push(format!("--agent-arg=--msg-indices={}", p.m));
    }
    let log = std::fs::File::create(cell.dir.join("up.log"))?;
    let err = log.try_clone()?;
    crate::child::die_with_launcher(&mut Command::new(&cfg.launcher))
        .args(&args)
        .stdin(Stdio::null())
        .stdout(log)
        .stderr(err)
        .spawn()
        .with_context(|| format!("starting {} for {}", cfg.launcher.display(), cell.name()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg(out: &Path) -> ExperimentConfig {
        ExperimentConfig {
            envs: vec![
                EnvSpec::parse("closedrooms").unwrap(),
                EnvSpec::parse("bottleneck:3").unwrap(),
            ],
            comms: vec![CommMode::Cluster, CommMode::None, CommMode::Cluster],
            seeds: SeedPlan::Range(0..2),
            paper: false,
            out: out.to_path_buf(),
            jobs: 1,
            steps: None,
            copies: None,
            eval_episodes: 10,
            up_args: vec![],
            launcher: PathBuf::from("launcher"),
            bin_dir: None,
            quiet: true,
            report_only: false,
            allow_mixed: false,
            ks: vec![],
            msg_indices: vec![],
        }
    }

    #[test]
    fn env_specs_parse_and_validate() {
        let b = EnvSpec::parse("bottleneck:4").unwrap();
        assert_eq!(
            (b.label(), b.dir()),
            ("bottleneck:4".into(), "bottleneck-4".into())
        );
        let c = EnvSpec::parse(" closedrooms ").unwrap();
        assert_eq!((c.label(), c.agents), ("closedrooms".into(), 2));
        assert!(EnvSpec::parse("bottleneck:9").is_err());
        assert!(EnvSpec::parse("closedrooms:3").is_err());
        assert!(EnvSpec::parse("nowhere").is_err());
        assert!(EnvSpec::parse("bottleneck:x").is_err());
    }

    #[test]
    fn cells_are_in_paper_order_with_per_env_defaults() {
        let dir = tempfile::tempdir().unwrap();
        let cs = cells(&cfg(dir.path()));
        let names: Vec<String> = cs.iter().map(|c| c.name()).collect();
        assert_eq!(
            names,
            [
                "closedrooms/none/seed-0",
                "closedrooms/none/seed-1",
                "closedrooms/cluster/seed-0",
                "closedrooms/cluster/seed-1",
                "bottleneck-3/none/seed-0",
                "bottleneck-3/none/seed-1",
                "bottleneck-3/cluster/seed-0",
                "bottleneck-3/cluster/seed-1",
            ]
        );
        assert_eq!((cs[0].steps, cs[0].copies), (50_000, 16));
        assert_eq!((cs[4].steps, cs[4].copies), (1_500_000, 64));
        assert_eq!(cs[5].dir, dir.path().join("runs/bottleneck-3/none/seed-1"));
    }

    #[test]
    fn every_team_size_has_its_own_folder() {
        let label = |s: &str| {
            let e = EnvSpec::parse(s).unwrap();
            (e.label(), e.dir())
        };
        // LBF's default team keeps the folder of the paper's records; other sizes are
        // labelled as Bottleneck's always are.
        assert_eq!(label("lbf"), ("lbf".into(), "lbf".into()));
        assert_eq!(label("lbf:2"), ("lbf".into(), "lbf".into()));
        assert_eq!(label("lbf:4"), ("lbf:4".into(), "lbf-4".into()));
        assert_eq!(label("lbf:16"), ("lbf:16".into(), "lbf-16".into()));
        assert_eq!(
            label("bottleneck"),
            ("bottleneck:2".into(), "bottleneck-2".into())
        );
        assert_eq!(
            label("closedrooms"),
            ("closedrooms".into(), "closedrooms".into())
        );
    }

    #[test]
    fn the_paper_plan_gives_each_cell_its_own_seeds_and_a_range_starts_anywhere() {
        let dir = tempfile::tempdir().unwrap();
        let mut c = cfg(dir.path());
        c.comms = vec![CommMode::Random, CommMode::Cluster];
        c.seeds = SeedPlan::Paper;
        let count = |env: &str, comm: &str| {
            cells(&c)
                .iter()
                .filter(|x| x.env.label() == env && x.comm.as_str() == comm)
                .count()
        };
        assert_eq!(count("closedrooms", "cluster"), 10);
        assert_eq!(count("bottleneck:3", "cluster"), 10);
        assert_eq!(count("bottleneck:3", "random"), 10);
        c.seeds = SeedPlan::Range(100..102);
        let seeds: Vec<u64> = cells(&c).iter().map(|x| x.seed).collect();
        assert_eq!(seeds, [100, 101, 100, 101, 100, 101, 100, 101]);
        assert!(cells(&c)[1]
            .dir
            .ends_with("runs/closedrooms/cluster/seed-101"));
    }

    #[test]
    fn a_finished_cell_with_another_budget_is_an_error_not_a_silent_skip() {
        let dir = tempfile::tempdir().unwrap();
        let c = &cells(&cfg(dir.path()))[0];
        std::fs::create_dir_all(&c.dir).unwrap();
        assert!(!c.finished().unwrap());
        let mut rc: serde_json::Value = serde_json::json!({
            "run_id": "x", "env": EnvArgs::named("closedrooms", Some(2)), "agents": 2,
            "comm": "none", "steps": 999, "copies": 16, "seed": 0, "eval_episodes": 10,
            "listen": "tcp/127.0.0.1:1", "agent_listen": [], "run_dir": c.dir,
            "agent_args": [], "env_args": [], "resume": false, "bin_dir": "/"
        });
        std::fs::write(c.dir.join("config.json"), rc.to_string()).unwrap();
        let summary = serde_json::json!({
            "env": "closedrooms", "agents": 2, "comm": "none", "seed": 0, "env_steps": 999,
            "wall_seconds": 1.0, "env_steps_per_sec": 1.0,
            "eval": {"episodes": 10, "mean_reward": 0.4, "success_rate": 0.5, "mean_steps": 2.0},
            "train_last": {"episodes": 0, "mean_reward": 0.0, "success_rate": 0.0, "mean_steps": 0.0},
            "missed_actions": [0, 0], "malformed": 0, "lockstep_us_p50": 0.0, "lockstep_us_p99": 0.0
        });
        std::fs::write(c.dir.join("summary.json"), summary.to_string()).unwrap();
        let err = c.finished().unwrap_err().to_string();
        assert!(
            err.contains("999 env steps") && err.contains("50000 env steps"),
            "{err}"
        );
        rc["steps"] = 50_000.into();
        std::fs::write(c.dir.join("config.json"), rc.to_string()).unwrap();
        assert!(c.finished().unwrap());
        assert_eq!(c.record().unwrap().eval.success_rate, 0.5);
    }

    #[test]
    fn cells_to_run_next_to_finished_runs_of_another_commit_are_refused_up_front() {
        let dir = tempfile::tempdir().unwrap();
        let mut c = cfg(dir.path());
        c.envs.truncate(1);
        c.comms = vec![CommMode::None];
        let all = cells(&c);
        let done = &all[0];
        std::fs::create_dir_all(&done.dir).unwrap();
        let config = serde_json::json!({
            "run_id": "x", "env": EnvArgs::named("closedrooms", Some(2)), "agents": 2,
            "comm": "none", "steps": 50_000, "copies": 16, "seed": 0, "eval_episodes": 10,
            "listen": "tcp/127.0.0.1:1", "agent_listen": [], "run_dir": done.dir,
            "agent_args": [], "env_args": [], "resume": false, "bin_dir": "/"
        });
        std::fs::write(done.dir.join("config.json"), config.to_string()).unwrap();
        let other = "f".repeat(40);
        let summary = serde_json::json!({
            "env": "closedrooms", "agents": 2, "comm": "none", "seed": 0, "env_steps": 50_000,
            "wall_seconds": 1.0, "env_steps_per_sec": 1.0,
            "eval": {"episodes": 10, "mean_reward": 0.4, "success_rate": 0.5, "mean_steps": 2.0},
            "train_last": {"episodes": 0, "mean_reward": 0.0, "success_rate": 0.0, "mean_steps": 0.0},
            "missed_actions": [0, 0], "malformed": 0, "lockstep_us_p50": 0.0, "lockstep_us_p99": 0.0,
            "build": {"commit": other, "dirty": false}
        });
        std::fs::write(done.dir.join("summary.json"), summary.to_string()).unwrap();
        assert_eq!(done.record().unwrap().build.commit, other);

        let this = bus::build_info::current();
        let err = format!("{:#}", run(&c, &AtomicBool::new(false)).unwrap_err());
        let needle = format!(
            "closedrooms / NoComm: ffffffffffff (seed 0), {} (seed 1)",
            this.short()
        );
        assert!(err.contains(&needle), "{needle:?} not in {err}");
        assert!(
            err.contains("nothing was run") && err.contains("--allow-mixed"),
            "{err}"
        );
        assert!(!all[1].dir.exists(), "the second seed was started");

        // Reporting the finished cell alone mixes nothing.
        c.report_only = true;
        let r = run(&c, &AtomicBool::new(false)).unwrap();
        assert_eq!(r.records.len(), 1);
        assert!(dir.path().join("results.md").is_file());
    }
}
