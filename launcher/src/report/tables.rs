//! The evaluation tables: mean ± std over seeds, the IQM with its bootstrap interval,
//! commits per cell, as Markdown, CSV and JSON.

use super::*;
use crate::summary::MIXED;

/// Mean and sample standard deviation (`None` below two values).
pub(super) fn mean_std(xs: &[f64]) -> (Option<f64>, Option<f64>) {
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

/// The generator seed of every bootstrap in the reports.
pub(super) const BOOTSTRAP_SEED: u64 = 0x5eed;

/// `0.98 [0.95, 1.00]`: a point estimate and its interval, two decimals.
pub(crate) fn estimate_cell(e: Option<Estimate>) -> String {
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

/// The runs of one method in one environment.
pub(super) struct Cell<'a> {
    pub(super) comm: &'a str,
    /// Sorted by seed.
    pub(super) runs: Vec<&'a RunRecord>,
}

impl Cell<'_> {
    pub(super) fn evaluated(&self) -> Vec<&RunRecord> {
        self.runs
            .iter()
            .copied()
            .filter(|r| r.eval.episodes > 0)
            .collect()
    }
    pub(super) fn stat(&self, f: impl Fn(&EpisodeSummary) -> f64) -> Stat {
        Stat::of(&self.scores(f))
    }
    /// The scores `f` of the evaluated runs, in seed order.
    pub(super) fn scores(&self, f: impl Fn(&EpisodeSummary) -> f64) -> Vec<f64> {
        self.evaluated().iter().map(|r| f(&r.eval)).collect()
    }
    /// The interquartile mean of `f` over the evaluated runs with its 95 % bootstrap
    /// interval ([`stats::BOOTSTRAP_SAMPLES`] resamples, a fixed generator seed so a
    /// report written twice is the same); `None` without an evaluated run.
    pub(super) fn iqm(&self, f: impl Fn(&EpisodeSummary) -> f64) -> Option<Estimate> {
        let xs = self.scores(f);
        (!xs.is_empty()).then(|| stats::iqm_ci(&xs, stats::BOOTSTRAP_SAMPLES, BOOTSTRAP_SEED))
    }
    pub(super) fn mean_env_steps(&self) -> f64 {
        self.runs.iter().map(|r| r.env_steps as f64).sum::<f64>() / self.runs.len().max(1) as f64
    }
    pub(super) fn mean_wall(&self) -> f64 {
        self.runs.iter().map(|r| r.wall_seconds).sum::<f64>() / self.runs.len().max(1) as f64
    }
    /// The distinct commits of the cell's runs, in seed order.
    pub(super) fn commits(&self) -> Vec<&str> {
        distinct(self.runs.iter().map(|r| r.build.commit.as_str()))
    }
    /// The `Commit` column: the commit (`, dirty` when a run was built with uncommitted
    /// changes); where the runs differ, each commit with its seeds, after `mixed: ` when
    /// the commits themselves differ.
    pub(super) fn commit_cell(&self) -> String {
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
pub(super) fn distinct<'a>(items: impl IntoIterator<Item = &'a str>) -> Vec<&'a str> {
    let mut out: Vec<&str> = Vec::new();
    for x in items {
        if !out.contains(&x) {
            out.push(x);
        }
    }
    out
}

/// `seed 2`, `seeds 0, 1`.
pub(super) fn seed_list(seeds: &[u64]) -> String {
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

/// The cells whose runs come from more than one commit, or hold a run whose own
/// processes did ([`MIXED`]), in table order. Each run is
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
    // One commit per cell, and not `mixed`: a run whose env server and agents were
    // built from different commits is refused as two commits in a cell are.
    cells.retain(|c| c.commits.len() > 1 || c.commits.iter().any(|(x, _)| x == MIXED));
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
        "runs built from different commits would be aggregated into one cell \
         (mixed: a run whose env server and agents differ in build):\n{}\n\
         pass --allow-mixed to aggregate them anyway (results.md then lists the commits of \
         each cell), or rerun those runs with one build (delete their folders under {} and \
         run the experiment again)",
        lines.join("\n"),
        out.join("runs").display()
    )
}

pub(super) fn record_commits(runs: &[RunRecord]) -> Vec<MixedCell> {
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
pub(super) struct EnvTable<'a> {
    pub(super) env: &'a str,
    pub(super) cells: Vec<Cell<'a>>,
}

pub(super) fn tables(runs: &[RunRecord]) -> Vec<EnvTable<'_>> {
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
pub(super) fn losses_note(t: &EnvTable<'_>) -> String {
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
pub(super) fn ordered(runs: &[RunRecord]) -> Vec<&RunRecord> {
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
pub(super) struct OrderedMap<'a, V>(&'a [(String, V)]);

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
pub(super) struct MethodJson<'a> {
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
