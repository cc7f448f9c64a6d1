//! The human form of the report: Markdown tables.

use super::{BaselineReport, BenchReport, Figures, Range};

/// `1234567.8` → `1,234,568`.
pub(super) fn thousands(x: f64) -> String {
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

/// `[12.34, 5.0]` → `12.3 / 5.0 µs`.
pub(super) fn us_list(xs: &[f64]) -> String {
    format!("{} µs", tenths(xs))
}

/// `[12.34, 5.0]` → `12.3 / 5.0`.
fn tenths(xs: &[f64]) -> String {
    xs.iter()
        .map(|x| format!("{x:.1}"))
        .collect::<Vec<_>>()
        .join(" / ")
}

/// A median and, with several runs, its range.
fn range(r: &Range, several: bool, fmt: fn(f64) -> String) -> String {
    if several {
        format!("{} ({}–{})", fmt(r.median), fmt(r.min), fmt(r.max))
    } else {
        fmt(r.median)
    }
}

/// One decimal of µs or ms.
fn one(x: f64) -> String {
    format!("{x:.1}")
}

/// Whole µs.
fn whole(x: f64) -> String {
    format!("{x:.0}")
}

impl BenchReport {
    /// Figure `get` of the medians, and with several runs its range: `74` or `74 (70–81)`;
    /// `–` where the figure is missing.
    fn cell(&self, get: impl Fn(&Figures) -> Option<f64>, fmt: impl Fn(f64) -> String) -> String {
        let Some(m) = get(&self.figures) else {
            return "–".into();
        };
        match (get(&self.spread.min), get(&self.spread.max)) {
            (Some(lo), Some(hi)) if self.repeat > 1 => {
                format!("{} ({}–{})", fmt(m), fmt(lo), fmt(hi))
            }
            _ => fmt(m),
        }
    }

    /// This build against the baseline, figure by figure.
    fn baseline_table(&self, b: &BaselineReport) -> String {
        let several = self.repeat > 1;
        let mut o = format!(
            "\nAgainst the baseline {} (its own `launcher bench`, {}{}); ratio = this build / the baseline: above 1 is better for env steps/s, below 1 for the others:\n\n",
            b.bin_dir.display(),
            if several {
                format!("{} runs, each after one of this build's", self.repeat)
            } else {
                "run after this build's".into()
            },
            if several { "; medians (min–max)" } else { "" }
        );
        o.push_str("| figure | agents | copies | this build | baseline | ratio |\n");
        o.push_str("|---|---:|---:|---:|---:|---:|\n");
        for c in &b.comparison {
            let fmt: fn(f64) -> String = if c.figure.ends_with("_ms") {
                one
            } else {
                thousands
            };
            let opt = |x: Option<u64>| x.map_or("–".into(), |x| x.to_string());
            o.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} |\n",
                c.label,
                opt(c.agents),
                opt(c.copies),
                range(&c.current, several, fmt),
                c.baseline
                    .as_ref()
                    .map_or("–".into(), |r| range(r, several, fmt)),
                c.ratio.map_or("–".into(), |r| format!("{r:.2}×"))
            ));
        }
        o
    }

    /// The figures as Markdown tables, the machine first and the targets last.
    pub fn table(&self) -> String {
        let m = &self.machine;
        let fig = &self.figures;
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
        if self.repeat > 1 {
            o.push_str(&format!(
                "Every figure is the median of {} runs; (min–max) after the main ones gives their range (the JSON has every figure's range and every run).\n\n",
                self.repeat
            ));
        }
        if fig.zenoh_rtt.samples > 0 {
            self.bus_and_runs(&mut o);
            if !fig.team.is_empty() {
                o.push('\n');
            }
        }
        o.push_str(&super::team::table(&fig.team));
        self.peak_and_targets(&mut o);
        if let Some(b) = &self.baseline {
            o.push_str(&self.baseline_table(b));
        }
        o.push_str(&format!("\nWall time {:.0} s.", self.wall_seconds));
        o
    }

    /// The round trips and the acting and training tables.
    fn bus_and_runs(&self, o: &mut String) {
        let fig = &self.figures;
        let rtt = &fig.zenoh_rtt_cpu_us_per_round_trip;
        o.push_str(&format!(
            "Raw zenoh round trip, 2 processes on loopback, one in flight ({} timed; {} B out, {} B back): p50 {} µs, p99 {} µs; CPU per round trip: pinger {} µs, echo {} µs\n\n",
            fig.zenoh_rtt.samples,
            fig.zenoh_rtt.ping_bytes,
            fig.zenoh_rtt.pong_bytes,
            self.cell(|f| Some(f.zenoh_rtt_us_p50), whole),
            self.cell(|f| Some(f.zenoh_rtt_us_p99), whole),
            self.cell(|f| Some(f.zenoh_rtt_cpu_us_per_round_trip.pinger), one),
            self.cell(
                |f| f.zenoh_rtt_cpu_us_per_round_trip.echoes.first().copied(),
                one
            ),
        ));
        o.push_str(&format!(
            "Raw zenoh fan-out round trip, one ping to each of {} echo processes until all replied ({} timed, same bytes): p50 {} µs, p99 {} µs (the bus's own floor for a lock-step of {} agents); CPU per round: pinger {} µs, echoes {}\n\n",
            fig.zenoh_fanout.echoes,
            fig.zenoh_fanout.samples,
            self.cell(|f| Some(f.zenoh_fanout_us_p50), whole),
            self.cell(|f| Some(f.zenoh_fanout_us_p99), whole),
            fig.zenoh_fanout.echoes,
            self.cell(|f| Some(f.zenoh_fanout_cpu_us_per_round_trip.pinger), one),
            us_list(&fig.zenoh_fanout_cpu_us_per_round_trip.echoes)
        ));
        o.push_str(&format!(
            "Acting only ({}, comm {}, fresh agents in the evaluation phase, nobody learns; \"in echo round trips\": each process's CPU per lock-step over the echo's CPU per raw round trip, {:.1} µs):\n\n",
            self.env,
            self.comm,
            rtt.echoes.first().copied().unwrap_or(0.0)
        ));
        o.push_str("| agents | copies | lock-steps | lock-step p50 µs | lock-step p99 µs | env steps/s | missed actions | CPU µs per lock-step env-server; agents | the same in echo round trips | peak RSS MB env-server; agents |\n");
        o.push_str("|---:|---:|---:|---:|---:|---:|---:|---|---|---|\n");
        for (i, f) in fig.acting.iter().enumerate() {
            let row = |f: &Figures| f.acting.get(i).cloned();
            o.push_str(&format!(
                "| {} | {} | {} | {} | {} | {} | {} | {:.0}; {} | {:.1}; {} | {:.0}; {} |\n",
                f.agents,
                f.copies,
                thousands(f.lock_steps as f64),
                self.cell(|g| row(g).map(|r| r.lockstep_us_p50), whole),
                self.cell(|g| row(g).map(|r| r.lockstep_us_p99), whole),
                self.cell(|g| row(g).map(|r| r.acting_env_steps_per_sec), thousands),
                f.missed_actions,
                f.cpu_us_per_lock_step.env_server,
                mbs(&f.cpu_us_per_lock_step.agents),
                f.cpu_multiple_of_echo.env_server,
                tenths(&f.cpu_multiple_of_echo.agents),
                f.peak_rss_mb.env_server,
                mbs(&f.peak_rss_mb.agents)
            ));
        }
        o.push_str(&format!(
            "\nTraining ({}, comm {}, defaults of `launcher up`; 4 agents: the first rollouts of `launcher up --agents 4 --env {}`):\n\n",
            self.env, self.comm, self.env
        ));
        o.push_str("| agents | copies | env steps | env steps/s | PPO update ms, median; per agent | updates per agent | time in updates | lock-step p50 / p99 µs | CPU µs per env step env-server; agents | peak RSS MB env-server; agents |\n");
        o.push_str("|---:|---:|---:|---:|---|---|---:|---|---|---|\n");
        for (i, f) in fig.training.iter().enumerate() {
            let row = |f: &Figures| f.training.get(i).cloned();
            o.push_str(&format!(
                "| {} | {} | {} | {} | {}; {} | {} | {:.0}% | {:.0} / {:.0} | {:.1}; {} | {:.0}; {} |\n",
                f.agents,
                f.copies,
                thousands(f.env_steps as f64),
                self.cell(|g| row(g).map(|r| r.training_env_steps_per_sec), thousands),
                self.cell(|g| row(g).map(|r| r.ppo_update_ms), one),
                tenths(&f.ppo_update_ms_per_agent),
                f.updates_per_agent
                    .iter()
                    .map(|x| x.to_string())
                    .collect::<Vec<_>>()
                    .join(" / "),
                f.update_share * 100.0,
                f.lockstep_us_p50,
                f.lockstep_us_p99,
                f.cpu_us_per_env_step.env_server,
                tenths(&f.cpu_us_per_env_step.agents),
                f.peak_rss_mb.env_server,
                mbs(&f.peak_rss_mb.agents)
            ));
        }
    }

    /// The rest of the table (after [`Self::bus_and_runs`] and the big-team rows).
    fn peak_and_targets(&self, o: &mut String) {
        let fig = &self.figures;
        let p = &fig.peak_rss_mb;
        o.push_str(&format!(
            "\nPeak resident memory (VmHWM), largest over the runs: launcher {:.0} MB, env-server {:.0} MB, agent {:.0} MB\n\n",
            p.launcher, p.env_server, p.agent
        ));
        let several = self.repeat > 1;
        if several {
            o.push_str("| target | agents | copies | measured (median) | goal | result | runs that met it |\n");
            o.push_str("|---|---:|---:|---:|---:|---|---:|\n");
        } else {
            o.push_str("| target | agents | copies | measured | goal | result |\n");
            o.push_str("|---|---:|---:|---:|---:|---|\n");
        }
        for t in &self.targets {
            let (measured, goal) = if t.kind == "max" {
                (format!("{:.2}×", t.measured), format!("≤ {:.2}×", t.goal))
            } else if t.kind == "min_ratio" {
                (format!("{:.2}×", t.measured), format!("≥ {:.2}×", t.goal))
            } else {
                (thousands(t.measured), format!("≥ {}", thousands(t.goal)))
            };
            o.push_str(&format!(
                "| {} | {} | {} | {measured} | {goal} | {} |",
                t.name,
                t.agents,
                t.copies,
                if t.pass { "pass" } else { "FAIL" }
            ));
            if several {
                o.push_str(&format!(" {} of {} |", t.runs_passing, self.repeat));
            }
            o.push('\n');
        }
        if let Some(f) = fig
            .acting
            .iter()
            .find(|f| f.agents == fig.zenoh_fanout.echoes && f.copies == 16)
        {
            o.push_str(&format!(
                "\nLock-step p50 at {} agents, 16 copies, against the bus's fan-out floor: {:.2}× ({:.0} / {:.0} µs); the fan-out floor against the round trip: {:.2}×.\n",
                f.agents,
                f.lockstep_us_p50 / fig.zenoh_fanout_us_p50.max(1e-9),
                f.lockstep_us_p50,
                fig.zenoh_fanout_us_p50,
                fig.zenoh_fanout_us_p50 / fig.zenoh_rtt_us_p50.max(1e-9)
            ));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn thousands_groups_digits() {
        assert_eq!(thousands(0.4), "0");
        assert_eq!(thousands(999.0), "999");
        assert_eq!(thousands(1000.0), "1,000");
        assert_eq!(thousands(1_234_567.8), "1,234,568");
        assert_eq!(thousands(-12_345.0), "-12,345");
        assert_eq!(thousands(f64::NAN), "–");
    }
}
