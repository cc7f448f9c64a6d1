//! Fault injection for robustness experiments: kill, restart, pause, delay and drop
//! agents at given training env steps; in open teams, agents that join and leave; and
//! the cost of each in success.
//!
//! Times are training env steps (lock-steps × copies) as the env server counts them, with
//! `k`/`M` suffixes. Kills, restarts and pauses are done by the launcher to the agent
//! processes (SIGKILL; a fresh process with `--resume`; SIGSTOP/SIGCONT). Delays and drops
//! are done inside the agent (`--fault-delay-*`, `--fault-drop-*`), because only the
//! sender can hold back or lose its own messages on a bus it does not own.

use std::path::Path;

use anyhow::{bail, Context, Result};
use bus::{parse_steps, StepWindow};
use runfiles::report::MembershipChange;
use serde::{Deserialize, Serialize};

/// One fault, as given on the command line.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Fault {
    /// `--kill AGENT@T`: SIGKILL at env step `at`; the agent stays away.
    Kill {
        /// Agent id.
        agent: usize,
        /// Env step.
        at: u64,
    },
    /// `--restart AGENT@T`: at env step `at`, kill the agent if it runs and start it again
    /// from its newest checkpoint.
    Restart {
        /// Agent id.
        agent: usize,
        /// Env step.
        at: u64,
    },
    /// `--pause AGENT@FROM..TO`: frozen (SIGSTOP) from `from` to `to`, then SIGCONT.
    Pause {
        /// Agent id.
        agent: usize,
        /// Window in env steps.
        window: StepWindow,
    },
    /// `--delay AGENT=MS[@FROM..TO]`: its outgoing messages and actions leave `ms` late.
    Delay {
        /// Agent id.
        agent: usize,
        /// Milliseconds.
        ms: u64,
        /// Window in env steps.
        window: StepWindow,
    },
    /// `--drop AGENT=P[@FROM..TO]`: a share `p` of its messages is lost.
    Drop {
        /// Agent id.
        agent: usize,
        /// Share lost.
        p: f64,
        /// Window in env steps.
        window: StepWindow,
    },
    /// `--join AGENT@T` (open teams): the agent's process starts at env step `at`.
    Join {
        /// Agent id.
        agent: usize,
        /// Env step.
        at: u64,
    },
    /// `--leave AGENT@T` (open teams): the agent is told to stop (SIGTERM: it saves its
    /// checkpoint and leaves cleanly) at env step `at`.
    Leave {
        /// Agent id.
        agent: usize,
        /// Env step.
        at: u64,
    },
    /// `--kill env@T`: SIGKILL the env server at env step `at`. The launcher restarts it
    /// at once, as after a crash: the new one takes over the run (the agents carry on;
    /// the episodes in flight are cut and counted). No env step passes while it is down.
    #[serde(rename = "kill_env")]
    KillEnv {
        /// Env step.
        at: u64,
    },
    /// `--restart env@T`: at env step `at`, replace the env server by a new process that
    /// takes over the run.
    #[serde(rename = "restart_env")]
    RestartEnv {
        /// Env step.
        at: u64,
    },
}

/// The name that puts a process fault on the env server instead of an agent.
pub const ENV: &str = "env";

fn agent_id(s: &str, flag: &str) -> Result<usize> {
    s.trim()
        .parse()
        .with_context(|| format!("{flag}: {s:?} is not an agent id (0, 1, ...)"))
}

impl Fault {
    /// Parses the value of `--kill`, `--restart`, `--pause`, `--join` or `--leave` (`flag`
    /// names which).
    pub fn parse_at(flag: &str, v: &str) -> Result<Self> {
        let (a, t) = v.split_once('@').with_context(|| {
            format!("--{flag} {v:?}: expected AGENT@ENV_STEPS, e.g. 1@20k (pause: 1@20k..30k)")
        })?;
        if a.trim() == ENV {
            let at = parse_steps(t).map_err(anyhow::Error::msg)?;
            return match flag {
                "kill" => Ok(Fault::KillEnv { at }),
                "restart" => Ok(Fault::RestartEnv { at }),
                _ => bail!(
                    "--{flag} {v:?}: only --kill and --restart take the env server (`env@T`); \
                     no env step passes while it is stopped, so a pause of it could not end \
                     at a step"
                ),
            };
        }
        let agent = agent_id(a, flag)?;
        Ok(match flag {
            "kill" => Fault::Kill {
                agent,
                at: parse_steps(t).map_err(anyhow::Error::msg)?,
            },
            "restart" => Fault::Restart {
                agent,
                at: parse_steps(t).map_err(anyhow::Error::msg)?,
            },
            "join" => Fault::Join {
                agent,
                at: parse_steps(t).map_err(anyhow::Error::msg)?,
            },
            "leave" => Fault::Leave {
                agent,
                at: parse_steps(t).map_err(anyhow::Error::msg)?,
            },
            "pause" => {
                let window: StepWindow = t.parse().map_err(anyhow::Error::msg)?;
                if window.to == u64::MAX {
                    bail!("--pause {v:?}: give the end of the pause, e.g. 1@20k..30k");
                }
                Fault::Pause { agent, window }
            }
            _ => bail!("unknown fault flag --{flag}"),
        })
    }

    /// Parses the value of `--delay` (`AGENT=MS[@FROM..TO]`) or `--drop` (`AGENT=P[@FROM..TO]`).
    pub fn parse_rate(flag: &str, v: &str) -> Result<Self> {
        let (a, rest) = v.split_once('=').with_context(|| {
            format!("--{flag} {v:?}: expected AGENT=VALUE[@FROM..TO], e.g. 1=50@10k..20k")
        })?;
        let agent = agent_id(a, flag)?;
        let (val, window) = match rest.split_once('@') {
            Some((x, w)) => (x, w.parse::<StepWindow>().map_err(anyhow::Error::msg)?),
            None => (rest, StepWindow::ALL),
        };
        Ok(match flag {
            "delay" => Fault::Delay {
                agent,
                ms: val
                    .trim()
                    .parse()
                    .with_context(|| format!("--delay {v:?}: {val:?} is not milliseconds"))?,
                window,
            },
            "drop" => {
                let p: f64 = val
                    .trim()
                    .parse()
                    .with_context(|| format!("--drop {v:?}: {val:?} is not a share"))?;
                if !(0.0..=1.0).contains(&p) {
                    bail!("--drop {v:?}: the share lost must be between 0 and 1");
                }
                Fault::Drop { agent, p, window }
            }
            _ => bail!("unknown fault flag --{flag}"),
        })
    }

    /// The agent the fault hits (`None`: the env server).
    pub fn agent(&self) -> Option<usize> {
        match *self {
            Fault::Kill { agent, .. }
            | Fault::Restart { agent, .. }
            | Fault::Pause { agent, .. }
            | Fault::Delay { agent, .. }
            | Fault::Drop { agent, .. }
            | Fault::Join { agent, .. }
            | Fault::Leave { agent, .. } => Some(agent),
            Fault::KillEnv { .. } | Fault::RestartEnv { .. } => None,
        }
    }

    /// A change of an open team's membership as `(agent, joined, env step)`: a join
    /// (true) or a leave; `None` for the other faults.
    pub fn membership(&self) -> Option<(usize, bool, u64)> {
        match *self {
            Fault::Join { agent, at } => Some((agent, true, at)),
            Fault::Leave { agent, at } => Some((agent, false, at)),
            _ => None,
        }
    }
}

/// Every fault of a run.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FaultPlan {
    /// The faults, in the order given.
    pub faults: Vec<Fault>,
}

impl FaultPlan {
    /// Builds and checks the plan against the team size; at most one delay and one drop per agent.
    pub fn new(faults: Vec<Fault>, agents: usize) -> Result<Self> {
        for f in &faults {
            if let Some(a) = f.agent().filter(|&a| a >= agents) {
                bail!("fault {f:?} names agent {a}, but the run has {agents} agents (0..{agents})");
            }
        }
        for a in 0..agents {
            let delays = faults
                .iter()
                .filter(|f| matches!(f, Fault::Delay { agent, .. } if *agent == a))
                .count();
            let drops = faults
                .iter()
                .filter(|f| matches!(f, Fault::Drop { agent, .. } if *agent == a))
                .count();
            if delays > 1 || drops > 1 {
                bail!("agent {a}: give at most one --delay and one --drop per agent");
            }
        }
        Ok(Self { faults })
    }

    /// Whether there is nothing to inject.
    pub fn is_empty(&self) -> bool {
        self.faults.is_empty()
    }

    /// Checks the joins and leaves against the team: `start` agents (ids `0..start`) at
    /// the start, room for `capacity` (`None`: a fixed team, which takes neither). An
    /// agent joins at most once, and only if it was not there from the start; it leaves
    /// only while it is in the team (from the start or since its join) and at most once.
    pub fn check_team(&self, start: usize, capacity: Option<usize>) -> Result<()> {
        let changes: Vec<(usize, bool, u64)> =
            self.faults.iter().filter_map(Fault::membership).collect();
        let Some(capacity) = capacity else {
            if let Some(f) = self.faults.iter().find(|f| f.membership().is_some()) {
                bail!(
                    "{f:?}: agents join and leave only an open team; give --max-agents (the \
                     team's capacity, lbf only)"
                );
            }
            return Ok(());
        };
        for k in 0..capacity {
            let times = |join: bool| -> Vec<u64> {
                changes
                    .iter()
                    .filter(|c| c.0 == k && c.1 == join)
                    .map(|c| c.2)
                    .collect()
            };
            let (joins, leaves) = (times(true), times(false));
            if joins.len() > 1 || leaves.len() > 1 {
                bail!("agent {k}: give at most one --join and one --leave per agent");
            }
            if k < start && !joins.is_empty() {
                bail!(
                    "--join {k}@{}: agent {k} is in the team from the start (ids 0..{start}); \
                     a joining agent has an id from {start} to {}",
                    joins[0],
                    capacity - 1
                );
            }
            let since = if k < start {
                Some(0)
            } else {
                joins.first().copied()
            };
            if let Some(&left) = leaves.first() {
                match since {
                    None => bail!(
                        "--leave {k}@{left}: agent {k} is not in the team (it starts with ids \
                         0..{start}; add --join {k}@T first)"
                    ),
                    Some(j) if j >= left => bail!(
                        "--leave {k}@{left}: agent {k} joins only at {j}; it must join before it \
                         leaves"
                    ),
                    Some(_) => {}
                }
            }
            // The launcher's own process faults act on a process that is in the team.
            let until = leaves.first().copied().unwrap_or(u64::MAX);
            for f in self.faults.iter().filter(|f| f.agent() == Some(k)) {
                let at = match *f {
                    Fault::Kill { at, .. } | Fault::Restart { at, .. } => at,
                    Fault::Pause { window, .. } => window.from,
                    _ => continue,
                };
                if !since.is_some_and(|s| at >= s && at < until) {
                    let from = since.map_or("never".to_owned(), |s| s.to_string());
                    let to = if until == u64::MAX {
                        "the end".to_owned()
                    } else {
                        until.to_string()
                    };
                    bail!(
                        "{f:?}: agent {k} is not in the team then (it is from {from} to {to}); \
                         kill, restart and pause act on an agent between its join and its leave"
                    );
                }
            }
        }
        Ok(())
    }

    /// The agents whose process starts only at their `--join`.
    pub fn joiners(&self) -> Vec<usize> {
        self.faults
            .iter()
            .filter_map(Fault::membership)
            .filter_map(|(agent, joined, _)| joined.then_some(agent))
            .collect()
    }

    /// Extra flags for agent `k` (its delays and drops).
    pub fn agent_args(&self, k: usize) -> Vec<String> {
        let mut v = Vec::new();
        for f in &self.faults {
            match f {
                Fault::Delay { agent, ms, window } if *agent == k => {
                    v.push(format!("--fault-delay-ms={ms}"));
                    v.push(format!("--fault-delay-window={window}"));
                }
                Fault::Drop { agent, p, window } if *agent == k => {
                    v.push(format!("--fault-drop={p}"));
                    v.push(format!("--fault-drop-window={window}"));
                }
                _ => {}
            }
        }
        v
    }

    /// The process actions (kill/restart/pause/resume) in env-step order.
    pub fn actions(&self) -> Vec<Action> {
        let mut v = Vec::new();
        for f in &self.faults {
            let mut act = |at, what| {
                v.push(Action {
                    at,
                    agent: f.agent(),
                    what,
                })
            };
            match *f {
                Fault::Kill { at, .. } => act(at, ActionKind::Kill),
                Fault::Restart { at, .. } => act(at, ActionKind::Restart),
                Fault::Join { at, .. } => act(at, ActionKind::Join),
                Fault::Leave { at, .. } => act(at, ActionKind::Leave),
                Fault::Pause { window, .. } => {
                    act(window.from, ActionKind::Stop);
                    act(window.to, ActionKind::Cont);
                }
                Fault::KillEnv { at } => act(at, ActionKind::Kill),
                Fault::RestartEnv { at } => act(at, ActionKind::Restart),
                Fault::Delay { .. } | Fault::Drop { .. } => {}
            }
        }
        v.sort_by_key(|a| a.at);
        v
    }

    /// The windows of training env steps during which each fault was in effect, given the
    /// run's end (kills last until a restart of the same agent, or the end; a join or a
    /// leave lasts `transition`, the episode length in env steps: by then every copy has
    /// started an episode with the new team). `seen` holds the joins and leaves as the
    /// env server saw them (`summary.json` "membership"): a change starts there rather
    /// than when the launcher acted (a process takes a moment to start or stop).
    pub fn windows(
        &self,
        end: u64,
        transition: u64,
        seen: &[MembershipChange],
    ) -> Vec<(String, StepWindow)> {
        let seen_at = |agent: usize, joined: bool, at: u64| {
            seen.iter()
                .find(|c| c.agent == agent && c.joined == joined && c.env_steps >= at)
                .map_or(at, |c| c.env_steps)
        };
        let mut out = Vec::new();
        for f in &self.faults {
            let (name, w) = match *f {
                Fault::Kill { agent, at } => {
                    let back = self
                        .faults
                        .iter()
                        .filter_map(|g| match *g {
                            Fault::Restart { agent: a, at: r } if a == agent && r > at => Some(r),
                            _ => None,
                        })
                        .min()
                        .unwrap_or(end);
                    (
                        format!("kill agent {agent} at {at}"),
                        StepWindow { from: at, to: back },
                    )
                }
                Fault::Restart { agent, at } => (
                    format!("restart agent {agent} at {at}"),
                    StepWindow {
                        from: at,
                        to: at.saturating_add(1),
                    },
                ),
                // The env server is down between two env steps: the cost is in the
                // episodes around it (those in flight were cut).
                Fault::KillEnv { at } | Fault::RestartEnv { at } => (
                    format!(
                        "{} the env server at {at}",
                        if matches!(f, Fault::KillEnv { .. }) {
                            "kill"
                        } else {
                            "restart"
                        }
                    ),
                    StepWindow {
                        from: at,
                        to: at.saturating_add(1),
                    },
                ),
                Fault::Pause { agent, window } => (format!("pause agent {agent} {window}"), window),
                Fault::Delay { agent, ms, window } => {
                    (format!("delay agent {agent} by {ms} ms {window}"), window)
                }
                Fault::Drop { agent, p, window } => (
                    format!("drop {p} of agent {agent}'s messages {window}"),
                    window,
                ),
                Fault::Join { agent, at } | Fault::Leave { agent, at } => {
                    let joined = f.membership().is_some_and(|m| m.1);
                    let from = seen_at(agent, joined, at);
                    let what = if joined { "join" } else { "leave" };
                    (
                        format!("{what} agent {agent} at {at} (seen at {from})"),
                        StepWindow {
                            from,
                            to: from.saturating_add(transition),
                        },
                    )
                }
            };
            let w = StepWindow {
                from: w.from.min(end),
                to: w.to.min(end),
            };
            out.push((name, w));
        }
        out
    }
}

/// A process action of the launcher.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Action {
    /// Env step at which to act.
    pub at: u64,
    /// Agent id (`None`: the env server).
    pub agent: Option<usize>,
    /// What to do.
    pub what: ActionKind,
}

/// What the launcher does to an agent process (kill and restart: or to the env server,
/// whose new process takes over the run).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActionKind {
    /// SIGKILL.
    Kill,
    /// SIGKILL if running, then a new process with `--resume`.
    Restart,
    /// SIGSTOP.
    Stop,
    /// SIGCONT.
    Cont,
    /// Start the agent's process (it was not running).
    Join,
    /// SIGTERM: the agent saves its checkpoint and leaves.
    Leave,
}

/// Success of the training episodes before, during and after one fault.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FaultCost {
    /// The fault in words.
    pub fault: String,
    /// Env steps `[from, to)` it was in effect.
    pub from: u64,
    /// End of the window.
    pub to: u64,
    /// Training success rate (episodes, rate) in the window of equal length before it.
    pub before: (u64, f64),
    /// During it.
    pub during: (u64, f64),
    /// In the window of equal length after it.
    pub after: (u64, f64),
}

/// Training episodes as (env step at the end, success), from `episodes.csv`.
pub fn training_episodes(path: &Path, copies: usize) -> Result<Vec<(u64, bool)>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        if f.len() < 4 || f[1] != "train" {
            continue;
        }
        let (Ok(step), Ok(succ)) = (f[0].parse::<u64>(), f[3].parse::<u8>()) else {
            bail!(
                "{} line {}: not a whole row: {line:?}",
                path.display(),
                i + 1
            );
        };
        out.push((step * copies as u64, succ == 1));
    }
    Ok(out)
}

/// The cost of each fault in training success (`transition`: see [`FaultPlan::windows`]).
pub fn costs(
    plan: &FaultPlan,
    episodes: &[(u64, bool)],
    end: u64,
    transition: u64,
    seen: &[MembershipChange],
) -> Vec<FaultCost> {
    let rate = |a: u64, b: u64| {
        let in_w: Vec<bool> = episodes
            .iter()
            .filter(|(s, _)| *s >= a && *s < b)
            .map(|e| e.1)
            .collect();
        let n = in_w.len() as u64;
        let r = if n == 0 {
            f64::NAN
        } else {
            in_w.iter().filter(|&&x| x).count() as f64 / n as f64
        };
        (n, r)
    };
    plan.windows(end, transition, seen)
        .into_iter()
        .map(|(fault, w)| {
            // A point-like fault (a restart) is judged over 5% of the run around it.
            let len = (w.to - w.from).max(end / 20).max(1);
            let to = w.to.max(w.from + 1);
            FaultCost {
                fault,
                from: w.from,
                to: w.to,
                before: rate(w.from.saturating_sub(len), w.from),
                during: rate(w.from, to),
                after: rate(to, to.saturating_add(len)),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_every_fault_flag() {
        assert_eq!(
            Fault::parse_at("kill", "1@20k").unwrap(),
            Fault::Kill {
                agent: 1,
                at: 20_000
            }
        );
        assert_eq!(
            Fault::parse_at("pause", "0@10k..15k").unwrap(),
            Fault::Pause {
                agent: 0,
                window: StepWindow {
                    from: 10_000,
                    to: 15_000
                }
            }
        );
        assert_eq!(
            Fault::parse_rate("delay", "1=50").unwrap(),
            Fault::Delay {
                agent: 1,
                ms: 50,
                window: StepWindow::ALL
            }
        );
        assert_eq!(
            Fault::parse_rate("drop", "0=0.5@1M..").unwrap(),
            Fault::Drop {
                agent: 0,
                p: 0.5,
                window: StepWindow {
                    from: 1_000_000,
                    to: u64::MAX
                }
            }
        );
        for (flag, bad) in [
            ("kill", "1"),
            ("kill", "x@5"),
            ("pause", "1@10k.."),
            ("drop", "1=1.5"),
            ("delay", "1@50"),
            ("delay", "1=fast"),
        ] {
            let r = if flag == "kill" || flag == "pause" {
                Fault::parse_at(flag, bad)
            } else {
                Fault::parse_rate(flag, bad)
            };
            assert!(r.is_err(), "--{flag} {bad}");
        }
    }

    #[test]
    fn plan_checks_agents_and_makes_args_and_actions() {
        let faults = vec![
            Fault::parse_at("pause", "1@10k..20k").unwrap(),
            Fault::parse_at("kill", "0@5k").unwrap(),
            Fault::parse_rate("drop", "1=0.25@1k..2k").unwrap(),
        ];
        assert!(FaultPlan::new(faults.clone(), 1).is_err());
        let p = FaultPlan::new(faults, 2).unwrap();
        assert_eq!(
            p.agent_args(1),
            ["--fault-drop=0.25", "--fault-drop-window=1000..2000"]
        );
        assert!(p.agent_args(0).is_empty());
        let a: Vec<(u64, Option<usize>, ActionKind)> = p
            .actions()
            .iter()
            .map(|a| (a.at, a.agent, a.what))
            .collect();
        assert_eq!(
            a,
            [
                (5_000, Some(0), ActionKind::Kill),
                (10_000, Some(1), ActionKind::Stop),
                (20_000, Some(1), ActionKind::Cont)
            ]
        );
        let two_drops = vec![
            Fault::parse_rate("drop", "1=0.25").unwrap(),
            Fault::parse_rate("drop", "1=0.5").unwrap(),
        ];
        assert!(FaultPlan::new(two_drops, 2).is_err());
    }

    #[test]
    fn costs_compare_before_during_after() {
        let p = FaultPlan::new(
            vec![
                Fault::parse_at("kill", "1@100").unwrap(),
                Fault::parse_at("restart", "1@200").unwrap(),
            ],
            2,
        )
        .unwrap();
        // Success before 100, failure while killed, success after 200.
        let eps: Vec<(u64, bool)> = (0..300).map(|s| (s, !(100..200).contains(&s))).collect();
        let c = costs(&p, &eps, 300, 10, &[]);
        assert_eq!(c[0].fault, "kill agent 1 at 100");
        assert_eq!((c[0].from, c[0].to), (100, 200));
        assert_eq!(c[0].before, (100, 1.0));
        assert_eq!(c[0].during, (100, 0.0));
        assert_eq!(c[0].after, (100, 1.0));
        assert_eq!(c[1].during.0, 1);
    }

    #[test]
    fn joins_and_leaves_are_checked_against_the_team() {
        let plan = |v: &[(&str, &str)]| {
            let f = v
                .iter()
                .map(|(flag, x)| Fault::parse_at(flag, x).unwrap())
                .collect();
            FaultPlan::new(f, 4).unwrap()
        };
        let ok = plan(&[("join", "2@10k"), ("leave", "1@20k"), ("leave", "2@30k")]);
        ok.check_team(2, Some(4)).unwrap();
        assert_eq!(ok.joiners(), [2]);
        let kinds: Vec<(u64, Option<usize>, ActionKind)> = ok
            .actions()
            .iter()
            .map(|a| (a.at, a.agent, a.what))
            .collect();
        assert_eq!(
            kinds,
            [
                (10_000, Some(2), ActionKind::Join),
                (20_000, Some(1), ActionKind::Leave),
                (30_000, Some(2), ActionKind::Leave)
            ]
        );
        for (bad, why) in [
            (plan(&[("join", "1@10k")]), "in the team from the start"),
            (plan(&[("leave", "3@10k")]), "is not in the team"),
            (
                plan(&[("join", "2@20k"), ("leave", "2@10k")]),
                "must join before",
            ),
            (
                plan(&[("join", "2@1k"), ("join", "2@2k")]),
                "at most one --join",
            ),
            (
                plan(&[("restart", "2@5k"), ("join", "2@10k")]),
                "not in the team then",
            ),
            (
                plan(&[("leave", "1@5k"), ("kill", "1@6k")]),
                "not in the team then",
            ),
            (plan(&[("pause", "3@1k..2k")]), "not in the team then"),
        ] {
            let e = bad.check_team(2, Some(4)).unwrap_err().to_string();
            assert!(e.contains(why), "{e}");
        }
        let fixed = plan(&[("join", "2@10k")]).check_team(2, None).unwrap_err();
        assert!(fixed.to_string().contains("--max-agents"), "{fixed}");
        // A join is judged over the episode length after the env server saw it.
        let seen = |agent, joined, env_steps| MembershipChange {
            agent,
            joined,
            env_steps,
            ..Default::default()
        };
        let w = ok.windows(
            100_000,
            1_000,
            &[seen(2, true, 10_500), seen(1, false, 20_100)],
        );
        assert_eq!(w[0].0, "join agent 2 at 10000 (seen at 10500)");
        assert_eq!((w[0].1.from, w[0].1.to), (10_500, 11_500));
        assert_eq!((w[1].1.from, w[2].1.from), (20_100, 30_000));
    }

    #[test]
    fn reads_training_episodes_in_env_steps() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("episodes.csv");
        std::fs::write(
            &p,
            "step,phase,copy,success,steps,mean_return\n3,train,0,1,3,0.8\n4,eval,0,0,3,0.1\n5,train,1,0,5,0.0\n",
        )
        .unwrap();
        assert_eq!(
            training_episodes(&p, 16).unwrap(),
            [(48, true), (80, false)]
        );
        std::fs::write(&p, "step,phase,copy,success\nx,train,0,1\n").unwrap();
        assert!(training_episodes(&p, 16).is_err());
    }
}
