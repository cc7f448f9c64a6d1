//! The big-team rows: training runs of 8 and 16 LBF players, NoComm against ClusterComm,
//! with the messages' deliveries per lock-step and the CPU each delivery costs.
//!
//! Each agent puts one discrete message per lock-step, carrying all B copies; every other
//! agent hears it, so a ClusterComm lock-step makes N × (N − 1) deliveries and a NoComm
//! one none. [`fill_cpu_per_delivery`] charges a ClusterComm row's CPU per lock-step above
//! the NoComm row of the same team size to those deliveries (what the messages cost, the
//! set encoder's share of the update included); [`targets`] holds the ratios at
//! 16 players. docs/SCALING.md has the same runs at 300k env steps.

use serde::{Deserialize, Serialize};

use super::table::thousands;
use super::{RunCpu, RunRss, Target};

/// The environment of the big-team rows: the one that takes 8 and 16 players.
pub(super) const TEAM_ENV: &str = "lbf";
/// Team sizes of the full bench's big-team rows.
pub(super) const TEAM_SIZES: [usize; 2] = [8, 16];
/// The two methods of each team size, in the rows' order.
pub(super) const TEAM_COMMS: [protocol::CommMode; 2] =
    [protocol::CommMode::None, protocol::CommMode::Cluster];
/// Target at 16 players: ClusterComm's lock-step p50 at most this multiple of NoComm's.
const TARGET_TEAM_LOCKSTEP: f64 = 2.0;
/// Target at 16 players: ClusterComm's training env steps/s at least this share of NoComm's.
const TARGET_TEAM_TRAINING: f64 = 0.5;

/// One big-team training measurement.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct TeamFigure {
    /// Agents N (LBF players).
    pub agents: usize,
    /// Copies B.
    pub copies: usize,
    /// Communication mode (`none` or `cluster`).
    pub comm: String,
    /// Training env steps done.
    pub env_steps: u64,
    /// Training lock-steps done (env steps / copies).
    pub lock_steps: u64,
    /// Seconds of the training phase.
    pub seconds: f64,
    /// Env steps per second over the training phase, updates included (`summary.json`).
    pub training_env_steps_per_sec: f64,
    /// Lock-step latency over the training phase, median, µs.
    pub lockstep_us_p50: f64,
    /// The same, 99th percentile, µs.
    pub lockstep_us_p99: f64,
    /// Actions that missed the env server's deadline.
    pub missed_actions: u64,
    /// Message deliveries per lock-step: the discrete payloads the agents put (their
    /// `counters.json`), each heard by the N − 1 others; N × (N − 1) for ClusterComm, 0
    /// for NoComm.
    pub deliveries_per_lock_step: f64,
    /// Peers' messages the agents heard as silence (not in time), per lock-step, all
    /// agents together.
    pub silences_per_lock_step: f64,
    /// CPU time (user + system, all threads) per training lock-step, µs, updates included.
    pub cpu_us_per_lock_step: RunCpu,
    /// The team's CPU per lock-step (every process) above the NoComm row of the same
    /// size, per delivery, µs; `None` for NoComm or where that row is missing.
    pub cpu_us_per_delivery: Option<f64>,
    /// Peak resident memory of the run's processes.
    pub peak_rss_mb: RunRss,
}

impl TeamFigure {
    /// Every process's CPU per lock-step together, µs.
    pub fn team_cpu_us_per_lock_step(&self) -> f64 {
        self.cpu_us_per_lock_step.env_server + self.cpu_us_per_lock_step.agents.iter().sum::<f64>()
    }

    fn is(&self, agents: usize, comm: protocol::CommMode) -> bool {
        self.agents == agents && self.comm == comm.as_str()
    }
}

/// The NoComm and ClusterComm rows of team size `n`, where both were measured.
fn pair(rows: &[TeamFigure], n: usize) -> Option<(&TeamFigure, &TeamFigure)> {
    let none = rows.iter().find(|f| f.is(n, protocol::CommMode::None))?;
    let cluster = rows.iter().find(|f| f.is(n, protocol::CommMode::Cluster))?;
    Some((none, cluster))
}

/// Sets each talking row's `cpu_us_per_delivery`: its team CPU per lock-step above the
/// NoComm row of its size, over its deliveries per lock-step (`None` without either).
pub(super) fn fill_cpu_per_delivery(rows: &mut [TeamFigure]) {
    let base: Vec<(usize, f64)> = rows
        .iter()
        .filter(|f| f.comm == protocol::CommMode::None.as_str())
        .map(|f| (f.agents, f.team_cpu_us_per_lock_step()))
        .collect();
    for f in rows.iter_mut() {
        let none = base.iter().find(|(n, _)| *n == f.agents).map(|b| b.1);
        f.cpu_us_per_delivery = match none {
            Some(none) if f.deliveries_per_lock_step > 0.0 => {
                Some((f.team_cpu_us_per_lock_step() - none) / f.deliveries_per_lock_step)
            }
            _ => None,
        };
    }
}

/// The targets at 16 players, where both rows were measured: ClusterComm's
/// lock-step p50 over NoComm's, and its training env steps/s over NoComm's.
pub(super) fn targets(rows: &[TeamFigure]) -> Vec<Target> {
    let Some((none, cluster)) = pair(rows, 16) else {
        return Vec::new();
    };
    let lock = cluster.lockstep_us_p50 / none.lockstep_us_p50.max(1e-9);
    let rate = cluster.training_env_steps_per_sec / none.training_env_steps_per_sec.max(1e-9);
    let target = |name: &str, measured: f64, goal: f64, kind: &str, pass: bool| Target {
        name: name.into(),
        agents: 16,
        copies: cluster.copies,
        measured,
        goal,
        kind: kind.into(),
        pass,
        runs_passing: usize::from(pass),
    };
    vec![
        target(
            "LBF lock-step p50, ClusterComm / NoComm",
            lock,
            TARGET_TEAM_LOCKSTEP,
            "max",
            lock <= TARGET_TEAM_LOCKSTEP,
        ),
        target(
            "LBF training env steps/s, ClusterComm / NoComm",
            rate,
            TARGET_TEAM_TRAINING,
            "min_ratio",
            rate >= TARGET_TEAM_TRAINING,
        ),
    ]
}

/// The big-team table (empty without rows), after a blank line.
pub(super) fn table(rows: &[TeamFigure]) -> String {
    if rows.is_empty() {
        return String::new();
    }
    let copies = rows[0].copies;
    let mut o = format!(
        "Big teams ({TEAM_ENV}, {copies} copies, training from scratch, ClusterComm with the set message encoder; deliveries: each agent's one message per lock-step, carrying all copies, heard by the N − 1 others; CPU per delivery: the team's CPU per lock-step above NoComm's at the same size, over the deliveries):\n\n"
    );
    o.push_str("| agents | method | env steps | env steps/s | lock-step p50 / p99 µs | deliveries per lock-step | CPU µs per delivery | CPU µs per lock-step env-server; agents | team CPU µs per lock-step | silences per lock-step | peak RSS MB env-server; largest agent |\n");
    o.push_str("|---:|---|---:|---:|---|---:|---:|---|---:|---:|---|\n");
    for f in rows {
        let method = f
            .comm
            .parse::<protocol::CommMode>()
            .map_or(f.comm.clone(), |c| c.paper_name().to_string());
        let agents = &f.cpu_us_per_lock_step.agents;
        o.push_str(&format!(
            "| {} | {method} | {} | {} | {:.0} / {:.0} | {:.0} | {} | {:.0}; {} | {} | {:.1} | {:.0}; {:.0} |\n",
            f.agents,
            thousands(f.env_steps as f64),
            thousands(f.training_env_steps_per_sec),
            f.lockstep_us_p50,
            f.lockstep_us_p99,
            f.deliveries_per_lock_step,
            f.cpu_us_per_delivery.map_or("–".into(), |x| format!("{x:.1}")),
            f.cpu_us_per_lock_step.env_server,
            spread(agents),
            thousands(f.team_cpu_us_per_lock_step()),
            f.silences_per_lock_step,
            f.peak_rss_mb.env_server,
            f.peak_rss_mb.agents.iter().copied().fold(0.0, f64::max),
        ));
    }
    for n in TEAM_SIZES {
        if let Some((none, cluster)) = pair(rows, n) {
            o.push_str(&format!(
                "\nAt {n} players ClusterComm against NoComm: lock-step p50 {:.2}×, training env steps/s {:.2}×, team CPU per lock-step {:.2}×.\n",
                cluster.lockstep_us_p50 / none.lockstep_us_p50.max(1e-9),
                cluster.training_env_steps_per_sec / none.training_env_steps_per_sec.max(1e-9),
                cluster.team_cpu_us_per_lock_step() / none.team_cpu_us_per_lock_step().max(1e-9),
            ));
        }
    }
    o
}

/// Many agents' CPU per lock-step as `mean (min–max)`.
fn spread(xs: &[f64]) -> String {
    if xs.is_empty() {
        return "–".into();
    }
    let mean = xs.iter().sum::<f64>() / xs.len() as f64;
    let lo = xs.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = xs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    format!("mean {mean:.0} ({lo:.0}–{hi:.0})")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(agents: usize, comm: &str, p50: f64, sps: f64, cpu: f64) -> TeamFigure {
        let deliveries = if comm == "none" {
            0.0
        } else {
            (agents * (agents - 1)) as f64
        };
        TeamFigure {
            agents,
            copies: 64,
            comm: comm.into(),
            env_steps: 1,
            lock_steps: 1,
            seconds: 1.0,
            training_env_steps_per_sec: sps,
            lockstep_us_p50: p50,
            lockstep_us_p99: p50,
            missed_actions: 0,
            deliveries_per_lock_step: deliveries,
            silences_per_lock_step: 0.0,
            cpu_us_per_lock_step: RunCpu {
                env_server: 100.0,
                agents: vec![cpu; agents],
            },
            cpu_us_per_delivery: None,
            peak_rss_mb: RunRss::default(),
        }
    }

    #[test]
    fn a_delivery_costs_the_cpu_above_nocomm_over_the_deliveries() {
        let mut rows = vec![
            row(16, "none", 1800.0, 8000.0, 900.0),
            row(16, "cluster", 9000.0, 2000.0, 3000.0),
            row(8, "cluster", 2000.0, 7000.0, 2000.0),
        ];
        fill_cpu_per_delivery(&mut rows);
        assert_eq!(rows[0].cpu_us_per_delivery, None, "NoComm delivers nothing");
        // 16 × (3000 − 900) µs over 16 × 15 deliveries.
        let x = rows[1].cpu_us_per_delivery.expect("a NoComm row of 16");
        assert!((x - 2100.0 / 15.0).abs() < 1e-9, "{x}");
        assert_eq!(rows[2].cpu_us_per_delivery, None, "no NoComm row of 8");
    }

    #[test]
    fn the_team_targets_compare_clustercomm_with_nocomm_at_16() {
        let mut rows = vec![
            row(16, "none", 1800.0, 8000.0, 900.0),
            row(16, "cluster", 9000.0, 2000.0, 3000.0),
        ];
        fill_cpu_per_delivery(&mut rows);
        let t = targets(&rows);
        assert_eq!(t.len(), 2);
        assert!((t[0].measured - 5.0).abs() < 1e-12 && !t[0].pass, "5× > 2×");
        assert!(
            (t[1].measured - 0.25).abs() < 1e-12 && !t[1].pass,
            "0.25 < 0.5"
        );
        let fast = vec![
            row(16, "none", 1800.0, 8000.0, 900.0),
            row(16, "cluster", 3000.0, 5000.0, 1200.0),
        ];
        let t = targets(&fast);
        assert!(t[0].pass && t[1].pass, "{t:?}");
        assert!(
            targets(&rows[..1]).is_empty(),
            "one method: nothing to compare"
        );
        let table = table(&rows);
        assert!(table.contains("| 16 | ClusterComm |"), "{table}");
        assert!(table.contains("| 240 | 140.0 |"), "{table}");
        assert!(table.contains("lock-step p50 5.00×"), "{table}");
    }
}
