//! The paper's grid (`launcher experiment --preset paper`): its six configurations, the
//! seeds each cell gets, the published numbers of Tables 1 and 2 (Müller et al.,
//! ClusterComm, ICAART 2024), and `paper.md`, which puts ours beside them.

use std::fmt;
use std::str::FromStr;

use anyhow::{bail, Context, Result};

use crate::report::{self, method_name, RunRecord};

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

/// Seeds of a paper cell: 10, as in the paper, for ClosedRooms, 2-agent Bottleneck and
/// the cheap Random baseline; 5 for the other learned cells.
pub fn paper_seed_count(env: &str, comm: &str) -> u64 {
    if comm == "random" || env == "closedrooms" || env == "bottleneck:2" {
        10
    } else {
        5
    }
}

/// How close our mean success rate must come to the paper's: within this much below it,
/// or above it.
pub const SUCCESS_TOLERANCE: f64 = 0.05;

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

/// [`report::Stat`] of one field over the evaluated runs.
fn ours(runs: &[&RunRecord], f: impl Fn(&RunRecord) -> f64) -> report::Stat {
    report::Stat::of(&runs.iter().map(|r| f(r)).collect::<Vec<_>>())
}

/// Whether a mean success rate reproduces the paper's ([`SUCCESS_TOLERANCE`]).
pub fn within(ours: f64, paper: f64) -> bool {
    ours >= paper - SUCCESS_TOLERANCE - 1e-9
}

/// `paper.md`: for every configuration of the paper that `runs` cover, its six rows with
/// our mean ± std over seeds beside the paper's number for reward, success rate and
/// episode length, and a mark: ✓ where our mean success rate is within
/// [`SUCCESS_TOLERANCE`] below the paper's or above it, ✗ where it is not, – without an
/// evaluated run. Ends with the count of cells within the tolerance.
pub fn paper_markdown(runs: &[RunRecord]) -> String {
    let mut out = String::from("# Ours beside the paper (Tables 1 and 2)\n\n");
    out.push_str(&format!(
        "Each cell: ours as mean ± sample std over the seeds (evaluation of the trained \
         policies, then over seeds) / the paper's number. ✓: our mean success rate is at \
         most {SUCCESS_TOLERANCE} below the paper's, or above it; ✗: it is not; –: no \
         evaluated run.\n"
    ));
    let (mut hit, mut total) = (0, 0);
    for env in PAPER_ENVS {
        let mine: Vec<&RunRecord> = runs
            .iter()
            .filter(|r| r.env == env && r.eval.episodes > 0)
            .collect();
        if mine.is_empty() {
            continue;
        }
        out.push_str(&format!("\n## {}\n\n", report::env_heading(env)));
        out.push_str("| Algorithm | Rew. ours / paper | Succ. ours / paper | Steps ours / paper | Seeds | Env steps | ✓ |\n");
        out.push_str("|:---|---:|---:|---:|---:|---:|:---:|\n");
        for p in PUBLISHED.iter().filter(|p| p.env == env) {
            let cell: Vec<&RunRecord> = mine.iter().copied().filter(|r| r.comm == p.comm).collect();
            let rew = ours(&cell, |r| r.eval.mean_reward);
            let succ = ours(&cell, |r| r.eval.success_rate);
            let steps = ours(&cell, |r| r.eval.mean_steps);
            let show = |o: &report::Stat, paper: f64, prec: usize| {
                format!("{} / {}", o.cell(), report::fixed(paper, prec))
            };
            let mark = match succ.mean() {
                Some(m) => {
                    total += 1;
                    if within(m, p.success) {
                        hit += 1;
                        "✓"
                    } else {
                        "✗"
                    }
                }
                None => "–",
            };
            let env_steps = if cell.is_empty() {
                "–".to_owned()
            } else {
                format!(
                    "{:.0}",
                    cell.iter().map(|r| r.env_steps as f64).sum::<f64>() / cell.len() as f64
                )
            };
            out.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} |\n",
                method_name(p.comm),
                show(&rew, p.reward, 2),
                show(&succ, p.success, if p.success == 0.008 { 3 } else { 2 }),
                show(&steps, p.steps, 2),
                cell.len(),
                env_steps,
                mark
            ));
        }
    }
    out.push_str(&format!(
        "\n**{hit} of {total} evaluated cells are within the tolerance.**\n"
    ));
    out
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
    fn the_paper_plan_gives_ten_seeds_where_the_paper_and_random_need_them() {
        let p = SeedPlan::Paper;
        assert_eq!(p.for_cell("closedrooms", "cluster"), 0..10);
        assert_eq!(p.for_cell("bottleneck:2", "none"), 0..10);
        assert_eq!(p.for_cell("lbf", "random"), 0..10);
        assert_eq!(p.for_cell("lbf", "cluster"), 0..5);
        assert_eq!(p.for_cell("bottleneck:4", "latent"), 0..5);
        assert_eq!(SeedPlan::Range(3..4).for_cell("lbf", "none"), 3..4);
    }

    #[test]
    fn the_tolerance_is_five_points_below_or_anything_above() {
        assert!(within(0.95, 0.99));
        assert!(within(0.94, 0.99));
        assert!(!within(0.93, 0.99));
        assert!(within(1.0, 0.49));
        assert!(!within(0.0, 0.87));
    }

    #[test]
    fn paper_md_marks_each_cell_and_counts_the_hits() {
        let runs = vec![
            run("closedrooms", "cluster", 0, 1.0),
            run("closedrooms", "cluster", 1, 0.98),
            run("closedrooms", "none", 0, 0.30),
            run("lbf", "none", 0, 0.9),
        ];
        let md = paper_markdown(&runs);
        let line = |name: &str, env_heading: &str| -> String {
            let section = md
                .split("\n## ")
                .find(|s| s.starts_with(env_heading))
                .unwrap_or_else(|| panic!("no {env_heading} section:\n{md}"));
            section
                .lines()
                .find(|l| l.starts_with(&format!("| {name} |")))
                .unwrap_or_else(|| panic!("no {name} row:\n{md}"))
                .to_owned()
        };
        let cc = line("ClusterComm", "ClosedRooms");
        assert!(cc.contains("0.99 ± 0.01 / 0.99"), "{cc}");
        assert!(cc.ends_with("| 2 | 1000 | ✓ |"), "{cc}");
        let nc = line("NoComm", "ClosedRooms");
        assert!(nc.contains("0.30 / 0.49") && nc.ends_with("✗ |"), "{nc}");
        let lat = line("LatentComm", "ClosedRooms");
        assert!(
            lat.contains("– / 0.99") && lat.ends_with("| 0 | – | – |"),
            "{lat}"
        );
        assert!(line("NoComm", "Level-based Foraging").ends_with("✓ |"));
        // Bottleneck has no run: no section.
        assert!(!md.contains("## Bottleneck"), "{md}");
        assert!(md.contains("**2 of 3 evaluated cells"), "{md}");
    }
}
