//! Experiment reports: the paper's Tables 1–2 and its training-curve figure, over seeds.
//!
//! An experiment folder `OUT` holds one `launcher up` run folder per cell at
//! `OUT/runs/<env-dir>/<comm>/seed-<s>/`. Each finished cell becomes a [`RunRecord`]
//! ([`RunRecord::load`], or [`scan_runs`] for a whole folder). From the records:
//!
//! - [`results_markdown`], [`results_csv`], [`results_json`]: the evaluation tables
//!   (mean ± sample std over seeds, methods in [`METHOD_ORDER`] with the paper's names);
//! - [`training_curve`]: a run's success rate and return against env steps, binned from
//!   the env server's `episodes.csv` (training episodes only);
//! - [`agent_metrics`]: message entropy, index churn and bytes per env step from each
//!   agent's `metrics.csv`;
//! - [`plot_curves`], [`plot_metrics`]: PNG and SVG figures (mean over seeds on a common
//!   grid, ± std band), drawn with `plotters` and an embedded DejaVu Sans font;
//! - [`mixed_cells`]: the cells whose runs were built from more than one commit, which
//!   [`write_all`] refuses to aggregate unless told to;
//! - [`write_all`]: every file above into `OUT`.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::{anyhow, bail, Context, Result};
use bus::BuildInfo;
use env_server::server::EpisodeSummary;

use crate::stats::{self, Estimate};
use plotters::coord::Shift;
use plotters::prelude::*;
use serde::ser::SerializeMap;
use serde::{Deserialize, Serialize, Serializer};

/// One finished cell of an experiment.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct RunRecord {
    /// Environment label as the user wrote it, normalised (`closedrooms`, `bottleneck:3`).
    pub env: String,
    /// Communication mode (`none`, `latent`, `cluster`, …).
    pub comm: String,
    /// Seed.
    pub seed: u64,
    /// The run folder (holds `config.json`, `summary.json`, `episodes.csv`, `agent-<k>/`).
    pub run_dir: PathBuf,
    /// Training env steps done (lock-steps × copies).
    pub env_steps: u64,
    /// Wall time of the whole run, seconds.
    pub wall_seconds: f64,
    /// Training env steps per second.
    pub env_steps_per_sec: f64,
    /// Evaluation results (`episodes == 0` when the run was not evaluated).
    pub eval: EpisodeSummary,
    /// The build the run came from (`summary.json` "build"; commit `unknown` for runs
    /// recorded before builds were).
    #[serde(default)]
    pub build: BuildInfo,
    /// Actions that missed the env server's deadline, summed over agents.
    #[serde(default)]
    pub missed_actions: u64,
    /// Lock-steps an agent was absent for (no liveliness token), summed over agents.
    #[serde(default)]
    pub absent_steps: u64,
    /// Other agents' messages heard as silence, summed over agents.
    #[serde(default)]
    pub silences_received: u64,
    /// Whether the run had a fault plan (`summary.json` "faults").
    #[serde(default)]
    pub faults: bool,
}

impl RunRecord {
    /// Whether the run lost actions, agents or messages although no fault was injected:
    /// something in the setup (a slow machine, the bus) went wrong.
    pub fn unexpected_losses(&self) -> bool {
        !self.faults && self.missed_actions + self.absent_steps + self.silences_received > 0
    }
}

/// The generator seed of every bootstrap in the reports.
const BOOTSTRAP_SEED: u64 = 0x5eed;

/// `0.98 [0.95, 1.00]`: a point estimate and its interval, two decimals.
fn estimate_cell(e: Option<Estimate>) -> String {
    match e {
        Some(e) => format!(
            "{} [{}, {}]",
            fixed(e.point, 2),
            fixed(e.lo, 2),
            fixed(e.hi, 2)
        ),
        None => "–".to_owned(),
    }
}

/// The comparisons of each environment's probability-of-improvement figure: ClusterComm
/// against NoComm and against LatentComm (X, Y: P(X > Y)).
pub const IMPROVEMENT_PAIRS: [(&str, &str); 2] = [("cluster", "none"), ("cluster", "latent")];

/// P(X > Y) on the evaluation success rate for one environment and pair of methods.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Improvement {
    /// Environment label.
    pub env: String,
    /// Mode X.
    pub x: String,
    /// Mode Y.
    pub y: String,
    /// P(X > Y) with its 95 % bootstrap interval.
    pub estimate: Estimate,
    /// Evaluated runs of X and of Y.
    pub runs: (usize, usize),
}

/// Every [`IMPROVEMENT_PAIRS`] comparison that `runs` hold both sides of, per
/// environment in table order, on the evaluation success rate.
pub fn improvements(runs: &[RunRecord]) -> Vec<Improvement> {
    let mut out = Vec::new();
    for t in tables(runs) {
        for (x, y) in IMPROVEMENT_PAIRS {
            let find = |m: &str| t.cells.iter().find(|c| c.comm == m);
            let (Some(cx), Some(cy)) = (find(x), find(y)) else {
                continue;
            };
            let (sx, sy) = (cx.scores(|e| e.success_rate), cy.scores(|e| e.success_rate));
            if sx.is_empty() || sy.is_empty() {
                continue;
            }
            out.push(Improvement {
                env: t.env.to_owned(),
                x: x.to_owned(),
                y: y.to_owned(),
                estimate: stats::prob_improvement_ci(
                    &sx,
                    &sy,
                    stats::BOOTSTRAP_SAMPLES,
                    BOOTSTRAP_SEED,
                ),
                runs: (sx.len(), sy.len()),
            });
        }
    }
    out
}

/// The paper's row order of the communication modes.
pub const METHOD_ORDER: [&str; 6] = [
    "none",
    "latent",
    "cluster",
    "cluster-spherical",
    "centroid",
    "random",
];

/// Bins of a training curve in [`write_all`] (equal widths in env steps).
pub const CURVE_BINS: usize = 100;

/// Points of the common x grid that each seed's curve is interpolated onto.
pub const GRID_POINTS: usize = 200;

/// The paper's name of a communication mode (`cluster` → `ClusterComm`); any other
/// string is returned as it is.
pub fn method_name(comm: &str) -> &str {
    match comm {
        "none" => "NoComm",
        "latent" => "LatentComm",
        "cluster" => "ClusterComm",
        "cluster-spherical" => "ClusterComm (Spher.)",
        "centroid" => "CentroidComm",
        "random" => "Random",
        other => other,
    }
}

/// Position of a mode (or of its paper name) in [`METHOD_ORDER`].
fn method_rank(comm: &str) -> Option<usize> {
    METHOD_ORDER
        .iter()
        .position(|&m| m == comm || method_name(m) == comm)
}

/// The environment label of a run: `bottleneck:<agents>` for the bottleneck (the paper
/// reports 2, 3 and 4 agents), the lower-case name otherwise.
pub fn env_label(env: &str, agents: usize) -> String {
    let env = env.to_ascii_lowercase();
    if env == "bottleneck" {
        format!("bottleneck:{agents}")
    } else {
        env
    }
}

/// The folder and file-name form of an environment label: `bottleneck:3` →
/// `bottleneck-3` (characters other than ASCII letters, digits, `-`, `_` and `.`
/// become `_`).
pub fn env_dir(label: &str) -> String {
    label
        .chars()
        .map(|c| match c {
            ':' => '-',
            c if c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.') => c,
            _ => '_',
        })
        .collect()
}

/// The inverse of [`env_dir`] for the bottleneck folders: `bottleneck-3` →
/// `bottleneck:3`; other names are returned as they are.
pub fn env_label_from_dir(dir: &str) -> String {
    match dir.rsplit_once('-') {
        Some((name, n)) if !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()) => {
            format!("{name}:{n}")
        }
        _ => dir.to_owned(),
    }
}

/// The heading of an environment's table: `bottleneck:3` → `Bottleneck, 3 agents`,
/// `lbf` → `Level-based Foraging`.
pub fn env_heading(label: &str) -> String {
    let (name, agents) = match label.split_once(':') {
        Some((n, a)) => (n, Some(a)),
        None => (label, None),
    };
    let pretty = match name {
        "bottleneck" => "Bottleneck",
        "closedrooms" => "ClosedRooms",
        "redbluedoors" => "RedBlueDoors",
        "lbf" => "Level-based Foraging",
        other => other,
    };
    match agents {
        Some(a) => format!("{pretty}, {a} agents"),
        None => pretty.to_owned(),
    }
}

/// The parts of `config.json` (`launcher::run::RunConfig`) a report needs; unknown
/// fields are ignored so that older and newer run folders both read.
#[derive(Deserialize)]
struct RunConfigLite {
    copies: usize,
    steps: u64,
}

/// The parts of `summary.json` (`launcher::summary::Summary`) a record holds.
#[derive(Deserialize)]
struct SummaryLite {
    comm: String,
    seed: u64,
    env_steps: u64,
    wall_seconds: f64,
    env_steps_per_sec: f64,
    #[serde(default)]
    eval: Option<EpisodeSummary>,
    #[serde(default)]
    build: BuildInfo,
    #[serde(default)]
    missed_actions: Vec<u64>,
    /// Recorded for every run since builds were; older runs have it in `faults` only.
    #[serde(default)]
    absent_steps: Option<Vec<u64>>,
    #[serde(default)]
    bandwidth: Option<BandwidthLite>,
    #[serde(default)]
    faults: Option<FaultsLite>,
}

/// The parts of `summary.json` "bandwidth" a record holds.
#[derive(Deserialize)]
struct BandwidthLite {
    #[serde(default)]
    agents: Vec<AgentBandwidthLite>,
}

#[derive(Deserialize)]
struct AgentBandwidthLite {
    #[serde(default)]
    silences_received: u64,
}

/// The parts of `summary.json` "faults" a record holds.
#[derive(Deserialize)]
struct FaultsLite {
    #[serde(default)]
    absent_steps: Vec<u64>,
    #[serde(default)]
    silences_received: Vec<u64>,
}

fn read_config(run_dir: &Path) -> Result<RunConfigLite> {
    let path = run_dir.join("config.json");
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "reading {} (every `launcher up` run folder has one; is {} a run folder?)",
            path.display(),
            run_dir.display()
        )
    })?;
    serde_json::from_str(&text).with_context(|| {
        format!(
            "parsing {} (expected the launcher's run configuration with `copies` and `steps`)",
            path.display()
        )
    })
}

impl RunRecord {
    /// Reads a finished run folder's `summary.json`; `env` is the record's label (see
    /// [`env_label`]). A run without evaluation gets `eval.episodes == 0`.
    pub fn load(env: &str, run_dir: &Path) -> Result<RunRecord> {
        let path = run_dir.join("summary.json");
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "reading {} (the launcher writes it when a run ends; rerun this cell)",
                path.display()
            )
        })?;
        let s: SummaryLite = serde_json::from_str(&text).with_context(|| {
            format!(
                "parsing {} (not a launcher summary; delete the cell folder to rerun it)",
                path.display()
            )
        })?;
        let absent = s
            .absent_steps
            .as_deref()
            .or(s.faults.as_ref().map(|f| f.absent_steps.as_slice()));
        let silences: u64 = match (&s.bandwidth, &s.faults) {
            (Some(b), _) => b.agents.iter().map(|a| a.silences_received).sum(),
            (None, Some(f)) => f.silences_received.iter().sum(),
            (None, None) => 0,
        };
        Ok(RunRecord {
            env: env.to_owned(),
            comm: s.comm,
            seed: s.seed,
            run_dir: run_dir.to_path_buf(),
            env_steps: s.env_steps,
            wall_seconds: s.wall_seconds,
            env_steps_per_sec: s.env_steps_per_sec,
            eval: s.eval.unwrap_or_default(),
            build: s.build,
            missed_actions: s.missed_actions.iter().sum(),
            absent_steps: absent.map_or(0, |a| a.iter().sum()),
            silences_received: silences,
            faults: s.faults.is_some(),
        })
    }
}

/// Every finished cell under `OUT/runs/<env-dir>/<comm>/seed-<s>/`, ordered by
/// environment (the paper's order, then by name), method ([`METHOD_ORDER`]) and seed.
/// Cells without `summary.json` (unfinished) are left out with a warning; a corrupt
/// `summary.json` is an error naming the file.
pub fn scan_runs(out: &Path) -> Result<Vec<RunRecord>> {
    let root = out.join("runs");
    let mut runs = Vec::new();
    for env in sorted_dirs(&root)? {
        let label = env_label_from_dir(&file_name(&env));
        for comm in sorted_dirs(&env)? {
            for cell in sorted_dirs(&comm)? {
                if !file_name(&cell).starts_with("seed-") {
                    continue;
                }
                if !cell.join("summary.json").exists() {
                    tracing::warn!(cell = %cell.display(), "no summary.json (unfinished cell); left out");
                    continue;
                }
                runs.push(RunRecord::load(&label, &cell)?);
            }
        }
    }
    let env_rank = |e: &str| {
        crate::paper::PAPER_ENVS
            .iter()
            .position(|&x| x == e)
            .unwrap_or(usize::MAX)
    };
    runs.sort_by(|a, b| {
        (env_rank(&a.env), &a.env, method_key(&a.comm), a.seed).cmp(&(
            env_rank(&b.env),
            &b.env,
            method_key(&b.comm),
            b.seed,
        ))
    });
    Ok(runs)
}

fn method_key(comm: &str) -> (usize, &str) {
    (method_rank(comm).unwrap_or(usize::MAX), comm)
}

fn file_name(p: &Path) -> String {
    p.file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn sorted_dirs(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).with_context(|| {
        format!(
            "listing {} (an experiment folder holds runs/<env>/<comm>/seed-<s>/)",
            dir.display()
        )
    })?;
    let mut v = Vec::new();
    for e in rd {
        let e = e.with_context(|| format!("listing {}", dir.display()))?;
        if e.path().is_dir() {
            v.push(e.path());
        }
    }
    v.sort_by_key(|a| natural_key(&file_name(a)));
    Ok(v)
}

/// Sorts `seed-10` after `seed-9`.
fn natural_key(s: &str) -> (String, u64) {
    let digits = s.len() - s.trim_end_matches(|c: char| c.is_ascii_digit()).len();
    let (head, tail) = s.split_at(s.len() - digits);
    (head.to_owned(), tail.parse().unwrap_or(0))
}

// ---------------------------------------------------------------------------------------
// Tables

/// Mean and sample standard deviation (`None` below two values).
fn mean_std(xs: &[f64]) -> (Option<f64>, Option<f64>) {
    if xs.is_empty() {
        return (None, None);
    }
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    if xs.len() < 2 {
        return (Some(mean), None);
    }
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (Some(mean), Some(var.sqrt()))
}

/// The runs of one method in one environment.
struct Cell<'a> {
    comm: &'a str,
    /// Sorted by seed.
    runs: Vec<&'a RunRecord>,
}

impl Cell<'_> {
    fn evaluated(&self) -> Vec<&RunRecord> {
        self.runs
            .iter()
            .copied()
            .filter(|r| r.eval.episodes > 0)
            .collect()
    }
    fn stat(&self, f: impl Fn(&EpisodeSummary) -> f64) -> Stat {
        Stat::of(&self.scores(f))
    }
    /// The scores `f` of the evaluated runs, in seed order.
    fn scores(&self, f: impl Fn(&EpisodeSummary) -> f64) -> Vec<f64> {
        self.evaluated().iter().map(|r| f(&r.eval)).collect()
    }
    /// The interquartile mean of `f` over the evaluated runs with its 95 % bootstrap
    /// interval ([`stats::BOOTSTRAP_SAMPLES`] resamples, a fixed generator seed so a
    /// report written twice is the same); `None` without an evaluated run.
    fn iqm(&self, f: impl Fn(&EpisodeSummary) -> f64) -> Option<Estimate> {
        let xs = self.scores(f);
        (!xs.is_empty()).then(|| stats::iqm_ci(&xs, stats::BOOTSTRAP_SAMPLES, BOOTSTRAP_SEED))
    }
    fn mean_env_steps(&self) -> f64 {
        self.runs.iter().map(|r| r.env_steps as f64).sum::<f64>() / self.runs.len().max(1) as f64
    }
    fn mean_wall(&self) -> f64 {
        self.runs.iter().map(|r| r.wall_seconds).sum::<f64>() / self.runs.len().max(1) as f64
    }
    /// The distinct commits of the cell's runs, in seed order.
    fn commits(&self) -> Vec<&str> {
        distinct(self.runs.iter().map(|r| r.build.commit.as_str()))
    }
    /// The `Commit` column: the commit (`, dirty` when a run was built with uncommitted
    /// changes); where the runs differ, each commit with its seeds, after `mixed: ` when
    /// the commits themselves differ.
    fn commit_cell(&self) -> String {
        let mut groups: Vec<(&str, bool, Vec<u64>)> = Vec::new();
        for r in &self.runs {
            let key = (r.build.short(), r.build.dirty == Some(true));
            match groups.iter_mut().find(|g| (g.0, g.1) == key) {
                Some(g) => g.2.push(r.seed),
                None => groups.push((key.0, key.1, vec![r.seed])),
            }
        }
        let name = |commit: &str, dirty: bool| {
            if dirty {
                format!("{commit}, dirty")
            } else {
                commit.to_owned()
            }
        };
        match groups.as_slice() {
            [] => String::new(),
            [(commit, dirty, _)] => name(commit, *dirty),
            _ => {
                let each: Vec<String> = groups
                    .iter()
                    .map(|(c, d, seeds)| format!("{} ({})", name(c, *d), seed_list(seeds)))
                    .collect();
                let mixed = if self.commits().len() > 1 {
                    "mixed: "
                } else {
                    ""
                };
                format!("{mixed}{}", each.join("; "))
            }
        }
    }
}

/// The distinct items, in first-seen order.
fn distinct<'a>(items: impl IntoIterator<Item = &'a str>) -> Vec<&'a str> {
    let mut out: Vec<&str> = Vec::new();
    for x in items {
        if !out.contains(&x) {
            out.push(x);
        }
    }
    out
}

/// `seed 2`, `seeds 0, 1`.
fn seed_list(seeds: &[u64]) -> String {
    let list: Vec<String> = seeds.iter().map(u64::to_string).collect();
    match seeds.len() {
        1 => format!("seed {}", list[0]),
        _ => format!("seeds {}", list.join(", ")),
    }
}

/// A cell of the tables (one method in one environment) whose runs were built from
/// more than one commit.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MixedCell {
    /// Environment label (`closedrooms`, `bottleneck:3`).
    pub env: String,
    /// Communication mode.
    pub comm: String,
    /// Each commit (full hash, or `unknown`) with the seeds built from it, in seed order.
    pub commits: Vec<(String, Vec<u64>)>,
}

/// The cells whose runs come from more than one commit, in table order. Each run is
/// `(env label, comm, seed, commit)`; `launcher experiment` adds the cells it is about
/// to run with its own commit.
pub fn mixed_cells<'a>(
    runs: impl IntoIterator<Item = (&'a str, &'a str, u64, &'a str)>,
) -> Vec<MixedCell> {
    let mut cells: Vec<MixedCell> = Vec::new();
    for (env, comm, seed, commit) in runs {
        let i = match cells.iter().position(|c| c.env == env && c.comm == comm) {
            Some(i) => i,
            None => {
                cells.push(MixedCell {
                    env: env.to_owned(),
                    comm: comm.to_owned(),
                    commits: Vec::new(),
                });
                cells.len() - 1
            }
        };
        let c = &mut cells[i];
        match c.commits.iter_mut().find(|(x, _)| x == commit) {
            Some((_, seeds)) => seeds.push(seed),
            None => c.commits.push((commit.to_owned(), vec![seed])),
        }
    }
    cells.retain(|c| c.commits.len() > 1);
    for c in &mut cells {
        for (_, seeds) in &mut c.commits {
            seeds.sort_unstable();
        }
        c.commits.sort_by_key(|(_, seeds)| seeds.first().copied());
    }
    cells
}

/// The error for cells of mixed commits: each cell with its commits and seeds, and what
/// to do (`--allow-mixed`, or rerun the cell's runs under `out/runs/` with one build).
pub fn mixed_error(out: &Path, cells: &[MixedCell]) -> anyhow::Error {
    let lines: Vec<String> = cells
        .iter()
        .map(|c| {
            let each: Vec<String> = c
                .commits
                .iter()
                .map(|(commit, seeds)| {
                    format!("{} ({})", bus::build_info::short(commit), seed_list(seeds))
                })
                .collect();
            format!(
                "  {} / {}: {}",
                c.env,
                method_name(&c.comm),
                each.join(", ")
            )
        })
        .collect();
    anyhow!(
        "runs built from different commits would be aggregated into one cell:\n{}\n\
         pass --allow-mixed to aggregate them anyway (results.md then lists the commits of \
         each cell), or rerun those runs with one build (delete their folders under {} and \
         run the experiment again)",
        lines.join("\n"),
        out.join("runs").display()
    )
}

fn record_commits(runs: &[RunRecord]) -> Vec<MixedCell> {
    mixed_cells(runs.iter().map(|r| {
        (
            r.env.as_str(),
            r.comm.as_str(),
            r.seed,
            r.build.commit.as_str(),
        )
    }))
}

/// The cells of one environment, methods in [`METHOD_ORDER`] (others after, as seen).
struct EnvTable<'a> {
    env: &'a str,
    cells: Vec<Cell<'a>>,
}

fn tables(runs: &[RunRecord]) -> Vec<EnvTable<'_>> {
    let mut out: Vec<EnvTable> = Vec::new();
    for r in runs {
        let t = match out.iter().position(|t| t.env == r.env) {
            Some(i) => &mut out[i],
            None => {
                out.push(EnvTable {
                    env: &r.env,
                    cells: Vec::new(),
                });
                out.last_mut().expect("just pushed")
            }
        };
        match t.cells.iter_mut().find(|c| c.comm == r.comm) {
            Some(c) => c.runs.push(r),
            None => t.cells.push(Cell {
                comm: &r.comm,
                runs: vec![r],
            }),
        }
    }
    for t in &mut out {
        // Stable: unknown modes keep their first-seen order.
        t.cells
            .sort_by_key(|c| method_rank(c.comm).unwrap_or(usize::MAX));
        for c in &mut t.cells {
            c.runs.sort_by_key(|r| r.seed);
        }
    }
    out
}

/// Mean and spread of one column over seeds.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub(crate) struct Stat {
    mean: Option<f64>,
    std: Option<f64>,
}

/// `format!("{x:.prec$}")` without a minus sign on a value that rounds to zero.
pub(crate) fn fixed(x: f64, prec: usize) -> String {
    let s = format!("{x:.prec$}");
    match s.strip_prefix('-') {
        Some(rest) if rest.bytes().all(|b| b == b'0' || b == b'.') => rest.to_owned(),
        _ => s,
    }
}

impl Stat {
    /// Mean and sample std over `xs` (the std needs two values).
    pub(crate) fn of(xs: &[f64]) -> Self {
        let (mean, std) = mean_std(xs);
        Self { mean, std }
    }
    /// The mean, where there is one.
    pub(crate) fn mean(&self) -> Option<f64> {
        self.mean
    }
    /// `0.81 ± 0.01`, the mean alone with one value, `–` with none.
    pub(crate) fn cell(&self) -> String {
        match (self.mean, self.std) {
            (Some(m), Some(s)) => format!("{} ± {}", fixed(m, 2), fixed(s, 2)),
            (Some(m), None) => fixed(m, 2),
            _ => "–".to_owned(),
        }
    }
}

/// The evaluation tables in Markdown: one table per environment (first-seen order) in
/// the layout of the paper's Tables 1–2, methods as rows in [`METHOD_ORDER`], reward,
/// success rate and episode length as mean ± sample std over seeds (the mean alone with
/// one seed), then the seeds, mean training env steps, mean wall seconds and the commit
/// the runs were built from (each commit with its seeds where they differ). Under a
/// table, a note names the runs that lost actions, agents or messages without a fault
/// plan ([`RunRecord::unexpected_losses`]).
pub fn results_markdown(runs: &[RunRecord]) -> String {
    let mut out = String::from("# Results\n\n");
    out.push_str(
        "Evaluation of the trained policies: for each run the mean over its evaluation \
         episodes, then mean ± sample standard deviation over seeds. Commit: the git commit \
         the runs were built from (dirty: with uncommitted changes; unknown: not recorded).\n",
    );
    out.push_str(&format!(
        "\nSucc. IQM: the interquartile mean of the success rate over seeds with its 95 % \
         stratified-bootstrap confidence interval ({} resamples), after rliable (Agarwal \
         et al., 2021). P(X > Y): the probability that a run of X has a higher success \
         rate than a run of Y (ties count one half), with its 95 % bootstrap interval.\n",
        stats::BOOTSTRAP_SAMPLES
    ));
    let improvements = improvements(runs);
    for t in tables(runs) {
        out.push_str(&format!("\n## {}\n\n", env_heading(t.env)));
        out.push_str(
            "| Algorithm | Rew. | Succ. | Steps | Succ. IQM [95 % CI] | Seeds | Env steps | Wall s | Commit |\n",
        );
        out.push_str("|:---|---:|---:|---:|---:|---:|---:|---:|:---|\n");
        for c in &t.cells {
            let evaluated = c.evaluated().len();
            let seeds = if evaluated == c.runs.len() {
                evaluated.to_string()
            } else {
                format!("{evaluated} of {}", c.runs.len())
            };
            out.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {:.0} | {:.1} | {} |\n",
                method_name(c.comm),
                c.stat(|e| e.mean_reward).cell(),
                c.stat(|e| e.success_rate).cell(),
                c.stat(|e| e.mean_steps).cell(),
                estimate_cell(c.iqm(|e| e.success_rate)),
                seeds,
                c.mean_env_steps(),
                c.mean_wall(),
                c.commit_cell(),
            ));
        }
        let here: Vec<String> = improvements
            .iter()
            .filter(|i| i.env == t.env)
            .map(|i| {
                format!(
                    "P({} > {}) = {}",
                    method_name(&i.x),
                    method_name(&i.y),
                    estimate_cell(Some(i.estimate))
                )
            })
            .collect();
        if !here.is_empty() {
            out.push_str(&format!("\n{}.\n", here.join("; ")));
        }
        out.push_str(&losses_note(&t));
    }
    out
}

/// The note under a table that names its runs with [`RunRecord::unexpected_losses`]
/// (empty when there are none).
fn losses_note(t: &EnvTable<'_>) -> String {
    let runs: Vec<String> = t
        .cells
        .iter()
        .flat_map(|c| c.runs.iter())
        .filter(|r| r.unexpected_losses())
        .map(|r| {
            format!(
                "{} seed {} ({} missed actions, {} absent steps, {} silences received)",
                method_name(&r.comm),
                r.seed,
                r.missed_actions,
                r.absent_steps,
                r.silences_received,
            )
        })
        .collect();
    if runs.is_empty() {
        return String::new();
    }
    format!(
        "\n**Losses without injected faults** (actions, agents or messages lost with no \
         fault plan; look at the run's logs): {}.\n",
        runs.join("; ")
    )
}

/// The runs in table order: environment (first seen), method, seed.
fn ordered(runs: &[RunRecord]) -> Vec<&RunRecord> {
    tables(runs)
        .into_iter()
        .flat_map(|t| t.cells.into_iter().flat_map(|c| c.runs))
        .collect()
}

/// One CSV row per run with every [`RunRecord`] field (the evaluation and the build
/// flattened: `commit`, and `dirty` empty where unknown; the paper's method name after
/// `comm`; the losses summed over agents, and `faults` whether faults were injected), in
/// table order: environment (first seen), method, seed.
pub fn results_csv(runs: &[RunRecord]) -> String {
    let mut w = csv::Writer::from_writer(Vec::new());
    let header = [
        "env",
        "comm",
        "method",
        "seed",
        "run_dir",
        "env_steps",
        "wall_seconds",
        "env_steps_per_sec",
        "episodes",
        "mean_reward",
        "success_rate",
        "mean_steps",
        "commit",
        "dirty",
        "missed_actions",
        "absent_steps",
        "silences_received",
        "faults",
    ];
    // Writing into a Vec cannot fail.
    w.write_record(header).expect("writing to memory");
    for r in ordered(runs) {
        w.write_record([
            r.env.clone(),
            r.comm.clone(),
            method_name(&r.comm).to_owned(),
            r.seed.to_string(),
            r.run_dir.display().to_string(),
            r.env_steps.to_string(),
            r.wall_seconds.to_string(),
            r.env_steps_per_sec.to_string(),
            r.eval.episodes.to_string(),
            r.eval.mean_reward.to_string(),
            r.eval.success_rate.to_string(),
            r.eval.mean_steps.to_string(),
            r.build.commit.clone(),
            r.build.dirty.map(|d| d.to_string()).unwrap_or_default(),
            r.missed_actions.to_string(),
            r.absent_steps.to_string(),
            r.silences_received.to_string(),
            r.faults.to_string(),
        ])
        .expect("writing to memory");
    }
    let bytes = w.into_inner().expect("flushing to memory");
    String::from_utf8(bytes).expect("the csv writer writes the UTF-8 it is given")
}

/// A JSON object whose keys keep the order they are given in.
struct OrderedMap<'a, V>(&'a [(String, V)]);

impl<V: Serialize> Serialize for OrderedMap<'_, V> {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in self.0 {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

#[derive(Serialize)]
struct MethodJson<'a> {
    method: &'a str,
    seeds: usize,
    runs: usize,
    mean_reward: Stat,
    success_rate: Stat,
    mean_steps: Stat,
    success_iqm: Option<Estimate>,
    reward_iqm: Option<Estimate>,
    env_steps: f64,
    wall_seconds: f64,
    commits: Vec<&'a str>,
}

/// The runs and the tables as pretty JSON: `{"commits": [...], "bootstrap_samples", "runs":
/// [...], "tables": {env: {comm: {"method", "seeds", "runs", "mean_reward": {"mean",
/// "std"}, "success_rate", "mean_steps", "success_iqm": {"point", "lo", "hi"},
/// "reward_iqm", "env_steps", "wall_seconds", "commits"}}}, "improvements": [...]}`.
/// `commits` are the distinct commits the runs were built from (in table order; per
/// method in seed order); `seeds` counts the evaluated runs; `std` is null below two
/// seeds, `mean` and the IQMs null without any evaluated run; `improvements` are the
/// [`improvements`]. Keys keep the table order.
pub fn results_json(runs: &[RunRecord]) -> Result<String> {
    let tabs = tables(runs);
    let mut envs: Vec<(String, Vec<(String, MethodJson)>)> = Vec::new();
    for t in &tabs {
        let methods = t
            .cells
            .iter()
            .map(|c| {
                (
                    c.comm.to_owned(),
                    MethodJson {
                        method: method_name(c.comm),
                        seeds: c.evaluated().len(),
                        runs: c.runs.len(),
                        mean_reward: c.stat(|e| e.mean_reward),
                        success_rate: c.stat(|e| e.success_rate),
                        mean_steps: c.stat(|e| e.mean_steps),
                        success_iqm: c.iqm(|e| e.success_rate),
                        reward_iqm: c.iqm(|e| e.mean_reward),
                        env_steps: c.mean_env_steps(),
                        wall_seconds: c.mean_wall(),
                        commits: c.commits(),
                    },
                )
            })
            .collect();
        envs.push((t.env.to_owned(), methods));
    }
    let tables: Vec<(String, OrderedMap<MethodJson>)> = envs
        .iter()
        .map(|(e, m)| (e.clone(), OrderedMap(m)))
        .collect();
    #[derive(Serialize)]
    struct Doc<'a> {
        commits: Vec<&'a str>,
        bootstrap_samples: usize,
        runs: Vec<&'a RunRecord>,
        tables: OrderedMap<'a, OrderedMap<'a, MethodJson<'a>>>,
        improvements: Vec<Improvement>,
    }
    let ordered = ordered(runs);
    let doc = Doc {
        commits: distinct(ordered.iter().map(|r| r.build.commit.as_str())),
        bootstrap_samples: stats::BOOTSTRAP_SAMPLES,
        runs: ordered,
        tables: OrderedMap(&tables),
        improvements: improvements(runs),
    };
    let mut s = serde_json::to_string_pretty(&doc).context("serialising results.json")?;
    s.push('\n');
    Ok(s)
}

// ---------------------------------------------------------------------------------------
// Curves

/// One bin of a training curve.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    /// Centre of the bin, in training env steps (lock-steps × copies).
    pub env_steps: f64,
    /// Share of the bin's training episodes that succeeded.
    pub success_rate: f64,
    /// Mean over the bin's episodes of the mean return over agents.
    pub mean_return: f64,
    /// Training episodes that ended in the bin.
    pub episodes: u64,
}

/// The text of a CSV file without a last row cut short (a killed writer).
fn read_whole_rows(path: &Path, what: &str) -> Result<String> {
    let mut text = std::fs::read_to_string(path)
        .with_context(|| format!("reading {} ({what})", path.display()))?;
    if !text.ends_with('\n') {
        let keep = text.rfind('\n').map_or(0, |i| i + 1);
        if keep < text.len() {
            tracing::debug!(file = %path.display(), "ignoring a last row cut short");
        }
        text.truncate(keep);
    }
    Ok(text)
}

fn column(headers: &csv::StringRecord, name: &str) -> Option<usize> {
    headers.iter().position(|h| h == name)
}

/// Parses a CSV number; an empty field (NaN in the writers) is `None`.
fn num(field: &str) -> Option<f64> {
    if field.is_empty() {
        return None;
    }
    field.parse::<f64>().ok().filter(|v| !v.is_nan())
}

/// A run's training curve from its `episodes.csv`: the training episodes (phase
/// `train`) in `bins` bins of equal width in env steps over the training budget (the
/// `steps` of `config.json`, or further if the run went further), each with its success
/// rate and mean return; empty bins are left out.
///
/// The `step` column of `episodes.csv` is the 0-based lock-step at which the episode
/// ended, so the episode ended after `(step + 1) × copies` env steps (`copies` from
/// `config.json`).
///
/// A compact record ([`crate::records`]) has no `episodes.csv` but the curve already
/// binned in `curve.csv`: then that is returned as it is (its bins, whatever `bins` is).
pub fn training_curve(run_dir: &Path, bins: usize) -> Result<Vec<CurvePoint>> {
    if bins == 0 {
        bail!("a training curve needs at least one bin");
    }
    let path = run_dir.join("episodes.csv");
    let binned = run_dir.join(crate::records::CURVE_FILE);
    if !path.exists() && binned.is_file() {
        return crate::records::read_curve(&binned);
    }
    let cfg = read_config(run_dir)?;
    let text = read_whole_rows(
        &path,
        "the env server writes it during training; rerun the cell if it is missing",
    )?;
    let mut rd = csv::Reader::from_reader(text.as_bytes());
    let headers = rd
        .headers()
        .with_context(|| format!("parsing the header of {}", path.display()))?
        .clone();
    let (Some(c_step), Some(c_phase), Some(c_success), Some(c_return)) = (
        column(&headers, "step"),
        column(&headers, "phase"),
        column(&headers, "success"),
        column(&headers, "mean_return"),
    ) else {
        bail!(
            "{} is not an env server episodes.csv: it lacks one of the columns step, phase, \
             success, mean_return",
            path.display()
        );
    };
    let copies = cfg.copies.max(1) as f64;
    let mut eps: Vec<(f64, f64, f64)> = Vec::new();
    for (i, rec) in rd.records().enumerate() {
        let rec = rec.with_context(|| format!("parsing {}", path.display()))?;
        if rec.get(c_phase) != Some("train") {
            continue;
        }
        let bad = || {
            anyhow!(
                "{} row {}: expected numbers in step, success and mean_return",
                path.display(),
                i + 2
            )
        };
        let step = rec.get(c_step).and_then(num).ok_or_else(bad)?;
        let success = rec.get(c_success).and_then(num).ok_or_else(bad)?;
        let ret = rec.get(c_return).and_then(num).ok_or_else(bad)?;
        eps.push(((step + 1.0) * copies, success, ret));
    }
    let hi = eps
        .iter()
        .map(|e| e.0)
        .fold(cfg.steps as f64, f64::max)
        .max(1.0);
    let width = hi / bins as f64;
    let mut acc = vec![(0u64, 0.0f64, 0.0f64); bins];
    for &(x, s, r) in &eps {
        let i = ((x / width).ceil() as usize)
            .saturating_sub(1)
            .min(bins - 1);
        acc[i].0 += 1;
        acc[i].1 += s;
        acc[i].2 += r;
    }
    Ok(acc
        .iter()
        .enumerate()
        .filter(|(_, a)| a.0 > 0)
        .map(|(i, &(n, s, r))| CurvePoint {
            env_steps: (i as f64 + 0.5) * width,
            success_rate: s / n as f64,
            mean_return: r / n as f64,
            episodes: n,
        })
        .collect())
}

/// A point of a curve averaged over seeds (or agents).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BandPoint {
    /// Grid position.
    pub x: f64,
    /// Mean over the curves that cover `x`.
    pub mean: f64,
    /// Sample standard deviation over them (0 for one curve).
    pub std: f64,
    /// How many curves cover `x`.
    pub n: usize,
}

/// Mean ± sample std of several curves on a common grid of `grid` evenly spaced points
/// from the smallest first x to the largest last x. Each curve is linearly interpolated
/// where it is defined (between its own first and last x, never extrapolated); grid
/// points no curve covers are left out. Points with a non-finite coordinate are ignored.
pub fn mean_band(curves: &[Vec<(f64, f64)>], grid: usize) -> Vec<BandPoint> {
    let curves: Vec<Vec<(f64, f64)>> = curves
        .iter()
        .map(|c| {
            let mut c: Vec<(f64, f64)> = c
                .iter()
                .copied()
                .filter(|p| p.0.is_finite() && p.1.is_finite())
                .collect();
            c.sort_by(|a, b| a.0.total_cmp(&b.0));
            c
        })
        .filter(|c| !c.is_empty())
        .collect();
    if curves.is_empty() || grid == 0 {
        return Vec::new();
    }
    let lo = curves.iter().map(|c| c[0].0).fold(f64::INFINITY, f64::min);
    let hi = curves
        .iter()
        .map(|c| c[c.len() - 1].0)
        .fold(f64::NEG_INFINITY, f64::max);
    let xs: Vec<f64> = if grid == 1 || hi <= lo {
        vec![lo]
    } else {
        (0..grid)
            .map(|i| lo + (hi - lo) * i as f64 / (grid - 1) as f64)
            .collect()
    };
    let mut out = Vec::with_capacity(xs.len());
    for x in xs {
        let ys: Vec<f64> = curves.iter().filter_map(|c| interpolate(c, x)).collect();
        if let (Some(mean), std) = mean_std(&ys) {
            out.push(BandPoint {
                x,
                mean,
                std: std.unwrap_or(0.0),
                n: ys.len(),
            });
        }
    }
    out
}

/// `c` (sorted by x) at `x`, linear between neighbours; `None` outside its range.
fn interpolate(c: &[(f64, f64)], x: f64) -> Option<f64> {
    let (first, last) = (c.first()?, c.last()?);
    if x < first.0 || x > last.0 {
        return None;
    }
    let i = c.partition_point(|p| p.0 < x);
    let b = c[i.min(c.len() - 1)];
    if b.0 == x || i == 0 {
        return Some(b.1);
    }
    let a = c[i - 1];
    let t = (x - a.0) / (b.0 - a.0);
    Some(a.1 + t * (b.1 - a.1))
}

// ---------------------------------------------------------------------------------------
// Agent metrics

/// One agent's communication metrics over training, each as `(global_step, value)`;
/// `global_step` is the env steps this agent acted in during training (lock-steps ×
/// copies), the same unit as the env steps of [`CurvePoint`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct AgentMetrics {
    /// Agent id (from the `agent-<k>` folder).
    pub agent: usize,
    /// `comm/message_entropy`: entropy (bits) of the indices sent in each rollout.
    pub message_entropy: Vec<(f64, f64)>,
    /// `comm/index_churn`: share of the probe set whose index changed at each update.
    pub index_churn: Vec<(f64, f64)>,
    /// Bytes this agent published on the discrete topic per env step, per update
    /// interval (from the cumulative `comm/bytes_msg`).
    pub bytes_msg_per_step: Vec<(f64, f64)>,
    /// The same on the latent topic (from the cumulative `comm/bytes_latent`).
    pub bytes_latent_per_step: Vec<(f64, f64)>,
}

/// Every agent's [`AgentMetrics`] of a run, from `agent-<k>/metrics.csv` (sorted by k;
/// agents without the file are left out). A column the file lacks gives an empty
/// series; empty fields (NaN) are skipped.
///
/// `comm/bytes_msg` and `comm/bytes_latent` are cumulative counters (header included)
/// since the agent process started, so the rate over an update interval is
/// Δbytes / Δglobal_step. A counter that went down (a resumed process starts again at
/// 0) counts from 0; an interval whose `global_step` did not grow is skipped.
pub fn agent_metrics(run_dir: &Path) -> Result<Vec<AgentMetrics>> {
    let mut agents: Vec<(usize, PathBuf)> = Vec::new();
    let rd = std::fs::read_dir(run_dir)
        .with_context(|| format!("listing {} (a run folder)", run_dir.display()))?;
    for e in rd {
        let e = e.with_context(|| format!("listing {}", run_dir.display()))?;
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(k) = name.strip_prefix("agent-").and_then(|k| k.parse().ok()) else {
            continue;
        };
        let path = e.path().join("metrics.csv");
        if path.is_file() {
            agents.push((k, path));
        }
    }
    agents.sort();
    agents
        .into_iter()
        .map(|(k, path)| read_metrics(k, &path))
        .collect()
}

fn read_metrics(agent: usize, path: &Path) -> Result<AgentMetrics> {
    let text = read_whole_rows(path, "the agent writes it after each PPO update")?;
    let mut rd = csv::Reader::from_reader(text.as_bytes());
    let headers = rd
        .headers()
        .with_context(|| format!("parsing the header of {}", path.display()))?
        .clone();
    let c_step = column(&headers, "global_step").ok_or_else(|| {
        anyhow!(
            "{} is not an agent metrics.csv: it has no global_step column",
            path.display()
        )
    })?;
    let c_entropy = column(&headers, "comm/message_entropy");
    let c_churn = column(&headers, "comm/index_churn");
    let c_msg = column(&headers, "comm/bytes_msg");
    let c_latent = column(&headers, "comm/bytes_latent");
    let mut m = AgentMetrics {
        agent,
        ..Default::default()
    };
    let mut prev_step = 0.0;
    let mut prev_bytes = [0.0f64; 2];
    for rec in rd.records() {
        let rec = rec.with_context(|| format!("parsing {}", path.display()))?;
        let get = |c: Option<usize>| c.and_then(|c| rec.get(c)).and_then(num);
        let Some(step) = get(Some(c_step)) else {
            continue;
        };
        if let Some(v) = get(c_entropy) {
            m.message_entropy.push((step, v));
        }
        if let Some(v) = get(c_churn) {
            m.index_churn.push((step, v));
        }
        let dstep = step - prev_step;
        for (i, (c, series)) in [
            (c_msg, &mut m.bytes_msg_per_step),
            (c_latent, &mut m.bytes_latent_per_step),
        ]
        .into_iter()
        .enumerate()
        {
            let Some(b) = get(c) else { continue };
            let db = if b >= prev_bytes[i] {
                b - prev_bytes[i]
            } else {
                b
            };
            prev_bytes[i] = b;
            if dstep > 0.0 {
                series.push((step, db / dstep));
            }
        }
        prev_step = step;
    }
    Ok(m)
}

// ---------------------------------------------------------------------------------------
// Figures

const FONT: &str = "sans-serif";
/// DejaVu Sans (Bitstream Vera license, `assets/DejaVuSans-LICENSE.txt`).
static FONT_BYTES: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

fn ensure_font() -> Result<()> {
    static REGISTERED: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES)
                .map_err(|_| "the embedded DejaVu Sans font does not parse".to_owned())
        })
        .clone()
        .map_err(|e| anyhow!(e))
}

/// A method's colour, the same in every figure.
fn method_color(method: &str, fallback: usize) -> RGBColor {
    const BY_RANK: [RGBColor; 6] = [
        RGBColor(127, 127, 127), // NoComm: grey
        RGBColor(31, 119, 180),  // LatentComm: blue
        RGBColor(214, 39, 40),   // ClusterComm: red
        RGBColor(255, 127, 14),  // ClusterComm (Spher.): orange
        RGBColor(44, 160, 44),   // CentroidComm: green
        RGBColor(140, 86, 75),   // Random: brown
    ];
    const OTHERS: [RGBColor; 4] = [
        RGBColor(148, 103, 189),
        RGBColor(227, 119, 194),
        RGBColor(188, 189, 34),
        RGBColor(23, 190, 207),
    ];
    match method_rank(method) {
        Some(r) => BY_RANK[r],
        None => OTHERS[fallback % OTHERS.len()],
    }
}

/// `1500000` → `1.5M`, `400000` → `400k`.
fn fmt_steps(x: f64) -> String {
    let trim = |s: String| {
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_owned()
        } else {
            s
        }
    };
    let a = x.abs();
    if a >= 1e6 {
        format!("{}M", trim(format!("{:.2}", x / 1e6)))
    } else if a >= 1e3 {
        format!("{}k", trim(format!("{:.1}", x / 1e3)))
    } else {
        format!("{x:.0}")
    }
}

struct Line {
    label: String,
    color: RGBColor,
    band: Vec<BandPoint>,
}

struct Panel {
    caption: String,
    y_desc: String,
    /// Fixed y range, or fitted to the data.
    y_range: Option<(f64, f64)>,
    /// A fitted range starts at 0 (non-negative quantities: bytes, bits, shares).
    from_zero: bool,
    lines: Vec<Line>,
    legend: bool,
}

fn y_range(p: &Panel) -> (f64, f64) {
    if let Some(r) = p.y_range {
        return r;
    }
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for l in &p.lines {
        for b in &l.band {
            lo = lo.min(b.mean - b.std);
            hi = hi.max(b.mean + b.std);
        }
    }
    if !lo.is_finite() || !hi.is_finite() {
        return (0.0, 1.0);
    }
    if p.from_zero {
        return (0.0, hi.max(1e-9) * 1.08);
    }
    if hi - lo < 1e-9 {
        return (lo - 1.0, hi + 1.0);
    }
    let pad = (hi - lo) * 0.05;
    (lo - pad, hi + pad)
}

/// The corner of a panel with the fewest curve points (bands included) under it: the
/// legend goes there. Lower right first on ties (learning curves rise).
fn legend_corner(panel: &Panel, x_hi: f64, (y0, y1): (f64, f64)) -> SeriesLabelPosition {
    let corners = [
        (SeriesLabelPosition::LowerRight, true, false),
        (SeriesLabelPosition::UpperRight, true, true),
        (SeriesLabelPosition::LowerLeft, false, false),
        (SeriesLabelPosition::UpperLeft, false, true),
    ];
    let span = (y1 - y0).max(1e-12);
    let count = |right: bool, upper: bool| {
        let in_x = |x: f64| {
            if right {
                x >= 0.6 * x_hi
            } else {
                x <= 0.4 * x_hi
            }
        };
        let in_y = |y: f64| {
            let t = (y - y0) / span;
            let rows = 0.12 * panel.lines.len() as f64 + 0.05;
            if upper {
                t >= 1.0 - rows
            } else {
                t <= rows
            }
        };
        panel
            .lines
            .iter()
            .flat_map(|l| l.band.iter())
            .filter(|b| in_x(b.x) && (in_y(b.mean) || in_y(b.mean + b.std) || in_y(b.mean - b.std)))
            .count()
    };
    corners
        .into_iter()
        .min_by_key(|&(_, right, upper)| count(right, upper))
        .map(|c| c.0)
        .expect("four corners")
}

fn draw_err<E: std::error::Error + Send + Sync>(e: DrawingAreaErrorKind<E>) -> anyhow::Error {
    anyhow!("drawing the figure: {e}")
}

fn draw_figure<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    panels: &[Panel],
    cols: usize,
) -> Result<()> {
    root.fill(&WHITE).map_err(draw_err)?;
    // Room above the title: the embedded font's ascent is not counted by `titled`.
    let body = root
        .margin(14, 0, 0, 0)
        .titled(title, (FONT, 40))
        .map_err(draw_err)?;
    let cols = cols.clamp(1, panels.len().max(1));
    let rows = panels.len().div_ceil(cols).max(1);
    let areas = body.split_evenly((rows, cols));
    let x_hi = panels
        .iter()
        .flat_map(|p| p.lines.iter().flat_map(|l| l.band.iter().map(|b| b.x)))
        .fold(0.0f64, f64::max)
        .max(1.0);
    for (panel, area) in panels.iter().zip(areas.iter()) {
        let (y0, y1) = y_range(panel);
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.caption, (FONT, 30))
            .margin(20)
            .x_label_area_size(70)
            .y_label_area_size(95)
            .build_cartesian_2d(0.0..x_hi, y0..y1)
            .map_err(draw_err)?;
        let x_fmt = |x: &f64| fmt_steps(*x);
        let y_fmt = |y: &f64| {
            let span = y1 - y0;
            let prec = if span >= 20.0 {
                0
            } else if span >= 2.0 {
                1
            } else if span >= 0.05 {
                2
            } else {
                4
            };
            fixed(*y, prec)
        };
        chart
            .configure_mesh()
            .x_desc("env steps")
            .y_desc(panel.y_desc.as_str())
            .x_labels(8)
            .y_labels(8)
            .x_label_formatter(&x_fmt)
            .y_label_formatter(&y_fmt)
            .label_style((FONT, 22))
            .axis_desc_style((FONT, 26))
            .max_light_lines(2)
            .light_line_style(RGBColor(238, 238, 238))
            .bold_line_style(RGBColor(200, 200, 200))
            .draw()
            .map_err(draw_err)?;
        // Bands first, so that every line stays on top of every band.
        for l in &panel.lines {
            if l.band.len() < 2 || l.band.iter().all(|b| b.std == 0.0) {
                continue;
            }
            let clamp = |y: f64| y.clamp(y0, y1);
            let mut pts: Vec<(f64, f64)> = l
                .band
                .iter()
                .map(|b| (b.x, clamp(b.mean + b.std)))
                .collect();
            pts.extend(l.band.iter().rev().map(|b| (b.x, clamp(b.mean - b.std))));
            chart
                .draw_series(std::iter::once(Polygon::new(
                    pts,
                    l.color.mix(0.18).filled(),
                )))
                .map_err(draw_err)?;
        }
        for l in &panel.lines {
            let color = l.color;
            let style = color.stroke_width(3);
            let s = if l.band.len() == 1 {
                let b = l.band[0];
                chart
                    .draw_series(std::iter::once(Circle::new(
                        (b.x, b.mean),
                        5,
                        color.filled(),
                    )))
                    .map_err(draw_err)?
            } else {
                chart
                    .draw_series(LineSeries::new(l.band.iter().map(|b| (b.x, b.mean)), style))
                    .map_err(draw_err)?
            };
            s.label(l.label.as_str()).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 30, y)], color.stroke_width(4))
            });
        }
        if panel.legend && !panel.lines.is_empty() {
            chart
                .configure_series_labels()
                .position(legend_corner(panel, x_hi, (y0, y1)))
                .margin(15)
                .legend_area_size(40)
                .label_font((FONT, 22))
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(120, 120, 120))
                .draw()
                .map_err(draw_err)?;
        }
    }
    root.present().map_err(draw_err)?;
    Ok(())
}

/// Writes `bytes` to `path` atomically (temp file, fsync, rename).
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    runfiles::write_atomic(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// `a/b.png` → `a/b.tmp.png` (the bitmap backend picks the format from the extension).
fn tmp_path(path: &Path) -> PathBuf {
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let name = match path.extension() {
        Some(ext) => format!("{stem}.tmp.{}", ext.to_string_lossy()),
        None => format!("{stem}.tmp"),
    };
    path.with_file_name(name)
}

/// Something drawn into a PNG and an SVG by [`render_figure`].
trait Figure {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<()>;
}

/// Panels side by side under a title ([`draw_figure`]).
struct Panels<'a> {
    title: &'a str,
    panels: &'a [Panel],
    cols: usize,
}

impl Figure for Panels<'_> {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<()> {
        draw_figure(root, self.title, self.panels, self.cols)
    }
}

fn render(
    title: &str,
    panels: &[Panel],
    cols: usize,
    size: (u32, u32),
    png: &Path,
    svg: &Path,
) -> Result<()> {
    render_figure(
        &Panels {
            title,
            panels,
            cols,
        },
        size,
        png,
        svg,
    )
}

/// Draws `fig` into `png` and `svg` (each written atomically; the folders are created).
fn render_figure(fig: &impl Figure, size: (u32, u32), png: &Path, svg: &Path) -> Result<()> {
    ensure_font()?;
    for p in [png, svg] {
        if let Some(dir) = p.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        }
    }
    let tmp = tmp_path(png);
    let drawn = fig
        .draw(BitMapBackend::new(&tmp, size).into_drawing_area())
        .and_then(|()| {
            std::fs::rename(&tmp, png).with_context(|| format!("writing {}", png.display()))
        });
    if let Err(e) = drawn {
        let _ = std::fs::remove_file(&tmp);
        return Err(e.context(format!("drawing {}", png.display())));
    }
    let mut text = String::new();
    fig.draw(SVGBackend::with_string(&mut text, size).into_drawing_area())
        .with_context(|| format!("drawing {}", svg.display()))?;
    write_atomic(svg, text.as_bytes())
}

/// The probability-of-improvement figure: one row per [`Improvement`], its point estimate
/// and 95 % interval on a 0–1 axis, with the no-difference line at 0.5.
struct ImprovementFigure<'a>(&'a [Improvement]);

impl ImprovementFigure<'_> {
    fn label(i: &Improvement) -> String {
        format!(
            "{}: P({} > {})",
            env_heading(&i.env),
            method_name(&i.x),
            method_name(&i.y)
        )
    }
}

impl Figure for ImprovementFigure<'_> {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<()> {
        let items = self.0;
        root.fill(&WHITE).map_err(draw_err)?;
        let n = items.len().max(1) as f64;
        let mut chart = ChartBuilder::on(&root)
            .margin(24)
            .caption(
                format!(
                    "Probability of improvement on success rate (95 % bootstrap CI, {} resamples)",
                    stats::BOOTSTRAP_SAMPLES
                ),
                (FONT, 26),
            )
            .x_label_area_size(50)
            .y_label_area_size(520)
            .build_cartesian_2d(0.0f64..1.0f64, -0.5f64..(n - 0.5))
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .disable_y_mesh()
            .x_desc("P(X > Y)")
            .y_labels(items.len().max(1))
            .y_label_formatter(&|y: &f64| {
                let k = y.round();
                if (y - k).abs() > 1e-6 || k < 0.0 {
                    return String::new();
                }
                // Rows from the top: the first item is drawn highest.
                let idx = items.len().checked_sub(1 + k as usize);
                idx.and_then(|i| items.get(i))
                    .map(Self::label)
                    .unwrap_or_default()
            })
            .label_style((FONT, 18))
            .axis_desc_style((FONT, 20))
            .draw()
            .map_err(draw_err)?;
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(0.5, -0.5), (0.5, n - 0.5)],
                BLACK.mix(0.5).stroke_width(2),
            )))
            .map_err(draw_err)?;
        let row = |i: usize| (items.len() - 1 - i) as f64;
        let color = |i: &Improvement| method_color(&i.y, 0);
        chart
            .draw_series(items.iter().enumerate().map(|(k, i)| {
                let y = row(k);
                Rectangle::new(
                    [
                        (i.estimate.lo, y - 0.25),
                        (i.estimate.hi.max(i.estimate.lo + 0.004), y + 0.25),
                    ],
                    color(i).mix(0.35).filled(),
                )
            }))
            .map_err(draw_err)?;
        chart
            .draw_series(
                items
                    .iter()
                    .enumerate()
                    .map(|(k, i)| Circle::new((i.estimate.point, row(k)), 7, color(i).filled())),
            )
            .map_err(draw_err)?;
        root.present().map_err(draw_err)?;
        Ok(())
    }
}

/// Draws [`improvements`] as one figure (rows top to bottom in the given order), PNG and
/// SVG; fails when there is nothing to compare.
pub fn plot_improvement(items: &[Improvement], png: &Path, svg: &Path) -> Result<()> {
    if items.is_empty() {
        bail!("no environment has both sides of a comparison to plot");
    }
    let height = 160 + 60 * items.len() as u32;
    render_figure(&ImprovementFigure(items), (1500, height), png, svg)
}

/// Draws the training curves of one environment: success rate (left, with the legend)
/// and mean return (right) against training env steps, one line per method (the
/// paper's names via [`method_name`], with the number of seeds) = the mean over its seeds on a common grid
/// ([`mean_band`]), with a shaded ± std band. Writes a 1600×800 PNG and an SVG (each
/// atomically). Fails when no method has a single point.
pub fn plot_curves(
    title: &str,
    series: &[(String, Vec<Vec<CurvePoint>>)],
    png: &Path,
    svg: &Path,
) -> Result<()> {
    let band = |f: fn(&CurvePoint) -> f64| -> Vec<Line> {
        series
            .iter()
            .enumerate()
            .map(|(i, (method, seeds))| {
                let curves: Vec<Vec<(f64, f64)>> = seeds
                    .iter()
                    .map(|c| c.iter().map(|p| (p.env_steps, f(p))).collect())
                    .collect();
                let n = seeds.iter().filter(|c| !c.is_empty()).count();
                Line {
                    label: format!(
                        "{} ({n} seed{})",
                        method_name(method),
                        if n == 1 { "" } else { "s" }
                    ),
                    color: method_color(method, i),
                    band: mean_band(&curves, GRID_POINTS),
                }
            })
            .filter(|l| !l.band.is_empty())
            .collect()
    };
    let success = band(|p| p.success_rate);
    if success.is_empty() {
        bail!("nothing to plot for {title}: no run has a training episode");
    }
    let panels = [
        Panel {
            caption: "success rate (mean ± std over seeds)".into(),
            y_desc: "success rate".into(),
            y_range: Some((-0.02, 1.02)),
            from_zero: false,
            lines: success,
            legend: true,
        },
        Panel {
            caption: "return (mean over agents; mean ± std over seeds)".into(),
            y_desc: "mean return".into(),
            y_range: None,
            from_zero: false,
            lines: band(|p| p.mean_return),
            legend: false,
        },
    ];
    render(title, &panels, 2, (1600, 800), png, svg)
}

/// Draws the communication metrics of one environment from the agents' `metrics.csv`,
/// one line per method = the mean over all its agents and seeds on a common grid, with
/// a ± std band (say so in `title`; [`write_all`] does): message entropy (bits), index churn, and bytes per agent per env step
/// on the discrete and on the latent topic. A panel without data (e.g. every method
/// NoComm) is left out, and so is a method whose bytes on a topic are all zero (it does
/// not use that topic). Writes a PNG and an SVG; fails when no panel has data.
pub fn plot_metrics(
    title: &str,
    series: &[(String, Vec<AgentMetrics>)],
    png: &Path,
    svg: &Path,
) -> Result<()> {
    let panels = metric_panels(series);
    if panels.is_empty() {
        bail!("nothing to plot for {title}: no agent metrics with communication data");
    }
    let size = if panels.len() > 2 {
        (1600, 1100)
    } else {
        (1600, 650)
    };
    render(title, &panels, 2, size, png, svg)
}

fn metric_panels(series: &[(String, Vec<AgentMetrics>)]) -> Vec<Panel> {
    type Pick = fn(&AgentMetrics) -> &Vec<(f64, f64)>;
    let specs: [(&str, &str, Pick, bool); 4] = [
        (
            "message entropy (bits)",
            "bits",
            |m| &m.message_entropy,
            false,
        ),
        (
            "index churn (share of probe set)",
            "share",
            |m| &m.index_churn,
            false,
        ),
        (
            "bytes per agent per env step: discrete topic",
            "bytes / env step",
            |m| &m.bytes_msg_per_step,
            true,
        ),
        (
            "bytes per agent per env step: latent topic",
            "bytes / env step",
            |m| &m.bytes_latent_per_step,
            true,
        ),
    ];
    let mut panels = Vec::new();
    for (caption, y_desc, pick, skip_zero) in specs {
        let lines: Vec<Line> = series
            .iter()
            .enumerate()
            .filter_map(|(i, (method, agents))| {
                let curves: Vec<Vec<(f64, f64)>> = agents.iter().map(|a| pick(a).clone()).collect();
                if skip_zero && curves.iter().flatten().all(|p| p.1 == 0.0) {
                    return None;
                }
                let band = mean_band(&curves, GRID_POINTS);
                (!band.is_empty()).then(|| Line {
                    label: method_name(method).to_owned(),
                    color: method_color(method, i),
                    band,
                })
            })
            .collect();
        if !lines.is_empty() {
            panels.push(Panel {
                caption: caption.to_owned(),
                y_desc: y_desc.into(),
                y_range: None,
                from_zero: true,
                lines,
                legend: true,
            });
        }
    }
    panels
}

/// Writes the whole report of an experiment into `out`: `results.md`, `results.csv`,
/// `results.json` (atomically), and per environment `curves-<env-dir>.png/.svg`
/// ([`plot_curves`]) and `metrics-<env-dir>.png/.svg` ([`plot_metrics`]). Returns the
/// paths written.
///
/// A cell whose runs were built from different commits ([`mixed_cells`]) is an error
/// ([`mixed_error`]) before anything is written, unless `allow_mixed`.
///
/// The tables always cover every run. A run whose `episodes.csv` or `metrics.csv`
/// is missing or unreadable is left out of the figures with a warning naming the file;
/// an environment without any curve (or metrics) data gets no such figure.
pub fn write_all(out: &Path, runs: &[RunRecord], allow_mixed: bool) -> Result<Vec<PathBuf>> {
    let mixed = record_commits(runs);
    if !mixed.is_empty() && !allow_mixed {
        return Err(mixed_error(out, &mixed));
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut written = Vec::new();
    let md = out.join("results.md");
    write_atomic(&md, results_markdown(runs).as_bytes())?;
    written.push(md);
    let csv_path = out.join("results.csv");
    write_atomic(&csv_path, results_csv(runs).as_bytes())?;
    written.push(csv_path);
    let json = out.join("results.json");
    write_atomic(&json, results_json(runs)?.as_bytes())?;
    written.push(json);

    let pairs = improvements(runs);
    if !pairs.is_empty() {
        let png = out.join("improvement.png");
        let svg = out.join("improvement.svg");
        plot_improvement(&pairs, &png, &svg)?;
        written.extend([png, svg]);
    }
    for t in tables(runs) {
        let dir = env_dir(t.env);
        let heading = env_heading(t.env);
        let mut curves: Vec<(String, Vec<Vec<CurvePoint>>)> = Vec::new();
        let mut metrics: Vec<(String, Vec<AgentMetrics>)> = Vec::new();
        for c in &t.cells {
            let mut seeds = Vec::new();
            let mut agents = Vec::new();
            for r in &c.runs {
                if !r.run_dir.join("episodes.csv").is_file()
                    && !r.run_dir.join(crate::records::CURVE_FILE).is_file()
                {
                    tracing::warn!(run = %r.run_dir.display(), "no episodes.csv; left out of the curves");
                } else {
                    match training_curve(&r.run_dir, CURVE_BINS) {
                        Ok(p) if !p.is_empty() => seeds.push(p),
                        Ok(_) => {}
                        Err(e) => {
                            tracing::warn!(error = format!("{e:#}"), "left out of the curves")
                        }
                    }
                }
                match agent_metrics(&r.run_dir) {
                    Ok(m) => agents.extend(m),
                    Err(e) => {
                        tracing::warn!(error = format!("{e:#}"), "left out of the metrics figure")
                    }
                }
            }
            if !seeds.is_empty() {
                curves.push((c.comm.to_owned(), seeds));
            }
            if !agents.is_empty() {
                metrics.push((c.comm.to_owned(), agents));
            }
        }
        if !curves.is_empty() {
            let png = out.join(format!("curves-{dir}.png"));
            let svg = out.join(format!("curves-{dir}.svg"));
            plot_curves(&format!("{heading}: training"), &curves, &png, &svg)?;
            written.extend([png, svg]);
        }
        if !metric_panels(&metrics).is_empty() {
            let png = out.join(format!("metrics-{dir}.png"));
            let svg = out.join(format!("metrics-{dir}.svg"));
            plot_metrics(
                &format!("{heading}: communication (mean ± std over agents and seeds)"),
                &metrics,
                &png,
                &svg,
            )?;
            written.extend([png, svg]);
        }
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ev(episodes: u64, mean_reward: f64, success_rate: f64, mean_steps: f64) -> EpisodeSummary {
        EpisodeSummary {
            episodes,
            mean_reward,
            success_rate,
            mean_steps,
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn rec(
        env: &str,
        comm: &str,
        seed: u64,
        dir: &str,
        env_steps: u64,
        wall_seconds: f64,
        env_steps_per_sec: f64,
        eval: EpisodeSummary,
    ) -> RunRecord {
        RunRecord {
            env: env.into(),
            comm: comm.into(),
            seed,
            run_dir: dir.into(),
            env_steps,
            wall_seconds,
            env_steps_per_sec,
            eval,
            build: BuildInfo::default(),
            missed_actions: 0,
            absent_steps: 0,
            silences_received: 0,
            faults: false,
        }
    }

    /// Three ClosedRooms seeds of ClusterComm given out of order (values chosen so that
    /// mean and sample std are exact in binary) and an unevaluated Bottleneck run.
    fn small_set() -> Vec<RunRecord> {
        vec![
            rec(
                "closedrooms",
                "cluster",
                2,
                "/o/c,2",
                50000,
                12.0,
                5000.0,
                ev(1000, 0.75, 1.0, 4.0),
            ),
            rec(
                "closedrooms",
                "cluster",
                0,
                "/o/c/0",
                50000,
                10.0,
                5000.0,
                ev(1000, 0.25, 0.5, 2.0),
            ),
            rec(
                "bottleneck:3",
                "random",
                0,
                "/o/b/0",
                1500000,
                100.0,
                15000.0,
                ev(0, 0.0, 0.0, 0.0),
            ),
            rec(
                "closedrooms",
                "cluster",
                1,
                "/o/c/1",
                50000,
                8.0,
                5000.0,
                ev(1000, 0.5, 0.75, 3.0),
            ),
        ]
    }

    #[test]
    fn names_labels_and_folders() {
        assert_eq!(
            METHOD_ORDER.map(method_name),
            [
                "NoComm",
                "LatentComm",
                "ClusterComm",
                "ClusterComm (Spher.)",
                "CentroidComm",
                "Random"
            ]
        );
        assert_eq!(method_name("other"), "other");
        assert_eq!(env_label("bottleneck", 3), "bottleneck:3");
        assert_eq!(env_label("ClosedRooms", 2), "closedrooms");
        assert_eq!(env_dir("bottleneck:3"), "bottleneck-3");
        assert_eq!(env_dir("a b/c"), "a_b_c");
        assert_eq!(env_label_from_dir("bottleneck-4"), "bottleneck:4");
        assert_eq!(env_label_from_dir("redbluedoors"), "redbluedoors");
        assert_eq!(env_heading("bottleneck:3"), "Bottleneck, 3 agents");
        assert_eq!(env_heading("lbf"), "Level-based Foraging");
        assert_eq!(env_heading("closedrooms"), "ClosedRooms");
        assert_eq!(fmt_steps(1_500_000.0), "1.5M");
        assert_eq!(fmt_steps(400_000.0), "400k");
        assert_eq!(fmt_steps(2_500.0), "2.5k");
        assert_eq!(fmt_steps(0.0), "0");
        assert_eq!(fixed(-0.001, 2), "0.00");
        assert_eq!(fixed(-0.006, 2), "-0.01");
        assert_eq!(fixed(0.126, 1), "0.1");
    }

    #[test]
    fn markdown_has_one_table_per_env_in_the_papers_layout() {
        let runs = vec![
            rec(
                "closedrooms",
                "cluster",
                1,
                "/r/1",
                50000,
                8.0,
                6250.0,
                ev(1000, 0.82, 0.99, 3.05),
            ),
            rec(
                "bottleneck:3",
                "random",
                0,
                "/r/2",
                1500000,
                100.0,
                15000.0,
                ev(0, 0.0, 0.0, 0.0),
            ),
            rec(
                "closedrooms",
                "none",
                0,
                "/r/3",
                50000,
                7.5,
                6666.0,
                ev(1000, 0.40, 0.49, 2.60),
            ),
            rec(
                "closedrooms",
                "cluster",
                0,
                "/r/4",
                50000,
                10.0,
                5000.0,
                ev(1000, 0.80, 0.97, 3.15),
            ),
            rec(
                "bottleneck:3",
                "latent",
                0,
                "/r/5",
                1500000,
                200.0,
                7500.0,
                ev(1000, 0.6, 0.98, 12.07),
            ),
            rec(
                "closedrooms",
                "fancy",
                0,
                "/r/6",
                50000,
                1.0,
                50000.0,
                ev(10, 0.5, 0.5, 5.0),
            ),
            rec(
                "bottleneck:3",
                "random",
                1,
                "/r/7",
                1500000,
                300.0,
                5000.0,
                ev(1000, -0.76, 0.0, 26.83),
            ),
        ];
        let expected = "# Results\n\
\n\
Evaluation of the trained policies: for each run the mean over its evaluation episodes, then mean ± sample standard deviation over seeds. Commit: the git commit the runs were built from (dirty: with uncommitted changes; unknown: not recorded).\n\
\n\
Succ. IQM: the interquartile mean of the success rate over seeds with its 95 % stratified-bootstrap confidence interval (2000 resamples), after rliable (Agarwal et al., 2021). P(X > Y): the probability that a run of X has a higher success rate than a run of Y (ties count one half), with its 95 % bootstrap interval.\n\
\n\
## ClosedRooms\n\
\n\
| Algorithm | Rew. | Succ. | Steps | Succ. IQM [95 % CI] | Seeds | Env steps | Wall s | Commit |\n\
|:---|---:|---:|---:|---:|---:|---:|---:|:---|\n\
| NoComm | 0.40 | 0.49 | 2.60 | 0.49 [0.49, 0.49] | 1 | 50000 | 7.5 | unknown |\n\
| ClusterComm | 0.81 ± 0.01 | 0.98 ± 0.01 | 3.10 ± 0.07 | 0.98 [0.97, 0.99] | 2 | 50000 | 9.0 | unknown |\n\
| fancy | 0.50 | 0.50 | 5.00 | 0.50 [0.50, 0.50] | 1 | 50000 | 1.0 | unknown |\n\
\n\
P(ClusterComm > NoComm) = 1.00 [1.00, 1.00].\n\
\n\
## Bottleneck, 3 agents\n\
\n\
| Algorithm | Rew. | Succ. | Steps | Succ. IQM [95 % CI] | Seeds | Env steps | Wall s | Commit |\n\
|:---|---:|---:|---:|---:|---:|---:|---:|:---|\n\
| LatentComm | 0.60 | 0.98 | 12.07 | 0.98 [0.98, 0.98] | 1 | 1500000 | 200.0 | unknown |\n\
| Random | -0.76 | 0.00 | 26.83 | 0.00 [0.00, 0.00] | 1 of 2 | 1500000 | 200.0 | unknown |\n";
        assert_eq!(results_markdown(&runs), expected);
        // Deterministic whatever the input order within a cell.
        let mut shuffled = runs.clone();
        shuffled.swap(0, 3);
        assert_eq!(results_markdown(&shuffled), expected);
    }

    #[test]
    fn csv_has_every_field_in_table_order() {
        assert_eq!(
            results_csv(&small_set()),
            "env,comm,method,seed,run_dir,env_steps,wall_seconds,env_steps_per_sec,episodes,mean_reward,success_rate,mean_steps,commit,dirty,missed_actions,absent_steps,silences_received,faults\n\
             closedrooms,cluster,ClusterComm,0,/o/c/0,50000,10,5000,1000,0.25,0.5,2,unknown,,0,0,0,false\n\
             closedrooms,cluster,ClusterComm,1,/o/c/1,50000,8,5000,1000,0.5,0.75,3,unknown,,0,0,0,false\n\
             closedrooms,cluster,ClusterComm,2,\"/o/c,2\",50000,12,5000,1000,0.75,1,4,unknown,,0,0,0,false\n\
             bottleneck:3,random,Random,0,/o/b/0,1500000,100,15000,0,0,0,0,unknown,,0,0,0,false\n"
        );
    }

    #[test]
    fn json_holds_runs_and_tables_in_order() {
        let expected = r#"{
  "commits": [
    "unknown"
  ],
  "bootstrap_samples": 2000,
  "runs": [
    {
      "env": "closedrooms",
      "comm": "cluster",
      "seed": 0,
      "run_dir": "/o/c/0",
      "env_steps": 50000,
      "wall_seconds": 10.0,
      "env_steps_per_sec": 5000.0,
      "eval": {
        "episodes": 1000,
        "mean_reward": 0.25,
        "success_rate": 0.5,
        "mean_steps": 2.0
      },
      "build": {
        "commit": "unknown",
        "dirty": null
      },
      "missed_actions": 0,
      "absent_steps": 0,
      "silences_received": 0,
      "faults": false
    },
    {
      "env": "closedrooms",
      "comm": "cluster",
      "seed": 1,
      "run_dir": "/o/c/1",
      "env_steps": 50000,
      "wall_seconds": 8.0,
      "env_steps_per_sec": 5000.0,
      "eval": {
        "episodes": 1000,
        "mean_reward": 0.5,
        "success_rate": 0.75,
        "mean_steps": 3.0
      },
      "build": {
        "commit": "unknown",
        "dirty": null
      },
      "missed_actions": 0,
      "absent_steps": 0,
      "silences_received": 0,
      "faults": false
    },
    {
      "env": "closedrooms",
      "comm": "cluster",
      "seed": 2,
      "run_dir": "/o/c,2",
      "env_steps": 50000,
      "wall_seconds": 12.0,
      "env_steps_per_sec": 5000.0,
      "eval": {
        "episodes": 1000,
        "mean_reward": 0.75,
        "success_rate": 1.0,
        "mean_steps": 4.0
      },
      "build": {
        "commit": "unknown",
        "dirty": null
      },
      "missed_actions": 0,
      "absent_steps": 0,
      "silences_received": 0,
      "faults": false
    },
    {
      "env": "bottleneck:3",
      "comm": "random",
      "seed": 0,
      "run_dir": "/o/b/0",
      "env_steps": 1500000,
      "wall_seconds": 100.0,
      "env_steps_per_sec": 15000.0,
      "eval": {
        "episodes": 0,
        "mean_reward": 0.0,
        "success_rate": 0.0,
        "mean_steps": 0.0
      },
      "build": {
        "commit": "unknown",
        "dirty": null
      },
      "missed_actions": 0,
      "absent_steps": 0,
      "silences_received": 0,
      "faults": false
    }
  ],
  "tables": {
    "closedrooms": {
      "cluster": {
        "method": "ClusterComm",
        "seeds": 3,
        "runs": 3,
        "mean_reward": {
          "mean": 0.5,
          "std": 0.25
        },
        "success_rate": {
          "mean": 0.75,
          "std": 0.25
        },
        "mean_steps": {
          "mean": 3.0,
          "std": 1.0
        },
        "success_iqm": {
          "point": 0.75,
          "lo": 0.5,
          "hi": 1.0
        },
        "reward_iqm": {
          "point": 0.5,
          "lo": 0.25,
          "hi": 0.75
        },
        "env_steps": 50000.0,
        "wall_seconds": 10.0,
        "commits": [
          "unknown"
        ]
      }
    },
    "bottleneck:3": {
      "random": {
        "method": "Random",
        "seeds": 0,
        "runs": 1,
        "mean_reward": {
          "mean": null,
          "std": null
        },
        "success_rate": {
          "mean": null,
          "std": null
        },
        "mean_steps": {
          "mean": null,
          "std": null
        },
        "success_iqm": null,
        "reward_iqm": null,
        "env_steps": 1500000.0,
        "wall_seconds": 100.0,
        "commits": [
          "unknown"
        ]
      }
    }
  },
  "improvements": []
}
"#;
        let got = results_json(&small_set()).unwrap();
        assert_eq!(got, expected);
        // And the runs read back as records.
        let v: serde_json::Value = serde_json::from_str(&got).unwrap();
        let back: Vec<RunRecord> = serde_json::from_value(v["runs"].clone()).unwrap();
        assert_eq!(back[2], small_set()[0]);
    }

    fn write(path: &Path, text: &str) {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, text).unwrap();
    }

    fn config_json(copies: usize, steps: u64) -> String {
        // Extra fields of the real config.json are ignored.
        format!(r#"{{"run_id":"x","copies":{copies},"steps":{steps},"seed":0,"comm":"cluster"}}"#)
    }

    #[test]
    fn training_curve_bins_training_episodes_by_env_steps() {
        let dir = tempfile::tempdir().unwrap();
        write(&dir.path().join("config.json"), &config_json(2, 8));
        // Episodes end after (step + 1) × 2 env steps: 2, 4, 6, 8. The eval row and the
        // last row, cut short by a kill, do not count.
        write(
            &dir.path().join("episodes.csv"),
            "step,phase,copy,success,steps,mean_return,return_0,return_1\n\
             0,train,0,1,1,0.50000,0.5,0.5\n\
             1,train,1,0,2,-0.25000,-0.25,-0.25\n\
             2,train,0,1,3,0.25000,0.25,0.25\n\
             3,train,1,1,4,0.75000,0.75,0.75\n\
             5,eval,0,0,9,-1.00000,-1,-1\n\
             4,train,0,1",
        );
        let c = training_curve(dir.path(), 2).unwrap();
        assert_eq!(
            c,
            vec![
                CurvePoint {
                    env_steps: 2.0,
                    success_rate: 0.5,
                    mean_return: 0.125,
                    episodes: 2
                },
                CurvePoint {
                    env_steps: 6.0,
                    success_rate: 1.0,
                    mean_return: 0.5,
                    episodes: 2
                },
            ]
        );
        // Finer bins: one episode each, empty bins left out.
        let c = training_curve(dir.path(), 8).unwrap();
        let xs: Vec<f64> = c.iter().map(|p| p.env_steps).collect();
        assert_eq!(xs, vec![1.5, 3.5, 5.5, 7.5]);
        assert_eq!(c[1].success_rate, 0.0);
        assert!(training_curve(dir.path(), 0).is_err());
    }

    #[test]
    fn training_curve_errors_name_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let e = format!("{:#}", training_curve(dir.path(), 10).unwrap_err());
        assert!(e.contains("config.json"), "{e}");
        write(&dir.path().join("config.json"), &config_json(2, 8));
        let e = format!("{:#}", training_curve(dir.path(), 10).unwrap_err());
        assert!(e.contains("episodes.csv") && e.contains("rerun"), "{e}");
        write(&dir.path().join("episodes.csv"), "a,b\n1,2\n");
        let e = format!("{:#}", training_curve(dir.path(), 10).unwrap_err());
        assert!(
            e.contains("episodes.csv") && e.contains("mean_return"),
            "{e}"
        );
        write(
            &dir.path().join("episodes.csv"),
            "step,phase,copy,success,steps,mean_return\n0,train,0,x,1,0.5\n",
        );
        let e = format!("{:#}", training_curve(dir.path(), 10).unwrap_err());
        assert!(e.contains("episodes.csv row 2"), "{e}");
        write(&dir.path().join("config.json"), "{");
        let e = format!("{:#}", training_curve(dir.path(), 10).unwrap_err());
        assert!(e.contains("parsing") && e.contains("config.json"), "{e}");
    }

    #[test]
    fn mean_band_interpolates_onto_a_common_grid() {
        let b = mean_band(
            &[vec![(0.0, 0.0), (10.0, 1.0)], vec![(10.0, 1.0), (0.0, 1.0)]],
            3,
        );
        let xs: Vec<f64> = b.iter().map(|p| p.x).collect();
        let means: Vec<f64> = b.iter().map(|p| p.mean).collect();
        assert_eq!(xs, vec![0.0, 5.0, 10.0]);
        assert_eq!(means, vec![0.5, 0.75, 1.0]);
        assert!((b[0].std - 0.5f64.sqrt()).abs() < 1e-12);
        assert_eq!(b[2].std, 0.0);
        // A curve covers only its own range; no extrapolation.
        let b = mean_band(
            &[vec![(5.0, 1.0), (10.0, 1.0)], vec![(0.0, 0.0), (10.0, 0.0)]],
            3,
        );
        assert_eq!(b.iter().map(|p| p.n).collect::<Vec<_>>(), vec![1, 2, 2]);
        assert_eq!(b[0].mean, 0.0);
        assert_eq!(b[1].mean, 0.5);
        assert!(mean_band(&[], 10).is_empty());
        assert!(mean_band(&[vec![(1.0, f64::NAN)]], 10).is_empty());
    }

    const METRICS_HEADER: &str =
        "global_step,update,comm/index_churn,comm/message_entropy,comm/bytes_msg,comm/bytes_latent\n";

    #[test]
    fn agent_metrics_turn_cumulative_bytes_into_rates() {
        let dir = tempfile::tempdir().unwrap();
        write(
            &dir.path().join("agent-1/metrics.csv"),
            &format!(
                "{METRICS_HEADER}512,1,,0,726,0\n1024,2,0.5,2.5,1430,0\n1024,3,0.25,2,1500,0\n\
                 2048,4,0.125,3,100,0\n"
            ),
        );
        write(
            &dir.path().join("agent-0/metrics.csv"),
            "global_step,update\n512,1\n",
        );
        std::fs::create_dir_all(dir.path().join("agent-2")).unwrap();
        let m = agent_metrics(dir.path()).unwrap();
        assert_eq!(m.len(), 2);
        assert_eq!(m[0].agent, 0);
        assert!(m[0].message_entropy.is_empty() && m[0].bytes_msg_per_step.is_empty());
        let a = &m[1];
        assert_eq!(a.agent, 1);
        assert_eq!(
            a.index_churn,
            vec![(1024.0, 0.5), (1024.0, 0.25), (2048.0, 0.125)]
        );
        assert_eq!(
            a.message_entropy,
            vec![(512.0, 0.0), (1024.0, 2.5), (1024.0, 2.0), (2048.0, 3.0)]
        );
        // The interval whose global_step did not grow is skipped; the counter that went
        // down (a resumed process) counts from 0.
        assert_eq!(
            a.bytes_msg_per_step,
            vec![
                (512.0, 726.0 / 512.0),
                (1024.0, 704.0 / 512.0),
                (2048.0, 100.0 / 1024.0)
            ]
        );
        assert_eq!(
            a.bytes_latent_per_step,
            vec![(512.0, 0.0), (1024.0, 0.0), (2048.0, 0.0)]
        );
        write(&dir.path().join("agent-3/metrics.csv"), "update\n1\n");
        let e = format!("{:#}", agent_metrics(dir.path()).unwrap_err());
        assert!(e.contains("agent-3") && e.contains("global_step"), "{e}");
    }

    fn synthetic_curve(seed: u64, speed: f64) -> Vec<CurvePoint> {
        (0..50)
            .map(|i| {
                let x = (i as f64 + 0.5) * 1000.0;
                let s =
                    1.0 - (-x / speed).exp() - 0.03 * ((seed as f64 + i as f64) * 1.7).sin().abs();
                CurvePoint {
                    env_steps: x,
                    success_rate: s.clamp(0.0, 1.0),
                    mean_return: s - 0.2,
                    episodes: 10,
                }
            })
            .collect()
    }

    #[test]
    fn plot_curves_writes_a_png_that_decodes_and_an_svg_with_the_legend() {
        let dir = tempfile::tempdir().unwrap();
        let series: Vec<(String, Vec<Vec<CurvePoint>>)> =
            [("none", 30000.0), ("cluster", 8000.0), ("latent", 6000.0)]
                .iter()
                .map(|&(m, speed)| {
                    (
                        m.to_owned(),
                        (0..3)
                            .map(|s| synthetic_curve(s, speed * (1.0 + 0.1 * s as f64)))
                            .collect(),
                    )
                })
                .collect();
        let png = dir.path().join("sub/curves-closedrooms.png");
        let svg = dir.path().join("sub/curves-closedrooms.svg");
        plot_curves("ClosedRooms: training", &series, &png, &svg).unwrap();
        let decoder = png::Decoder::new(std::fs::File::open(&png).unwrap());
        let mut reader = decoder.read_info().unwrap();
        let mut buf = vec![0; reader.output_buffer_size()];
        let info = reader.next_frame(&mut buf).unwrap();
        assert_eq!((info.width, info.height), (1600, 800));
        let px = &buf[..info.buffer_size()];
        let channels = info.line_size / info.width as usize;
        // The lines are drawn: ClusterComm's red appears.
        let red = px
            .chunks(channels)
            .filter(|p| p[0] == 214 && p[1] == 39 && p[2] == 40)
            .count();
        assert!(red > 500, "{red} red pixels");
        let text = std::fs::read_to_string(&svg).unwrap();
        for s in [
            "NoComm (3 seeds)",
            "ClusterComm (3 seeds)",
            "LatentComm (3 seeds)",
            "env steps",
            "success rate",
            "ClosedRooms: training",
        ] {
            assert!(text.contains(s), "svg lacks {s}");
        }
        // No temp file is left behind.
        let names: Vec<String> = std::fs::read_dir(dir.path().join("sub"))
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        assert_eq!(names.len(), 2, "{names:?}");
        // Nothing to draw is an error, not an empty figure.
        let empty = vec![("none".to_owned(), vec![Vec::new()])];
        assert!(plot_curves("x", &empty, &png, &svg).is_err());
    }

    /// A `summary.json` as the launcher writes it (fields the report does not read
    /// included, as in a real file).
    fn summary_json(comm: &str, seed: u64, eval: Option<EpisodeSummary>) -> String {
        let eval = serde_json::to_string(&eval).unwrap();
        format!(
            r#"{{
  "env": "closedrooms",
  "agents": 2,
  "comm": "{comm}",
  "seed": {seed},
  "env_steps": 4000,
  "wall_seconds": {wall},
  "env_steps_per_sec": 2000.0,
  "eval": {eval},
  "train_last": {{"episodes": 1, "mean_reward": 0.0, "success_rate": 0.0, "mean_steps": 1.0}},
  "missed_actions": [0, 0],
  "malformed": 0,
  "lockstep_us_p50": 596.0,
  "lockstep_us_p99": 1700.0
}}
"#,
            wall = 2.0 + seed as f64
        )
    }

    /// A run folder of `launcher up` with its env server and agent files.
    fn fake_run(dir: &Path, comm: &str, seed: u64, with_files: bool) {
        write(&dir.join("config.json"), &config_json(4, 4000));
        write(
            &dir.join("summary.json"),
            &summary_json(comm, seed, Some(ev(100, 0.5 + 0.1 * seed as f64, 0.9, 3.0))),
        );
        if !with_files {
            return;
        }
        let mut eps = String::from("step,phase,copy,success,steps,mean_return,return_0,return_1\n");
        for step in (0..1000u64).step_by(5) {
            let p = if comm == "none" {
                0.5
            } else {
                step as f64 / 1000.0
            };
            let success = u8::from(((step * 7 + seed) % 100) as f64 / 100.0 < p);
            eps.push_str(&format!(
                "{step},train,{},{success},3,{}.0,0,0\n",
                step % 4,
                success
            ));
        }
        eps.push_str("1001,eval,0,1,3,1.0,1,1\n");
        write(&dir.join("episodes.csv"), &eps);
        for k in 0..2 {
            let mut m = String::from(METRICS_HEADER);
            for u in 1..=10u64 {
                let (churn, entropy, msg, latent) = match comm {
                    "cluster" => (
                        format!("{}", 0.5 / u as f64),
                        format!("{}", 3.0 - 1.0 / u as f64),
                        22 * 100 * u,
                        0,
                    ),
                    _ => (String::new(), String::new(), 0, 0),
                };
                m.push_str(&format!(
                    "{},{u},{churn},{entropy},{msg},{latent}\n",
                    400 * u
                ));
            }
            write(&dir.join(format!("agent-{k}/metrics.csv")), &m);
        }
    }

    #[test]
    fn write_all_writes_every_file_of_a_synthetic_experiment() {
        let out = tempfile::tempdir().unwrap();
        let runs_dir = out.path().join("runs");
        for comm in ["cluster", "none"] {
            for seed in 0..2 {
                fake_run(
                    &runs_dir.join(format!("closedrooms/{comm}/seed-{seed}")),
                    comm,
                    seed,
                    true,
                );
            }
        }
        // A Bottleneck cell without episodes.csv or agent folders, and an unfinished one.
        fake_run(
            &runs_dir.join("bottleneck-3/latent/seed-0"),
            "latent",
            0,
            false,
        );
        std::fs::create_dir_all(runs_dir.join("bottleneck-3/latent/seed-1")).unwrap();

        let runs = scan_runs(out.path()).unwrap();
        let cells: Vec<(String, String, u64)> = runs
            .iter()
            .map(|r| (r.env.clone(), r.comm.clone(), r.seed))
            .collect();
        assert_eq!(
            cells,
            vec![
                ("bottleneck:3".into(), "latent".into(), 0),
                ("closedrooms".into(), "none".into(), 0),
                ("closedrooms".into(), "none".into(), 1),
                ("closedrooms".into(), "cluster".into(), 0),
                ("closedrooms".into(), "cluster".into(), 1),
            ]
        );
        assert_eq!(runs[0].run_dir, runs_dir.join("bottleneck-3/latent/seed-0"));
        assert_eq!(runs[0].eval.episodes, 100);

        let written = write_all(out.path(), &runs, false).unwrap();
        let names: Vec<String> = written
            .iter()
            .map(|p| p.strip_prefix(out.path()).unwrap().display().to_string())
            .collect();
        assert_eq!(
            names,
            [
                "results.md",
                "results.csv",
                "results.json",
                "improvement.png",
                "improvement.svg",
                "curves-closedrooms.png",
                "curves-closedrooms.svg",
                "metrics-closedrooms.png",
                "metrics-closedrooms.svg"
            ]
        );
        for p in &written {
            assert!(std::fs::metadata(p).unwrap().len() > 100, "{}", p.display());
        }
        let md = std::fs::read_to_string(out.path().join("results.md")).unwrap();
        assert!(md.contains("## Bottleneck, 3 agents\n"), "{md}");
        assert!(
            md.contains("| LatentComm | 0.50 | 0.90 | 3.00 | 0.90 [0.90, 0.90] | 1 | 4000 | 2.0 |"),
            "{md}"
        );
        assert!(
            md.contains(
                "| ClusterComm | 0.55 ± 0.07 | 0.90 ± 0.00 | 3.00 ± 0.00 | 0.90 [0.90, 0.90] | 2 | 4000 | 2.5 |"
            ),
            "{md}"
        );
        // The metrics figure has ClusterComm only: NoComm sends nothing.
        let svg = std::fs::read_to_string(out.path().join("metrics-closedrooms.svg")).unwrap();
        assert!(svg.contains("ClusterComm") && !svg.contains("NoComm"));
        assert!(svg.contains("message entropy") && !svg.contains("latent topic"));
        if std::env::var_os("CC_REPORT_KEEP").is_some() {
            let keep = std::path::PathBuf::from(std::env::var_os("CC_REPORT_KEEP").unwrap());
            std::fs::create_dir_all(&keep).unwrap();
            for p in &written {
                std::fs::copy(p, keep.join(p.file_name().unwrap())).unwrap();
            }
        }
    }

    /// Gives a run folder's `summary.json` the build `commit` (`dirty`).
    fn set_build(dir: &Path, commit: &str, dirty: bool) {
        let path = dir.join("summary.json");
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        v["build"] = serde_json::json!({"commit": commit, "dirty": dirty});
        write(&path, &v.to_string());
    }

    #[test]
    fn a_cell_of_mixed_commits_is_refused_unless_allowed() {
        let out = tempfile::tempdir().unwrap();
        let runs_dir = out.path().join("runs/closedrooms");
        let (a, b) = ("a".repeat(40), "b".repeat(40));
        for seed in 0..3 {
            let dir = runs_dir.join(format!("cluster/seed-{seed}"));
            fake_run(&dir, "cluster", seed, false);
            set_build(&dir, if seed == 1 { &b } else { &a }, seed == 1);
        }
        // NoComm: seed 0 from b, seed 1 recorded before builds were (commit unknown).
        fake_run(&runs_dir.join("none/seed-0"), "none", 0, false);
        set_build(&runs_dir.join("none/seed-0"), &b, false);
        fake_run(&runs_dir.join("none/seed-1"), "none", 1, false);
        let runs = scan_runs(out.path()).unwrap();
        assert_eq!(runs[1].build, BuildInfo::default());
        assert_eq!(
            mixed_cells(runs.iter().map(|r| (
                r.env.as_str(),
                r.comm.as_str(),
                r.seed,
                r.build.commit.as_str()
            ))),
            vec![
                MixedCell {
                    env: "closedrooms".into(),
                    comm: "none".into(),
                    commits: vec![(b.clone(), vec![0]), ("unknown".into(), vec![1])],
                },
                MixedCell {
                    env: "closedrooms".into(),
                    comm: "cluster".into(),
                    commits: vec![(a.clone(), vec![0, 2]), (b.clone(), vec![1])],
                },
            ]
        );

        let e = format!("{:#}", write_all(out.path(), &runs, false).unwrap_err());
        for needle in [
            "closedrooms / ClusterComm: aaaaaaaaaaaa (seeds 0, 2), bbbbbbbbbbbb (seed 1)",
            "closedrooms / NoComm: bbbbbbbbbbbb (seed 0), unknown (seed 1)",
            "--allow-mixed",
            "rerun",
        ] {
            assert!(e.contains(needle), "{needle:?} not in {e}");
        }
        assert!(!out.path().join("results.md").exists(), "written anyway");

        write_all(out.path(), &runs, true).unwrap();
        let md = std::fs::read_to_string(out.path().join("results.md")).unwrap();
        assert!(
            md.contains("| mixed: aaaaaaaaaaaa (seeds 0, 2); bbbbbbbbbbbb, dirty (seed 1) |\n"),
            "{md}"
        );
        assert!(
            md.contains("| mixed: bbbbbbbbbbbb (seed 0); unknown (seed 1) |\n"),
            "{md}"
        );
        let json: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(out.path().join("results.json")).unwrap(),
        )
        .unwrap();
        assert_eq!(json["commits"], serde_json::json!([b, "unknown", a]));
        assert_eq!(
            json["tables"]["closedrooms"]["cluster"]["commits"],
            serde_json::json!([a, b])
        );
        assert_eq!(
            json["runs"][3]["build"],
            serde_json::json!({"commit": b, "dirty": true})
        );
        let csv = std::fs::read_to_string(out.path().join("results.csv")).unwrap();
        assert!(csv.contains(&format!(",{b},true,0,0,0,false\n")), "{csv}");
        assert!(csv.contains(",unknown,,0,0,0,false\n"), "{csv}");
    }

    #[test]
    fn cells_of_one_commit_each_are_aggregated_and_named() {
        let out = tempfile::tempdir().unwrap();
        let runs_dir = out.path().join("runs/closedrooms");
        let (a, b) = ("a".repeat(40), "b".repeat(40));
        for seed in 0..2 {
            let dir = runs_dir.join(format!("cluster/seed-{seed}"));
            fake_run(&dir, "cluster", seed, false);
            // The same commit, once built with uncommitted changes: not mixed.
            set_build(&dir, &a, seed == 1);
            let dir = runs_dir.join(format!("none/seed-{seed}"));
            fake_run(&dir, "none", seed, false);
            set_build(&dir, &b, false);
        }
        let runs = scan_runs(out.path()).unwrap();
        write_all(out.path(), &runs, false).unwrap();
        let md = std::fs::read_to_string(out.path().join("results.md")).unwrap();
        assert!(
            md.contains("| NoComm | 0.55 ± 0.07 | 0.90 ± 0.00 | 3.00 ± 0.00 | 0.90 [0.90, 0.90] | 2 | 4000 | 2.5 | bbbbbbbbbbbb |\n"),
            "{md}"
        );
        assert!(
            md.contains("| aaaaaaaaaaaa (seed 0); aaaaaaaaaaaa, dirty (seed 1) |\n"),
            "{md}"
        );
        assert!(!md.contains("mixed"), "{md}");
    }

    /// Merges `fields` into a run folder's `summary.json`.
    fn patch_summary(dir: &Path, fields: serde_json::Value) {
        let path = dir.join("summary.json");
        let mut v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        for (k, x) in fields.as_object().unwrap() {
            v[k] = x.clone();
        }
        write(&path, &v.to_string());
    }

    #[test]
    fn runs_that_lost_steps_or_messages_without_faults_are_flagged() {
        let out = tempfile::tempdir().unwrap();
        let runs_dir = out.path().join("runs/closedrooms");
        let dir = |c: &str, s: u64| runs_dir.join(format!("{c}/seed-{s}"));
        for (c, s) in [("cluster", 0), ("cluster", 1), ("none", 0), ("none", 1)] {
            fake_run(&dir(c, s), c, s, false);
        }
        let agent = |silences: u64| serde_json::json!({"agent": 0, "silences_received": silences});
        // No fault plan, yet missed actions and silences.
        patch_summary(
            &dir("cluster", 0),
            serde_json::json!({"missed_actions": [0, 3], "absent_steps": [0, 0],
                "bandwidth": {"phase": "train", "copies": 4, "agents": [agent(0), agent(5)]}}),
        );
        // Faults were injected (a summary written before absent_steps was top-level):
        // losses are expected.
        patch_summary(
            &dir("cluster", 1),
            serde_json::json!({"missed_actions": [0, 1], "faults": {
                "plan": [{"kind": "kill", "agent": 1, "at": 100}],
                "absent_steps": [0, 7], "silences_received": [2, 0]}}),
        );
        // No fault plan, an agent absent for 4 lock-steps.
        patch_summary(&dir("none", 1), serde_json::json!({"absent_steps": [4, 0]}));
        let runs = scan_runs(out.path()).unwrap();
        let flagged: Vec<(&str, u64)> = runs
            .iter()
            .filter(|r| r.unexpected_losses())
            .map(|r| (r.comm.as_str(), r.seed))
            .collect();
        assert_eq!(flagged, [("none", 1), ("cluster", 0)]);

        let md = results_markdown(&runs);
        assert!(
            md.ends_with(
                "\n**Losses without injected faults** (actions, agents or messages lost with \
                 no fault plan; look at the run's logs): NoComm seed 1 (0 missed actions, 4 \
                 absent steps, 0 silences received); ClusterComm seed 0 (3 missed actions, 0 \
                 absent steps, 5 silences received).\n"
            ),
            "{md}"
        );
        let csv = results_csv(&runs);
        let row = |c: &str, s: u64| {
            csv.lines()
                .find(|l| l.contains(&format!("/{c}/seed-{s},")))
                .unwrap()
                .rsplit(',')
                .take(4)
                .collect::<Vec<_>>()
        };
        assert_eq!(row("cluster", 0), ["false", "5", "0", "3"]);
        assert_eq!(row("cluster", 1), ["true", "2", "7", "1"]);
        assert_eq!(row("none", 0), ["false", "0", "0", "0"]);
        assert_eq!(row("none", 1), ["false", "0", "4", "0"]);
        // Without losses, no note.
        assert!(!results_markdown(&runs[..1]).contains("Losses"));
    }

    #[test]
    fn scan_names_a_corrupt_summary() {
        let out = tempfile::tempdir().unwrap();
        write(
            &out.path().join("runs/lbf/none/seed-0/summary.json"),
            "{ not json",
        );
        let e = format!("{:#}", scan_runs(out.path()).unwrap_err());
        assert!(
            e.contains("seed-0/summary.json") && e.contains("rerun"),
            "{e}"
        );
        let e = format!("{:#}", scan_runs(&out.path().join("nowhere")).unwrap_err());
        assert!(e.contains("nowhere/runs"), "{e}");
    }
}
