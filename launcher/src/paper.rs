//! The paper's grid (`launcher experiment --preset paper`): its six configurations, the
//! seeds each cell gets, the published numbers of Tables 1 and 2 (Müller et al.,
//! ClusterComm, ICAART 2024), and `paper.md`, which puts ours beside them.

use std::fmt;
use std::str::FromStr;

use anyhow::{bail, Context, Result};

use crate::report::{self, method_name, RunRecord};
use crate::stats;

/// The paper's configurations, in the order of its tables: Table 1 (Bottleneck with 2, 3
/// and 4 agents), then Table 2 (ClosedRooms, Level-based Foraging, RedBlueDoors).
pub const PAPER_ENVS: [&str; 6] = [
    "bottleneck:2",
    "bottleneck:3",
    "bottleneck:4",
    "closedrooms",
    "lbf",
    "redbluedoors",
];

/// Seeds of a paper cell: 10 in every cell, the paper's 10 repeats.
pub fn paper_seed_count(_env: &str, _comm: &str) -> u64 {
    10
}

/// How far our mean success rate may lie from the paper's, either way, and still count
/// as the paper's: 0.05.
pub const SUCCESS_TOLERANCE: f64 = 0.05;

/// How far our mean reward may lie from the paper's, either way: 0.05 (the rewards of
/// all four environments lie in −1..=1).
pub const REWARD_TOLERANCE: f64 = 0.05;

/// How far our mean episode length may lie from the paper's, either way, as a share of
/// the paper's: 10 % (the lengths run from 2.6 to 272 steps).
pub const STEPS_TOLERANCE: f64 = 0.10;

/// NoComm saturates an environment when its mean evaluation success rate is at least
/// this: the evaluation then leaves communication little to add, and learning speed
/// shows what it buys.
pub const SATURATED: f64 = 0.9;

/// One row of the paper's tables: mean reward, success rate and episode length.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Published {
    /// Environment label (`bottleneck:3`, `lbf`).
    pub env: &'static str,
    /// Communication mode (`none`, `cluster`, …).
    pub comm: &'static str,
    /// Mean reward.
    pub reward: f64,
    /// Success rate.
    pub success: f64,
    /// Mean episode length.
    pub steps: f64,
}

const fn row(
    env: &'static str,
    comm: &'static str,
    reward: f64,
    success: f64,
    steps: f64,
) -> Published {
    Published {
        env,
        comm,
        reward,
        success,
        steps,
    }
}

/// Tables 1 and 2 of the paper, as printed.
pub const PUBLISHED: [Published; 36] = [
    row("bottleneck:2", "none", 0.70, 0.99, 9.17),
    row("bottleneck:2", "latent", 0.70, 0.99, 9.22),
    row("bottleneck:2", "cluster", 0.70, 0.99, 9.39),
    row("bottleneck:2", "cluster-spherical", 0.71, 0.99, 9.14),
    row("bottleneck:2", "centroid", 0.71, 0.99, 9.11),
    row("bottleneck:2", "random", -0.87, 0.008, 26.11),
    row("bottleneck:3", "none", 0.52, 0.93, 12.84),
    row("bottleneck:3", "latent", 0.60, 0.98, 12.07),
    row("bottleneck:3", "cluster", 0.60, 0.98, 12.21),
    row("bottleneck:3", "cluster-spherical", 0.60, 0.98, 12.08),
    row("bottleneck:3", "centroid", 0.55, 0.92, 11.93),
    row("bottleneck:3", "random", -0.76, 0.0, 26.83),
    row("bottleneck:4", "none", 0.67, 0.97, 18.73),
    row("bottleneck:4", "latent", 0.67, 0.97, 19.04),
    row("bottleneck:4", "cluster", 0.70, 0.98, 17.78),
    row("bottleneck:4", "cluster-spherical", 0.69, 0.97, 17.83),
    row("bottleneck:4", "centroid", 0.67, 0.96, 18.45),
    row("bottleneck:4", "random", -0.64, 0.0, 55.37),
    row("closedrooms", "none", 0.40, 0.49, 2.60),
    row("closedrooms", "latent", 0.82, 0.99, 3.05),
    row("closedrooms", "cluster", 0.82, 0.99, 3.05),
    row("closedrooms", "cluster-spherical", 0.82, 0.99, 3.05),
    row("closedrooms", "centroid", 0.82, 0.99, 3.04),
    row("closedrooms", "random", 0.06, 0.12, 9.18),
    row("lbf", "none", 0.39, 0.87, 60.29),
    row("lbf", "latent", 0.60, 0.98, 47.52),
    row("lbf", "cluster", 0.47, 0.92, 55.53),
    row("lbf", "cluster-spherical", 0.46, 0.93, 57.49),
    row("lbf", "centroid", 0.42, 0.88, 57.58),
    row("lbf", "random", -0.99, 0.0, 128.00),
    row("redbluedoors", "none", 0.58, 0.63, 48.09),
    row("redbluedoors", "latent", 0.86, 0.91, 34.20),
    row("redbluedoors", "cluster", 0.70, 0.75, 39.92),
    row("redbluedoors", "cluster-spherical", 0.77, 0.83, 36.32),
    row("redbluedoors", "centroid", 0.84, 0.88, 26.00),
    row("redbluedoors", "random", 0.08, 0.16, 272.44),
];

/// The paper's numbers for one cell.
pub fn published(env: &str, comm: &str) -> Option<&'static Published> {
    PUBLISHED.iter().find(|p| p.env == env && p.comm == comm)
}

/// The seeds of an experiment's cells: `--seeds N` (0..N), `--seeds A..B` (A..B, end
/// excluded, e.g. tuning seeds 100..102), or the paper's counts per cell
/// ([`paper_seed_count`]).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum SeedPlan {
    /// The same seeds for every cell.
    Range(std::ops::Range<u64>),
    /// [`paper_seed_count`] seeds from 0 for each cell.
    Paper,
}

impl SeedPlan {
    /// The seeds of the cell of `env` (a label such as `bottleneck:3`) and `comm`.
    pub fn for_cell(&self, env: &str, comm: &str) -> std::ops::Range<u64> {
        match self {
            Self::Range(r) => r.clone(),
            Self::Paper => 0..paper_seed_count(env, comm),
        }
    }

    /// Whether no cell gets a seed.
    pub fn is_empty(&self) -> bool {
        matches!(self, Self::Range(r) if r.is_empty())
    }
}

impl FromStr for SeedPlan {
    type Err = anyhow::Error;

    fn from_str(s: &str) -> Result<Self> {
        let s = s.trim();
        let num = |t: &str| -> Result<u64> {
            t.trim().parse().with_context(|| {
                format!("--seeds {s:?}: expected a count N (seeds 0..N) or a range A..B (A up to B, B excluded), e.g. 10 or 100..102")
            })
        };
        let range = match s.split_once("..") {
            Some((a, b)) => num(a)?..num(b)?,
            None => 0..num(s)?,
        };
        if range.is_empty() {
            bail!("--seeds {s:?} names no seed: give a count ≥ 1 or a range A..B with A < B");
        }
        Ok(Self::Range(range))
    }
}

impl fmt::Display for SeedPlan {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Range(r) if r.start == 0 => write!(f, "{}", r.end),
            Self::Range(r) => write!(f, "{}..{}", r.start, r.end),
            Self::Paper => f.write_str("paper"),
        }
    }
}

/// Where our mean lies against the paper's number, with a tolerance either way.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mark {
    /// Within the tolerance of the paper's number.
    Within,
    /// Above it by more than the tolerance.
    Above,
    /// Below it by more than the tolerance.
    Below,
}

impl Mark {
    /// Where `ours` lies against `paper` with `tolerance` either way (a value on the
    /// edge is within).
    pub fn of(ours: f64, paper: f64, tolerance: f64) -> Self {
        if ours > paper + tolerance + 1e-9 {
            Self::Above
        } else if ours < paper - tolerance - 1e-9 {
            Self::Below
        } else {
            Self::Within
        }
    }

    /// ✓, ↑ or ↓.
    pub fn symbol(self) -> &'static str {
        match self {
            Self::Within => "✓",
            Self::Above => "↑",
            Self::Below => "↓",
        }
    }
}

/// The three columns `paper.md` compares, in its order.
const COLUMNS: [&str; 3] = ["reward", "success", "steps"];

/// The tolerance of column `col` ([`COLUMNS`]) around the paper's number `paper`.
fn tolerance(col: usize, paper: f64) -> f64 {
    match col {
        0 => REWARD_TOLERANCE,
        1 => SUCCESS_TOLERANCE,
        _ => STEPS_TOLERANCE * paper.abs(),
    }
}

/// The paper's number of column `col` ([`COLUMNS`]).
fn published_value(p: &Published, col: usize) -> f64 {
    match col {
        0 => p.reward,
        1 => p.success,
        _ => p.steps,
    }
}

/// Our evaluation value of column `col` ([`COLUMNS`]) for one run.
fn our_value(r: &RunRecord, col: usize) -> f64 {
    match col {
        0 => r.eval.mean_reward,
        1 => r.eval.success_rate,
        _ => r.eval.mean_steps,
    }
}

/// An evaluated run with its learning speed (`None` without a training curve).
type Scored<'a> = (&'a RunRecord, Option<report::LearningSpeed>);

/// The evaluated runs of one cell.
fn cell<'a>(runs: &[Scored<'a>], env: &str, comm: &str) -> Vec<Scored<'a>> {
    runs.iter()
        .copied()
        .filter(|(r, _)| r.env == env && r.comm == comm)
        .collect()
}

/// The values `f` of a cell's runs.
fn values(cell: &[Scored<'_>], f: impl Fn(&RunRecord) -> f64) -> Vec<f64> {
    cell.iter().map(|(r, _)| f(r)).collect()
}

/// The learning speeds `f` of a cell's runs that have a curve.
fn speeds(cell: &[Scored<'_>], f: impl Fn(&report::LearningSpeed) -> f64) -> Vec<f64> {
    cell.iter()
        .filter_map(|(_, s)| s.as_ref().map(&f))
        .collect()
}

/// `paper.md` from the records of a grid: see [`paper_markdown_with`]; each evaluated
/// run's learning speed comes from its training curve ([`report::LearningSpeed::of_run`]).
pub fn paper_markdown(runs: &[RunRecord]) -> String {
    let speeds: Vec<Option<report::LearningSpeed>> = runs
        .iter()
        .map(|r| {
            if r.eval.episodes > 0 {
                report::LearningSpeed::of_run(r)
            } else {
                None
            }
        })
        .collect();
    paper_markdown_with(runs, &speeds)
}

/// `paper.md`, with `speeds[i]` the learning speed of `runs[i]`, in four sections:
///
/// 1. for every configuration of the paper that `runs` cover, its six rows with our mean
///    ± std over seeds beside the paper's number for reward, success rate and episode
///    length, each marked ✓ (within [`REWARD_TOLERANCE`], [`SUCCESS_TOLERANCE`] or
///    [`STEPS_TOLERANCE`] of the paper's, either way), ↑ (above) or ↓ (below), and the
///    counts per column;
/// 2. the paper's finding, ClusterComm against NoComm, per environment: the paper's gap
///    in success, ours, and the probability of improvement of ClusterComm over NoComm on
///    the evaluation's success and reward and on the learning speed, with a verdict;
/// 3. the learning speed per method: env steps to [`report::SPEED_THRESHOLDS`] training
///    success and the area under the success curve, IQM with 95 % bootstrap intervals;
/// 4. the settings in which ours differ from the paper's (budgets from the runs).
pub fn paper_markdown_with(runs: &[RunRecord], speeds: &[Option<report::LearningSpeed>]) -> String {
    let scored: Vec<Scored<'_>> = runs
        .iter()
        .zip(speeds.iter().copied().chain(std::iter::repeat(None)))
        .filter(|(r, _)| r.eval.episodes > 0)
        .collect();
    let envs: Vec<&str> = PAPER_ENVS
        .iter()
        .copied()
        .filter(|e| scored.iter().any(|(r, _)| r.env == *e))
        .collect();
    let mut out = String::from("# Ours beside the paper (Tables 1 and 2)\n\n");
    out.push_str(&tables_section(&scored, &envs));
    out.push_str(&findings_section(&scored, &envs));
    out.push_str(&speed_section(&scored, &envs));
    out.push_str(&settings_section(&scored, &envs));
    out
}

/// Section 1 of [`paper_markdown_with`].
fn tables_section(scored: &[Scored<'_>], envs: &[&str]) -> String {
    let mut out = format!(
        "Each cell: ours as mean ± sample std over the seeds (evaluation of the trained \
         policies, then over seeds) / the paper's number, and where ours lies: ✓ within \
         the tolerance of the paper's, either way (reward ± {REWARD_TOLERANCE}, success \
         rate ± {SUCCESS_TOLERANCE}, episode length ± {:.0} % of the paper's), ↑ above \
         it, ↓ below it; – no evaluated run. A shorter episode (↓ in Steps) is the better \
         one.\n",
        STEPS_TOLERANCE * 100.0
    );
    // Per column: within, above, below; and cells with all three within.
    let mut counts = [[0usize; 3]; 3];
    let (mut all_within, mut total) = (0, 0);
    for &env in envs {
        out.push_str(&format!("\n## {}\n\n", report::env_heading(env)));
        out.push_str(
            "| Algorithm | Rew. ours / paper | Succ. ours / paper | Steps ours / paper | Seeds | Env steps |\n",
        );
        out.push_str("|:---|---:|---:|---:|---:|---:|\n");
        for p in PUBLISHED.iter().filter(|p| p.env == env) {
            let c = cell(scored, env, p.comm);
            let mut shown = Vec::new();
            let mut within = !c.is_empty();
            for (col, tally) in counts.iter_mut().enumerate() {
                let paper = published_value(p, col);
                let prec = if paper == 0.008 { 3 } else { 2 };
                let stat = report::Stat::of(&values(&c, |r| our_value(r, col)));
                let mark = match stat.mean() {
                    Some(m) => {
                        let mark = Mark::of(m, paper, tolerance(col, paper));
                        tally[mark as usize] += 1;
                        within &= mark == Mark::Within;
                        format!(" {}", mark.symbol())
                    }
                    None => String::new(),
                };
                shown.push(format!(
                    "{} / {}{mark}",
                    stat.cell(),
                    report::fixed(paper, prec)
                ));
            }
            if !c.is_empty() {
                total += 1;
                all_within += usize::from(within);
            }
            let env_steps = if c.is_empty() {
                "–".to_owned()
            } else {
                format!(
                    "{:.0}",
                    c.iter().map(|(r, _)| r.env_steps as f64).sum::<f64>() / c.len() as f64
                )
            };
            out.push_str(&format!(
                "| {} | {} | {} | {} | {} | {env_steps} |\n",
                method_name(p.comm),
                shown[0],
                shown[1],
                shown[2],
                c.len(),
            ));
        }
    }
    let each: Vec<String> = COLUMNS
        .iter()
        .zip(&counts)
        .map(|(name, [w, a, b])| format!("{name} {w} ({a} above, {b} below)"))
        .collect();
    out.push_str(&format!(
        "\n**Of {total} evaluated cells, within the tolerance: {}; all three in \
         {all_within}.**\n",
        each.join(", ")
    ));
    out
}

/// The verdict of a row of probabilities of improvement of ClusterComm over NoComm: a
/// measure shows a difference when its 95 % interval excludes one half.
fn verdict(ps: &[Option<stats::Estimate>]) -> &'static str {
    let better = ps.iter().flatten().any(|e| e.lo > 0.5);
    let worse = ps.iter().flatten().any(|e| e.hi < 0.5);
    match (better, worse) {
        (true, false) => "ClusterComm better",
        (false, true) => "NoComm better",
        (true, true) => "mixed",
        (false, false) => "no difference shown",
    }
}

/// `+0.05`: a signed difference, two decimals.
fn signed(x: f64) -> String {
    let s = report::fixed(x, 2);
    if s.starts_with('-') || s == "0.00" {
        s
    } else {
        format!("+{s}")
    }
}

/// Section 2 of [`paper_markdown_with`].
fn findings_section(scored: &[Scored<'_>], envs: &[&str]) -> String {
    let [t0, t1] = report::SPEED_THRESHOLDS;
    let mut out = format!(
        "\n## The paper's finding: ClusterComm against NoComm\n\n\
         The paper's tables show communication beating NoComm. Here, per environment: the \
         gap in mean success, ClusterComm − NoComm, in the paper and in ours; NoComm's \
         mean evaluation success (NoComm saturates at ≥ {SATURATED}: the evaluation then \
         leaves little to gain); and P(ClusterComm > NoComm), the probability that a run \
         of ClusterComm beats a run of NoComm (ties one half), with its 95 % bootstrap \
         interval, on the evaluation's success rate and reward and on the learning speed \
         (the env steps to reach {t0} and {t1} training success, fewer being better, and \
         the area under the training success curve; below). A measure shows a difference \
         when its interval excludes 0.5: the verdict names the method every such measure \
         favours, or says mixed.\n\n\
         | Environment | Succ. gap, paper | Succ. gap, ours | NoComm succ. | P: succ. | P: reward | P: steps to {t0} | P: steps to {t1} | P: AUC | Verdict |\n\
         |:---|---:|---:|---:|---:|---:|---:|---:|---:|:---|\n"
    );
    for &env in envs {
        let (cc, nc) = (cell(scored, env, "cluster"), cell(scored, env, "none"));
        let paper_gap = match (published(env, "cluster"), published(env, "none")) {
            (Some(a), Some(b)) => signed(a.success - b.success),
            _ => "–".to_owned(),
        };
        let succ = |c: &[Scored<'_>]| values(c, |r| r.eval.success_rate);
        let mean = |xs: &[f64]| (!xs.is_empty()).then(|| xs.iter().sum::<f64>() / xs.len() as f64);
        let ours_gap = match (mean(&succ(&cc)), mean(&succ(&nc))) {
            (Some(a), Some(b)) => signed(a - b),
            _ => "–".to_owned(),
        };
        let nc_succ = match mean(&succ(&nc)) {
            Some(m) if m >= SATURATED => format!("{} (saturates)", report::fixed(m, 2)),
            Some(m) => report::fixed(m, 2),
            None => "–".to_owned(),
        };
        let reward = |c: &[Scored<'_>]| values(c, |r| r.eval.mean_reward);
        let ps = [
            report::improvement_estimate(&succ(&cc), &succ(&nc)),
            report::improvement_estimate(&reward(&cc), &reward(&nc)),
            report::lower_estimate(
                &speeds(&cc, |s| s.steps_to[0]),
                &speeds(&nc, |s| s.steps_to[0]),
            ),
            report::lower_estimate(
                &speeds(&cc, |s| s.steps_to[1]),
                &speeds(&nc, |s| s.steps_to[1]),
            ),
            report::improvement_estimate(&speeds(&cc, |s| s.auc), &speeds(&nc, |s| s.auc)),
        ];
        let cells: Vec<String> = ps.iter().map(|&e| report::estimate_cell(e)).collect();
        let verdict = if cc.is_empty() || nc.is_empty() {
            "–"
        } else {
            verdict(&ps)
        };
        out.push_str(&format!(
            "| {} | {paper_gap} | {ours_gap} | {nc_succ} | {} | {verdict} |\n",
            report::env_heading(env),
            cells.join(" | ")
        ));
    }
    out
}

/// Env steps in thousands: one decimal below 100k, none above.
fn kilo(x: f64) -> String {
    let k = x / 1000.0;
    if k.abs() < 100.0 {
        report::fixed(k, 1)
    } else {
        report::fixed(k, 0)
    }
}

/// An estimate of env steps in thousands: `812 [700, 990]`.
fn kilo_estimate(e: Option<stats::Estimate>) -> String {
    match e {
        Some(e) => format!("{} [{}, {}]", kilo(e.point), kilo(e.lo), kilo(e.hi)),
        None => "–".to_owned(),
    }
}

/// Section 3 of [`paper_markdown_with`].
fn speed_section(scored: &[Scored<'_>], envs: &[&str]) -> String {
    let [t0, t1] = report::SPEED_THRESHOLDS;
    let mut out = format!(
        "\n## Learning speed: what communication buys where NoComm saturates\n\n\
         From each run's training curve ({} bins of training episodes over its budget): \
         the env steps at which its training success rate first reaches {t0} and {t1} \
         (linear between the bins around the crossing), and the area under its success \
         curve divided by the curve's span (its mean training success, higher when it \
         learns sooner). A run that never reaches a rate counts its whole budget there \
         (so that IQM is a lower bound); Reached says how many did. IQM over the seeds \
         with its 95 % stratified-bootstrap interval ({} resamples); steps in thousands \
         of env steps.\n",
        report::CURVE_BINS,
        stats::BOOTSTRAP_SAMPLES
    );
    if !scored.iter().any(|(_, s)| s.is_some()) {
        out.push_str("\nNo evaluated run has a training curve (`episodes.csv` or `curve.csv`).\n");
        return out;
    }
    for &env in envs {
        let nc = cell(scored, env, "none");
        let saturates = {
            let xs = values(&nc, |r| r.eval.success_rate);
            (!xs.is_empty()).then(|| xs.iter().sum::<f64>() / xs.len() as f64)
        };
        out.push_str(&format!("\n### {}\n\n", report::env_heading(env)));
        match saturates {
            Some(m) if m >= SATURATED => out.push_str(&format!(
                "NoComm saturates here (evaluation success {}).\n\n",
                report::fixed(m, 2)
            )),
            Some(m) => out.push_str(&format!(
                "NoComm does not saturate here (evaluation success {}).\n\n",
                report::fixed(m, 2)
            )),
            None => {}
        }
        out.push_str(&format!(
            "| Algorithm | Runs | Reached {t0} | Steps to {t0} (k), IQM [95 % CI] | Reached {t1} | Steps to {t1} (k), IQM [95 % CI] | AUC, IQM [95 % CI] |\n\
             |:---|---:|---:|---:|---:|---:|---:|\n"
        ));
        for comm in report::METHOD_ORDER {
            let c = cell(scored, env, comm);
            let with: Vec<report::LearningSpeed> = c.iter().filter_map(|(_, s)| *s).collect();
            if with.is_empty() {
                continue;
            }
            let reached = |i: usize| {
                format!(
                    "{}/{}",
                    with.iter().filter(|s| s.reached[i]).count(),
                    with.len()
                )
            };
            let steps = |i: usize| {
                kilo_estimate(report::iqm_estimate(
                    &with.iter().map(|s| s.steps_to[i]).collect::<Vec<_>>(),
                ))
            };
            out.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} |\n",
                method_name(comm),
                with.len(),
                reached(0),
                steps(0),
                reached(1),
                steps(1),
                report::estimate_cell(report::iqm_estimate(
                    &with.iter().map(|s| s.auc).collect::<Vec<_>>()
                ))
            ));
        }
    }
    out
}

/// Section 4 of [`paper_markdown_with`]: fixed text, with the budgets and evaluation
/// episodes taken from the runs.
fn settings_section(scored: &[Scored<'_>], envs: &[&str]) -> String {
    let budgets: Vec<String> = envs
        .iter()
        .map(|&env| {
            let max = scored
                .iter()
                .filter(|(r, _)| r.env == env)
                .map(|(r, _)| r.env_steps)
                .max()
                .unwrap_or(0);
            format!("{} {max}", report::env_heading(env))
        })
        .collect();
    let episodes: Vec<u64> = {
        let mut v: Vec<u64> = scored.iter().map(|(r, _)| r.eval.episodes).collect();
        v.sort_unstable();
        v.dedup();
        v
    };
    let episodes = match episodes.as_slice() {
        [one] => format!("{one} evaluation episodes per run"),
        [lo, .., hi] => format!("{lo} to {hi} evaluation episodes per run"),
        [] => "no evaluation".to_owned(),
    };
    format!(
        "\n## Where our settings differ from the paper's\n\n\
         - **Level-based Foraging's field.** The paper gives no field size. Ours is \
         lbforaging's `Foraging-2s-8x8-2p-2f-coop`: an 8 × 8 field, 2 players of level 1 \
         and 2 food of level 2 (a food needs both players loading at once), a 5 × 5 view \
         (sight 2), episodes of at most 128 steps (the length of the paper's Random \
         episodes).\n\
         - **Moves.** In every environment our agents act one at a time, in a fresh random \
         order each step: a move into a cell occupied at the agent's turn fails, so of two \
         agents stepping into one free cell the first in the order gets it, and an agent \
         may step into a cell another left earlier in the same step. lbforaging resolves \
         a step's moves together and blocks conflicting ones (two players moving into one \
         cell both stay).\n\
         - **Reward standardisation.** For learning, LBF's rewards are standardised by \
         their running mean and standard deviation (`--reward-norm standardise`, as \
         EPyMARL's `standardise_rewards`); the other environments learn from the rewards \
         as they are. Every table reports the rewards as they are.\n\
         - **Budgets.** The paper states none. Ours, in training env steps (lock-steps × \
         env copies): {}.\n\
         - **Seeds and evaluation.** The paper repeats each cell 10 times; ours are in the \
         Seeds column, with {episodes}.\n\
         - **Bottleneck with 3 and 4 agents.** Agent k starts on corner k in every episode \
         (gym-multigrid's `fixed_pos`).\n",
        budgets.join("; ")
    )
}
#[cfg(test)]
mod tests {
    use super::*;
    use runfiles::report::EpisodeSummary;

    fn run(env: &str, comm: &str, seed: u64, success: f64) -> RunRecord {
        RunRecord {
            env: env.into(),
            comm: comm.into(),
            seed,
            run_dir: "/nowhere".into(),
            env_steps: 1000,
            wall_seconds: 1.0,
            env_steps_per_sec: 1000.0,
            eval: EpisodeSummary {
                episodes: 100,
                mean_reward: success * 0.8,
                success_rate: success,
                mean_steps: 3.0,
            },
            build: Default::default(),
            missed_actions: 0,
            absent_steps: 0,
            silences_received: 0,
            faults: false,
            channel: None,
        }
    }

    #[test]
    fn the_published_tables_have_every_cell_once() {
        for env in PAPER_ENVS {
            for comm in report::METHOD_ORDER {
                assert!(published(env, comm).is_some(), "{env} {comm}");
            }
        }
        let mut keys: Vec<_> = PUBLISHED.iter().map(|p| (p.env, p.comm)).collect();
        keys.sort();
        keys.dedup();
        assert_eq!(keys.len(), 36);
        // Spot checks against the printed tables.
        assert_eq!(published("lbf", "cluster").map(|p| p.success), Some(0.92));
        assert_eq!(
            published("redbluedoors", "random").map(|p| p.steps),
            Some(272.44)
        );
        assert_eq!(
            published("bottleneck:3", "none").map(|p| p.reward),
            Some(0.52)
        );
    }

    #[test]
    fn seeds_parse_as_a_count_or_a_range_and_refuse_nothing() {
        assert_eq!("10".parse::<SeedPlan>().ok(), Some(SeedPlan::Range(0..10)));
        assert_eq!(
            "100..102".parse::<SeedPlan>().ok(),
            Some(SeedPlan::Range(100..102))
        );
        for bad in ["0", "5..5", "7..3", "x", "1..y", ""] {
            let e = bad.parse::<SeedPlan>().expect_err(bad);
            assert!(format!("{e:#}").contains("--seeds"), "{bad}: {e:#}");
        }
        assert_eq!(SeedPlan::Range(0..10).to_string(), "10");
        assert_eq!(SeedPlan::Range(100..102).to_string(), "100..102");
    }

    #[test]
    fn the_paper_plan_gives_ten_seeds_in_every_cell() {
        let p = SeedPlan::Paper;
        for env in PAPER_ENVS {
            for comm in [
                "none",
                "latent",
                "cluster",
                "cluster-spherical",
                "centroid",
                "random",
            ] {
                assert_eq!(p.for_cell(env, comm), 0..10, "{env} {comm}");
            }
        }
        assert_eq!(SeedPlan::Range(3..4).for_cell("lbf", "none"), 3..4);
    }

    #[test]
    fn the_tolerance_holds_both_ways() {
        assert_eq!(Mark::of(0.95, 0.99, SUCCESS_TOLERANCE), Mark::Within);
        assert_eq!(Mark::of(0.94, 0.99, SUCCESS_TOLERANCE), Mark::Within);
        assert_eq!(Mark::of(0.93, 0.99, SUCCESS_TOLERANCE), Mark::Below);
        assert_eq!(Mark::of(0.0, 0.87, SUCCESS_TOLERANCE), Mark::Below);
        // Far above the paper is no longer a match (LBF NoComm 1.00 against 0.87).
        assert_eq!(Mark::of(1.0, 0.87, SUCCESS_TOLERANCE), Mark::Above);
        assert_eq!(Mark::of(0.92, 0.87, SUCCESS_TOLERANCE), Mark::Within);
        // Episode lengths: 10 % of the paper's either way.
        assert_eq!(tolerance(2, 20.0), 2.0);
        assert_eq!(Mark::of(22.0, 20.0, tolerance(2, 20.0)), Mark::Within);
        assert_eq!(Mark::of(22.5, 20.0, tolerance(2, 20.0)), Mark::Above);
        assert_eq!(Mark::of(17.9, 20.0, tolerance(2, 20.0)), Mark::Below);
        assert_eq!(tolerance(0, 0.7), REWARD_TOLERANCE);
    }

    /// The `| {name} |` row of the section whose heading starts with `heading`.
    fn row_of(md: &str, heading: &str, name: &str) -> String {
        let section = md
            .split("\n## ")
            .find(|s| s.starts_with(heading))
            .unwrap_or_else(|| panic!("no {heading} section:\n{md}"));
        section
            .lines()
            .find(|l| l.starts_with(&format!("| {name} |")))
            .unwrap_or_else(|| panic!("no {name} row under {heading}:\n{md}"))
            .to_owned()
    }

    #[test]
    fn paper_md_marks_each_column_both_ways_and_counts_them() {
        let runs = vec![
            run("closedrooms", "cluster", 0, 1.0),
            run("closedrooms", "cluster", 1, 0.98),
            run("closedrooms", "none", 0, 0.30),
            run("lbf", "none", 0, 0.9),
        ];
        let md = paper_markdown(&runs);
        assert_eq!(
            row_of(&md, "ClosedRooms", "ClusterComm"),
            "| ClusterComm | 0.79 ± 0.01 / 0.82 ✓ | 0.99 ± 0.01 / 0.99 ✓ | 3.00 ± 0.00 / 3.05 ✓ | 2 | 1000 |"
        );
        assert_eq!(
            row_of(&md, "ClosedRooms", "NoComm"),
            "| NoComm | 0.24 / 0.40 ↓ | 0.30 / 0.49 ↓ | 3.00 / 2.60 ↑ | 1 | 1000 |"
        );
        assert_eq!(
            row_of(&md, "ClosedRooms", "LatentComm"),
            "| LatentComm | – / 0.82 | – / 0.99 | – / 3.05 | 0 | – |"
        );
        // Success within, reward far above, episodes far shorter.
        assert_eq!(
            row_of(&md, "Level-based Foraging", "NoComm"),
            "| NoComm | 0.72 / 0.39 ↑ | 0.90 / 0.87 ✓ | 3.00 / 60.29 ↓ | 1 | 1000 |"
        );
        assert!(!md.contains("## Bottleneck"), "{md}");
        assert!(
            md.contains(
                "**Of 3 evaluated cells, within the tolerance: reward 1 (1 above, 1 below), \
                 success 2 (0 above, 1 below), steps 1 (1 above, 1 below); all three in 1.**"
            ),
            "{md}"
        );
        // The runs have no curves: the speed section says so.
        assert!(md.contains("No evaluated run has a training curve"), "{md}");
        // The settings, with the budgets and evaluation episodes of the runs.
        assert!(
            md.contains("## Where our settings differ from the paper's"),
            "{md}"
        );
        assert!(md.contains("`Foraging-2s-8x8-2p-2f-coop`"), "{md}");
        assert!(
            md.contains("ClosedRooms 1000; Level-based Foraging 1000."),
            "{md}"
        );
        assert!(md.contains("with 100 evaluation episodes per run."), "{md}");
    }

    /// The `| {name} |` row of the learning speed table of `heading`.
    fn speed_row(md: &str, heading: &str, name: &str) -> String {
        let speed = md
            .split("\n## Learning speed")
            .nth(1)
            .unwrap_or_else(|| panic!("no learning speed section:\n{md}"));
        let section = speed
            .split("\n### ")
            .find(|s| s.starts_with(heading))
            .unwrap_or_else(|| panic!("no {heading} speed table:\n{md}"));
        section
            .lines()
            .find(|l| l.starts_with(&format!("| {name} |")))
            .unwrap_or_else(|| panic!("no {name} row in the {heading} speed table:\n{md}"))
            .to_owned()
    }

    fn speed(steps: [f64; 2], reached: [bool; 2], auc: f64) -> Option<report::LearningSpeed> {
        Some(report::LearningSpeed {
            steps_to: steps,
            reached,
            auc,
        })
    }

    #[test]
    fn where_nocomm_saturates_the_learning_speed_shows_the_gap() {
        let mut runs = Vec::new();
        let mut speeds = Vec::new();
        for seed in 0..3 {
            let s = seed as f64;
            runs.push(run("lbf", "cluster", seed, 1.0));
            speeds.push(speed(
                [800_000.0 + 10_000.0 * s, 900_000.0 + 10_000.0 * s],
                [true, true],
                0.8,
            ));
            runs.push(run("lbf", "none", seed, 1.0));
            // Never reaches 0.95: its budget, 3M.
            speeds.push(speed(
                [2_000_000.0 + 10_000.0 * s, 3_000_000.0],
                [true, false],
                0.6,
            ));
            runs.push(run("closedrooms", "cluster", seed, 1.0));
            speeds.push(None);
            runs.push(run("closedrooms", "none", seed, 0.5));
            speeds.push(None);
        }
        let md = paper_markdown_with(&runs, &speeds);
        // Evaluation: a tie on success and reward; learning speed: ClusterComm every time.
        assert_eq!(
            row_of(&md, "The paper's finding", "Level-based Foraging"),
            "| Level-based Foraging | +0.05 | 0.00 | 1.00 (saturates) | 0.50 [0.50, 0.50] \
             | 0.50 [0.50, 0.50] | 1.00 [1.00, 1.00] | 1.00 [1.00, 1.00] | 1.00 [1.00, 1.00] \
             | ClusterComm better |"
        );
        // ClosedRooms: the evaluation alone shows it; no curves, no speed estimates.
        assert_eq!(
            row_of(&md, "The paper's finding", "ClosedRooms"),
            "| ClosedRooms | +0.50 | +0.50 | 0.50 | 1.00 [1.00, 1.00] | 1.00 [1.00, 1.00] \
             | – | – | – | ClusterComm better |"
        );
        let speed_md = md
            .split("\n## Learning speed")
            .nth(1)
            .expect("a learning speed section");
        let cc = speed_row(&md, "Level-based Foraging", "ClusterComm");
        // IQM of three values is their mean: 810k and 910k.
        assert!(cc.starts_with("| ClusterComm | 3 | 3/3 | 810 ["), "{cc}");
        assert!(cc.contains("| 3/3 | 910 ["), "{cc}");
        assert!(cc.ends_with("| 0.80 [0.80, 0.80] |"), "{cc}");
        let nc = speed_row(&md, "Level-based Foraging", "NoComm");
        assert!(
            nc.contains("| 0/3 | 3000 [3000, 3000] | 0.60 [0.60, 0.60] |"),
            "{nc}"
        );
        assert!(speed_md.contains("NoComm saturates here (evaluation success 1.00)."));
        assert!(speed_md.contains("NoComm does not saturate here (evaluation success 0.50)."));
    }

    #[test]
    fn a_verdict_needs_an_interval_that_excludes_one_half() {
        let e = |point, lo, hi| Some(stats::Estimate { point, lo, hi });
        assert_eq!(verdict(&[e(0.9, 0.6, 1.0), None]), "ClusterComm better");
        assert_eq!(verdict(&[e(0.1, 0.0, 0.4)]), "NoComm better");
        assert_eq!(verdict(&[e(0.9, 0.6, 1.0), e(0.1, 0.0, 0.4)]), "mixed");
        // An interval touching 0.5 shows nothing.
        assert_eq!(
            verdict(&[e(0.8, 0.5, 1.0), e(0.5, 0.5, 0.5)]),
            "no difference shown"
        );
        assert_eq!(verdict(&[None]), "no difference shown");
    }

    #[test]
    fn paper_md_reads_each_runs_learning_speed_from_its_curve() {
        let dir = tempfile::tempdir().unwrap();
        let mut r = run("lbf", "cluster", 0, 1.0);
        r.run_dir = dir.path().to_path_buf();
        r.env_steps = 400_000;
        std::fs::write(
            dir.path().join(crate::records::CURVE_FILE),
            "env_steps,success_rate,mean_return,episodes\n100000,0.5,0,10\n300000,1.0,0,10\n",
        )
        .unwrap();
        let md = paper_markdown(&[r]);
        // 0.9: 100k + 0.4 / 0.5 · 200k = 260k; 0.95: 100k + 0.45 / 0.5 · 200k = 280k.
        let row = speed_row(&md, "Level-based Foraging", "ClusterComm");
        assert_eq!(
            row,
            "| ClusterComm | 1 | 1/1 | 260 [260, 260] | 1/1 | 280 [280, 280] | 0.75 [0.75, 0.75] |"
        );
    }
}
