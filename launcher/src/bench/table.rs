//! The human form of the report: Markdown tables.

use super::BenchReport;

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

impl BenchReport {
    /// The figures as Markdown tables, the machine first and the targets last.
    pub fn table(&self) -> String {
        let m = &self.machine;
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
        o.push_str(&format!(
            "Raw zenoh round trip, 2 processes on loopback, one in flight ({} timed; {} B out, {} B back): p50 {:.0} µs, p99 {:.0} µs; CPU per round trip: pinger {:.1} µs, echo {}\n\n",
            self.zenoh_rtt.samples,
            self.zenoh_rtt.ping_bytes,
            self.zenoh_rtt.pong_bytes,
            self.zenoh_rtt_us_p50,
            self.zenoh_rtt_us_p99,
            self.zenoh_rtt_cpu_us_per_round_trip.pinger,
            us_list(&self.zenoh_rtt_cpu_us_per_round_trip.echoes)
        ));
        o.push_str(&format!(
            "Raw zenoh fan-out round trip, one ping to each of {} echo processes until all replied ({} timed, same bytes): p50 {:.0} µs, p99 {:.0} µs (the bus's own floor for a lock-step of {} agents); CPU per round: pinger {:.1} µs, echoes {}\n\n",
            self.zenoh_fanout.echoes,
            self.zenoh_fanout.samples,
            self.zenoh_fanout_us_p50,
            self.zenoh_fanout_us_p99,
            self.zenoh_fanout.echoes,
            self.zenoh_fanout_cpu_us_per_round_trip.pinger,
            us_list(&self.zenoh_fanout_cpu_us_per_round_trip.echoes)
        ));
        o.push_str(&format!(
            "Acting only ({}, comm {}, fresh agents in the evaluation phase, nobody learns; \"in echo round trips\": each process's CPU per lock-step over the echo's CPU per raw round trip, {:.1} µs):\n\n",
            self.env,
            self.comm,
            self.zenoh_rtt_cpu_us_per_round_trip
                .echoes
                .first()
                .copied()
                .unwrap_or(0.0)
        ));
        o.push_str("| agents | copies | lock-steps | lock-step p50 µs | lock-step p99 µs | env steps/s | missed actions | CPU µs per lock-step env-server; agents | the same in echo round trips | peak RSS MB env-server; agents |\n");
        o.push_str("|---:|---:|---:|---:|---:|---:|---:|---|---|---|\n");
        for f in &self.acting {
            o.push_str(&format!(
                "| {} | {} | {} | {:.0} | {:.0} | {} | {} | {:.0}; {} | {:.1}; {} | {:.0}; {} |\n",
                f.agents,
                f.copies,
                thousands(f.lock_steps as f64),
                f.lockstep_us_p50,
                f.lockstep_us_p99,
                thousands(f.acting_env_steps_per_sec),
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
        o.push_str("| agents | copies | env steps | env steps/s | PPO update ms, median (per agent) | updates per agent | time in updates | lock-step p50 / p99 µs | CPU µs per env step env-server; agents | peak RSS MB env-server; agents |\n");
        o.push_str("|---:|---:|---:|---:|---|---|---:|---|---|---|\n");
        for f in &self.training {
            o.push_str(&format!(
                "| {} | {} | {} | {} | {:.1} ({}) | {} | {:.0}% | {:.0} / {:.0} | {:.1}; {} | {:.0}; {} |\n",
                f.agents,
                f.copies,
                thousands(f.env_steps as f64),
                thousands(f.training_env_steps_per_sec),
                f.ppo_update_ms,
                f.ppo_update_ms_per_agent
                    .iter()
                    .map(|x| format!("{x:.1}"))
                    .collect::<Vec<_>>()
                    .join(" / "),
                f.updates_per_agent
                    .iter()
                    .map(|x| x.to_string())
                    .collect::<Vec<_>>()
                    .join(" / "),
                f.update_share * 100.0,
                f.lockstep_us_p50,
                f.lockstep_us_p99,
                f.cpu_us_per_env_step.env_server,
                f.cpu_us_per_env_step
                    .agents
                    .iter()
                    .map(|x| format!("{x:.1}"))
                    .collect::<Vec<_>>()
                    .join(" / "),
                f.peak_rss_mb.env_server,
                mbs(&f.peak_rss_mb.agents)
            ));
        }
        let p = &self.peak_rss_mb;
        o.push_str(&format!(
            "\nPeak resident memory (VmHWM), largest over the runs: launcher {:.0} MB, env-server {:.0} MB, agent {:.0} MB\n\n",
            p.launcher, p.env_server, p.agent
        ));
        o.push_str("| target | agents | copies | measured | goal | result |\n");
        o.push_str("|---|---:|---:|---:|---:|---|\n");
        for t in &self.targets {
            let (measured, goal) = if t.kind == "max" {
                (format!("{:.2}×", t.measured), format!("≤ {:.2}×", t.goal))
            } else {
                (thousands(t.measured), format!("≥ {}", thousands(t.goal)))
            };
            o.push_str(&format!(
                "| {} | {} | {} | {measured} | {goal} | {} |\n",
                t.name,
                t.agents,
                t.copies,
                if t.pass { "pass" } else { "FAIL" }
            ));
        }
        if let Some(f) = self
            .acting
            .iter()
            .find(|f| f.agents == self.zenoh_fanout.echoes && f.copies == 16)
        {
            o.push_str(&format!(
                "\nLock-step p50 at {} agents, 16 copies, against the bus's fan-out floor: {:.2}× ({:.0} / {:.0} µs); the fan-out floor against the round trip: {:.2}×.\n",
                f.agents,
                f.lockstep_us_p50 / self.zenoh_fanout_us_p50.max(1e-9),
                f.lockstep_us_p50,
                self.zenoh_fanout_us_p50,
                self.zenoh_fanout_us_p50 / self.zenoh_rtt_us_p50.max(1e-9)
            ));
        }
        o.push_str(&format!("\nWall time {:.0} s.", self.wall_seconds));
        o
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
