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
//! - [`LearningSpeed`]: a run's env steps to reach a training success rate and the area
//!   under its success curve, which `paper.md` compares where NoComm saturates;
//! - [`plot_curves`], [`plot_metrics`]: SVG figures (mean over seeds on a common
//!   grid, ± std band), drawn with `plotters` and an embedded DejaVu Sans font;
//! - [`mixed_cells`]: the cells whose runs were built from more than one commit, which
//!   [`write_all`] refuses to aggregate unless told to;
//! - [`write_all`]: every file above into `OUT`.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use bus::BuildInfo;

use crate::run::RunConfig;
use crate::summary::Summary;
use protocol::CommMode;
use runfiles::report::EpisodeSummary;

use crate::stats::{self, Estimate};
use plotters::coord::Shift;
use plotters::prelude::*;
use serde::ser::SerializeMap;
use serde::{Deserialize, Serialize, Serializer};

mod analysis;
mod curves;
mod frontier;
mod learning;
mod plot;
mod tables;

pub use analysis::*;
pub use curves::*;
pub use frontier::*;
pub use learning::*;
pub use plot::*;
pub use tables::*;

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
    /// The channel: K, M and the content bits per agent per env step (`summary.json`
    /// "channel"; absent for runs recorded before it was).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub channel: Option<crate::summary::Channel>,
}

impl RunRecord {
    /// Whether the run lost actions, agents or messages although no fault was injected:
    /// something in the setup (a slow machine, the bus) went wrong.
    pub fn unexpected_losses(&self) -> bool {
        !self.faults && self.missed_actions + self.absent_steps + self.silences_received > 0
    }
}

/// The paper's row order of the communication modes.
pub const METHOD_ORDER: [&str; 6] = [
    CommMode::ALL[0].as_str(),
    CommMode::ALL[1].as_str(),
    CommMode::ALL[2].as_str(),
    CommMode::ALL[3].as_str(),
    CommMode::ALL[4].as_str(),
    CommMode::ALL[5].as_str(),
];

/// Bins of a training curve in [`write_all`] (equal widths in env steps).
pub const CURVE_BINS: usize = 100;

/// Points of the common x grid that each seed's curve is interpolated onto.
pub const GRID_POINTS: usize = 200;

/// The paper's name of a communication mode (`cluster` → `ClusterComm`); any other
/// string is returned as it is.
pub fn method_name(comm: &str) -> &str {
    match comm.parse::<CommMode>() {
        Ok(m) => m.paper_name(),
        Err(_) => comm,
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

impl RunRecord {
    /// Reads a finished run folder's `summary.json`; `env` is the record's label (see
    /// [`env_label`]). A run without evaluation gets `eval.episodes == 0`.
    pub fn load(env: &str, run_dir: &Path) -> Result<RunRecord> {
        Ok(RunRecord::of(env, run_dir, &Summary::read(run_dir)?))
    }

    /// The record of the run in `run_dir` whose `summary.json` is `s`.
    pub fn of(env: &str, run_dir: &Path, s: &Summary) -> RunRecord {
        // Recorded at the top level since builds were; older runs have it in `faults` only.
        let absent = match (&s.absent_steps[..], &s.faults) {
            ([], Some(f)) => &f.absent_steps[..],
            (a, _) => a,
        };
        let silences: u64 = match (&s.bandwidth, &s.faults) {
            (Some(b), _) => b.agents.iter().map(|a| a.silences_received).sum(),
            (None, Some(f)) => f.silences_received.iter().sum(),
            (None, None) => 0,
        };
        RunRecord {
            env: env.to_owned(),
            comm: s.comm.to_string(),
            seed: s.seed,
            run_dir: run_dir.to_path_buf(),
            env_steps: s.env_steps,
            wall_seconds: s.wall_seconds,
            env_steps_per_sec: s.env_steps_per_sec,
            eval: s.eval.clone().unwrap_or_default(),
            build: s.build.clone(),
            missed_actions: s.missed_actions.iter().sum(),
            absent_steps: absent.iter().sum(),
            silences_received: silences,
            faults: s.faults.is_some(),
            channel: s.channel.clone(),
        }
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

/// Writes `bytes` to `path` atomically (temp file, fsync, rename).
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    runfiles::write_atomic(path, bytes).with_context(|| format!("writing {}", path.display()))
}

/// Writes the whole report of an experiment into `out`: `results.md`, `results.csv`,
/// `results.json` (atomically), `improvement.svg` ([`plot_improvement`]), and per
/// environment `curves-<env-dir>.svg` ([`plot_curves`]) and `metrics-<env-dir>.svg`
/// ([`plot_metrics`]); figures as SVG only, no bitmap copies. Returns the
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
        let svg = out.join("improvement.svg");
        plot_improvement(&pairs, &svg)?;
        written.push(svg);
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
            let svg = out.join(format!("curves-{dir}.svg"));
            plot_curves(&format!("{heading}: training"), &curves, &svg)?;
            written.push(svg);
        }
        if !metric_panels(&metrics).is_empty() {
            let svg = out.join(format!("metrics-{dir}.svg"));
            plot_metrics(
                &format!("{heading}: communication (mean ± std over agents and seeds)"),
                &metrics,
                &svg,
            )?;
            written.push(svg);
        }
    }
    Ok(written)
}

#[cfg(test)]
mod tests;
