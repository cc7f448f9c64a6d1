//! `--baseline BIN_DIR`: the same bench with another build's binaries, figure by figure.
//!
//! The baseline runs through its own `launcher`: `BIN_DIR/launcher bench --json --bin-dir
//! BIN_DIR …`, whose JSON this module reads. Driving the baseline's `env-server` and
//! `agent` from this launcher instead would tie it to their flags, their protocol and their
//! `env-stats.json` (an older build may lack `--eval-seconds`, speak an older payload
//! format or miss fields of the report), and its round trip would ping this build's echo;
//! its own launcher knows how to run and measure them all. The cost: each build is measured
//! as its own bench measures, and a figure an older bench does not measure (the 4-agent
//! training row, the echo's CPU) is missing for it. The keys read here
//! ([`COMPARED`]) have been in every bench's JSON since the first one; a missing key gives
//! no ratio instead of an error.

use std::os::unix::fs::PermissionsExt;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use serde::Serialize;
use serde_json::Value;

use super::stats::{combine, Pick};
use super::{BenchArgs, Plan};

/// The binaries a baseline folder must hold.
const BINARIES: [&str; 3] = ["launcher", "env-server", "agent"];

/// How a compared figure is found in a report and which way is better.
struct Compared {
    /// `None`: a top-level figure; else the array of rows (`acting`, `training`) holding it,
    /// one row per agents × copies.
    rows: Option<&'static str>,
    /// Its key (a number, or a per-process object `{env_server, agents}`, summed).
    key: &'static str,
    /// What the table calls it.
    label: &'static str,
    /// Whether a higher figure is better.
    higher_is_better: bool,
}

/// The figures compared with the baseline, in the table's order within each row.
const COMPARED: [Compared; 6] = [
    Compared {
        rows: None,
        key: "zenoh_rtt_us_p50",
        label: "raw zenoh round trip p50, µs",
        higher_is_better: false,
    },
    Compared {
        rows: Some("acting"),
        key: "lockstep_us_p50",
        label: "acting lock-step p50, µs",
        higher_is_better: false,
    },
    Compared {
        rows: Some("acting"),
        key: "acting_env_steps_per_sec",
        label: "acting env steps/s",
        higher_is_better: true,
    },
    Compared {
        rows: Some("acting"),
        key: "cpu_us_per_lock_step",
        label: "acting CPU µs per lock-step, all processes",
        higher_is_better: false,
    },
    Compared {
        rows: Some("training"),
        key: "training_env_steps_per_sec",
        label: "training env steps/s",
        higher_is_better: true,
    },
    Compared {
        rows: Some("training"),
        key: "ppo_update_ms",
        label: "PPO update ms, median",
        higher_is_better: false,
    },
];

/// A figure's median over the runs and its range.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Range {
    /// The median.
    pub median: f64,
    /// The smallest value.
    pub min: f64,
    /// The largest value.
    pub max: f64,
}

/// One figure of this build against the baseline.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Comparison {
    /// Its key in the reports (`acting[].lockstep_us_p50`, …; a per-process CPU figure is
    /// summed over the processes).
    pub figure: String,
    /// What the table calls it.
    pub label: String,
    /// Agents N of the row (`None` for a top-level figure).
    pub agents: Option<u64>,
    /// Copies B of the row.
    pub copies: Option<u64>,
    /// Whether a higher figure is better (env steps/s) or a lower one (latency, time, CPU).
    pub higher_is_better: bool,
    /// This build's figure over its runs.
    pub current: Range,
    /// The baseline's, where its reports have it.
    pub baseline: Option<Range>,
    /// Median over median, this build / the baseline ([`ratio`]).
    pub ratio: Option<f64>,
}

/// What the baseline measured.
#[derive(Clone, Debug, Serialize)]
pub struct BaselineReport {
    /// The folder of its binaries.
    pub bin_dir: PathBuf,
    /// The command of each of its runs (a fresh `--dir` is added per run).
    pub command: Vec<String>,
    /// Every figure of its reports, the median over its runs (its own keys).
    pub median: Value,
    /// Every figure's minimum over its runs.
    pub min: Value,
    /// Every figure's maximum over its runs.
    pub max: Value,
    /// Each run's report, as its launcher printed it.
    pub runs: Vec<Value>,
    /// The compared figures, this build against the baseline.
    pub comparison: Vec<Comparison>,
}

/// `current / baseline` where both are finite and the baseline is positive.
pub(super) fn ratio(current: f64, baseline: f64) -> Option<f64> {
    (current.is_finite() && baseline.is_finite() && baseline > 0.0).then(|| current / baseline)
}

/// The baseline's launcher and the flags its runs get.
pub(super) struct Baseline {
    bin_dir: PathBuf,
    launcher: PathBuf,
    args: Vec<String>,
}

impl Baseline {
    /// Checks `bin_dir` (every binary there, its launcher has a bench) and chooses the
    /// flags of its runs: this bench's, as far as its launcher knows them. A flag it lacks
    /// is an error where the user gave it, and left out (its own default) otherwise.
    pub(super) fn new(bin_dir: &Path, a: &BenchArgs, plan: &Plan) -> Result<Self> {
        let missing: Vec<&str> = BINARIES
            .into_iter()
            .filter(|b| !is_executable(&bin_dir.join(b)))
            .collect();
        if !missing.is_empty() {
            bail!(
                "--baseline {}: no executable {} in it (it needs the launcher, env-server and \
                 agent binaries of the build to compare with, e.g. target/release of a \
                 `cargo build --release --workspace --bins` of that build)",
                bin_dir.display(),
                missing.join(", ")
            );
        }
        let launcher = bin_dir.join("launcher");
        let out = Command::new(&launcher)
            .args(["bench", "--help"])
            .stdin(Stdio::null())
            .output()
            .with_context(|| format!("running {} bench --help", launcher.display()))?;
        if !out.status.success() {
            bail!(
                "--baseline {}: `launcher bench --help` failed ({}): {}",
                bin_dir.display(),
                out.status,
                String::from_utf8_lossy(&out.stderr).trim()
            );
        }
        let help = String::from_utf8_lossy(&out.stdout);
        let mut args: Vec<String> = vec!["bench".into(), "--json".into()];
        let mut pass = |flag: &str, value: Option<String>, given: bool| -> Result<()> {
            if has_flag(&help, flag) {
                args.push(flag.into());
                args.extend(value);
            } else if given {
                bail!(
                    "--baseline {}: its `launcher bench` has no {flag} flag (an older build): \
                     leave {flag} out to compare with it",
                    bin_dir.display()
                );
            } else {
                eprintln!(
                    "bench: the baseline's `launcher bench` has no {flag}: it runs with its own default"
                );
            }
            Ok(())
        };
        pass("--bin-dir", Some(bin_dir.display().to_string()), true)?;
        if a.quick {
            pass("--quick", None, true)?;
        }
        pass(
            "--comm",
            Some(a.comm.to_string()),
            a.comm != protocol::CommMode::Cluster,
        )?;
        pass(
            "--acting-seconds",
            Some(plan.acting_seconds.to_string()),
            a.acting_seconds.is_some(),
        )?;
        pass(
            "--train-steps",
            Some(plan.train_steps.to_string()),
            a.train_steps.is_some(),
        )?;
        pass("--pings", Some(plan.pings.to_string()), a.pings.is_some())?;
        if let Some(sizes) = &a.team {
            let sizes: Vec<String> = sizes.iter().map(|n| n.to_string()).collect();
            pass("--team", Some(sizes.join(",")), true)?;
        }
        if a.team_steps.is_some() {
            pass("--team-steps", Some(plan.team_steps.to_string()), true)?;
        }
        if a.team_only {
            pass("--team-only", None, true)?;
        }
        if let Some(c) = &a.zenoh_config {
            pass("--zenoh-config", Some(c.display().to_string()), true)?;
        }
        Ok(Self {
            bin_dir: bin_dir.to_path_buf(),
            launcher,
            args,
        })
    }

    /// The command line of a run, without its `--dir`.
    fn command(&self) -> Vec<String> {
        std::iter::once(self.launcher.display().to_string())
            .chain(self.args.iter().cloned())
            .collect()
    }

    /// One run of the baseline's bench in `dir` (a new folder); its progress goes to our
    /// stderr, its JSON report is returned.
    pub(super) fn run(&self, dir: &Path, label: &str, cancel: &AtomicBool) -> Result<Value> {
        eprintln!(
            "bench{label}: the baseline: {} --dir {}",
            self.command().join(" "),
            dir.display()
        );
        let mut cmd = Command::new(&self.launcher);
        crate::child::die_with_launcher(&mut cmd);
        cmd.args(&self.args)
            .arg("--dir")
            .arg(dir)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit());
        // The thread layout this launcher chose for itself is not the user's: the baseline's
        // launcher picks its own, as it would if started by hand.
        if std::env::var("ZENOH_RUNTIME").is_ok_and(|v| v == bus::LOCKSTEP_RUNTIME) {
            cmd.env_remove("ZENOH_RUNTIME");
        }
        let mut child = cmd
            .spawn()
            .with_context(|| format!("starting {}", self.launcher.display()))?;
        let mut stdout = child.stdout.take().context("the baseline's stdout")?;
        let reader = std::thread::spawn(move || {
            let mut s = String::new();
            std::io::Read::read_to_string(&mut stdout, &mut s).map(|_| s)
        });
        let mut interrupted = None;
        let status = loop {
            if let Some(status) = child.try_wait()? {
                break status;
            }
            if cancel.load(Ordering::Relaxed) && interrupted.is_none() {
                // Its own launcher stops its children on SIGINT, as at a Ctrl-C.
                // SAFETY: kill only sends a signal to the child we started.
                unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGINT) };
                interrupted = Some(Instant::now());
            }
            if interrupted.is_some_and(|t| t.elapsed() > Duration::from_secs(20)) {
                let _ = child.kill();
            }
            std::thread::sleep(Duration::from_millis(100));
        };
        let out = reader
            .join()
            .map_err(|_| anyhow::anyhow!("reading the baseline's output panicked"))?
            .context("reading the baseline's output")?;
        if interrupted.is_some() {
            bail!("interrupted");
        }
        if !status.success() {
            bail!(
                "the baseline's bench failed ({status}; its messages are above): {} --dir {}",
                self.command().join(" "),
                dir.display()
            );
        }
        parse_report(&out)
    }

    /// The baseline's part of the report: its `runs` combined, and compared with this
    /// build's figures (`current`: the medians, minima and maxima as JSON).
    pub(super) fn report(&self, runs: Vec<Value>, current: [&Value; 3]) -> BaselineReport {
        let refs: Vec<&Value> = runs.iter().collect();
        let [median, min, max] = [Pick::Median, Pick::Min, Pick::Max].map(|p| combine(&refs, p));
        let comparison = compare(current, [&median, &min, &max]);
        BaselineReport {
            bin_dir: self.bin_dir.clone(),
            command: self.command(),
            median,
            min,
            max,
            runs,
            comparison,
        }
    }
}

fn is_executable(p: &Path) -> bool {
    std::fs::metadata(p).is_ok_and(|m| m.is_file() && m.permissions().mode() & 0o111 != 0)
}

/// Whether clap's help text `help` lists `flag` (not merely a longer flag it begins).
fn has_flag(help: &str, flag: &str) -> bool {
    help.match_indices(flag).any(|(i, _)| {
        help[i + flag.len()..]
            .chars()
            .next()
            .is_none_or(|c| !(c.is_alphanumeric() || c == '-' || c == '_'))
    })
}

/// The JSON object a `launcher bench --json` printed (whatever came before its `{`).
fn parse_report(out: &str) -> Result<Value> {
    let start = out.find('{').with_context(|| {
        format!(
            "the baseline's bench printed no JSON report:\n{}",
            out.trim()
        )
    })?;
    let v: Value = serde_json::from_str(out[start..].trim())
        .context("the baseline's bench printed something other than one JSON object")?;
    if !v.get("acting").is_some_and(Value::is_array) {
        bail!("the baseline's bench report has no acting figures: is it a launcher bench report?");
    }
    Ok(v)
}

/// Figure `key` of `report`: top level, or in the row of `rows` with these agents and
/// copies; a per-process object (`{env_server, agents: […]}`) is summed.
fn figure(report: &Value, rows: Option<&str>, row: (u64, u64), key: &str) -> Option<f64> {
    let node = match rows {
        None => report,
        Some(rows) => report.get(rows)?.as_array()?.iter().find(|r| {
            r.get("agents").and_then(Value::as_u64) == Some(row.0)
                && r.get("copies").and_then(Value::as_u64) == Some(row.1)
        })?,
    };
    let x = node.get(key)?;
    if let Some(x) = x.as_f64() {
        return Some(x);
    }
    let agents: Option<f64> = x.get("agents")?.as_array()?.iter().map(Value::as_f64).sum();
    Some(x.get("env_server")?.as_f64()? + agents?)
}

/// The figures of [`COMPARED`] for every row of this build's report, against the
/// baseline's same rows. `current` and `baseline` are each [median, min, max] reports.
fn compare(current: [&Value; 3], baseline: [&Value; 3]) -> Vec<Comparison> {
    let mut out = Vec::new();
    for (i, c) in COMPARED.iter().enumerate() {
        let rows: Vec<Option<(u64, u64)>> = match c.rows {
            None => vec![None],
            Some(rows) => current[0]
                .get(rows)
                .and_then(Value::as_array)
                .map(|a| {
                    a.iter()
                        .filter_map(|r| {
                            Some(Some((
                                r.get("agents")?.as_u64()?,
                                r.get("copies")?.as_u64()?,
                            )))
                        })
                        .collect()
                })
                .unwrap_or_default(),
        };
        for row in rows {
            let at = row.unwrap_or((0, 0));
            let range = |r: [&Value; 3]| -> Option<Range> {
                Some(Range {
                    median: figure(r[0], c.rows, at, c.key)?,
                    min: figure(r[1], c.rows, at, c.key)?,
                    max: figure(r[2], c.rows, at, c.key)?,
                })
            };
            let Some(cur) = range(current) else {
                continue;
            };
            let base = range(baseline);
            out.push((
                i,
                Comparison {
                    figure: match c.rows {
                        None => c.key.to_string(),
                        Some(rows) => format!("{rows}[].{}", c.key),
                    },
                    label: c.label.into(),
                    agents: row.map(|r| r.0),
                    copies: row.map(|r| r.1),
                    higher_is_better: c.higher_is_better,
                    current: cur,
                    baseline: base,
                    ratio: base.and_then(|b| ratio(cur.median, b.median)),
                },
            ));
        }
    }
    // Row by row: the round trip first, then each acting row's figures, then training's.
    out.sort_by_key(|(i, x)| {
        (
            COMPARED[*i].rows == Some("training"),
            x.agents,
            x.copies,
            *i,
        )
    });
    out.into_iter().map(|(_, x)| x).collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn the_ratio_is_current_over_baseline() {
        assert_eq!(ratio(150.0, 100.0), Some(1.5));
        assert_eq!(ratio(50.0, 200.0), Some(0.25));
        assert_eq!(ratio(1.0, 0.0), None, "no baseline figure");
        assert_eq!(ratio(f64::NAN, 1.0), None);
        assert_eq!(ratio(1.0, f64::INFINITY), None);
    }

    #[test]
    fn help_lists_a_flag_only_as_a_whole_word() {
        let help = "  --quick\n  --comm <COMM>\n  --acting-seconds <SECONDS>\n  --pings-x\n";
        assert!(has_flag(help, "--quick"));
        assert!(has_flag(help, "--comm"));
        assert!(has_flag(help, "--acting-seconds"));
        assert!(!has_flag(help, "--acting"), "only a longer flag begins so");
        assert!(!has_flag(help, "--pings"));
        assert!(!has_flag(help, "--zenoh-config"));
    }

    #[test]
    fn reports_are_found_in_what_a_bench_printed() {
        let v = parse_report("note\n{\"acting\": [], \"x\": 1}\n").expect("a report");
        assert_eq!(v["x"], 1);
        assert!(parse_report("nothing").is_err());
        assert!(
            parse_report("{\"training\": []}").is_err(),
            "no acting figures"
        );
    }

    /// A report of this build (new keys included) and an older one (no fan-out, no CPU
    /// figures, no 4-agent training row).
    fn reports() -> (Value, Value) {
        let current = json!({
            "zenoh_rtt_us_p50": 40.0,
            "zenoh_rtt_cpu_us_per_round_trip": {"pinger": 20.0, "echoes": [15.0]},
            "acting": [
                {"agents": 2, "copies": 16, "lockstep_us_p50": 80.0,
                 "acting_env_steps_per_sec": 200000.0,
                 "cpu_us_per_lock_step": {"env_server": 50.0, "agents": [45.0, 55.0]}}
            ],
            "training": [
                {"agents": 2, "copies": 64, "training_env_steps_per_sec": 60000.0, "ppo_update_ms": 50.0},
                {"agents": 4, "copies": 64, "training_env_steps_per_sec": 20000.0, "ppo_update_ms": 90.0}
            ]
        });
        let older = json!({
            "zenoh_rtt_us_p50": 50.0,
            "acting": [
                {"agents": 2, "copies": 64, "lockstep_us_p50": 130.0},
                {"agents": 2, "copies": 16, "lockstep_us_p50": 100.0,
                 "acting_env_steps_per_sec": 160000.0}
            ],
            "training": [
                {"agents": 2, "copies": 64, "training_env_steps_per_sec": 40000.0, "ppo_update_ms": 100.0}
            ]
        });
        (current, older)
    }

    #[test]
    fn figures_are_compared_row_by_row_and_missing_ones_give_no_ratio() {
        let (current, older) = reports();
        let c = compare([&current; 3], [&older; 3]);
        let find = |fig: &str, row: Option<(u64, u64)>| {
            c.iter()
                .find(|x| x.figure == fig && x.agents.zip(x.copies) == row)
                .unwrap_or_else(|| panic!("{fig} {row:?} in {c:#?}"))
        };
        let rtt = find("zenoh_rtt_us_p50", None);
        assert_eq!(rtt.ratio, Some(0.8));
        assert!(!rtt.higher_is_better);
        // Rows match by agents and copies, not by position.
        let lock = find("acting[].lockstep_us_p50", Some((2, 16)));
        assert_eq!(lock.baseline.map(|b| b.median), Some(100.0));
        assert_eq!(lock.ratio, Some(0.8));
        let sps = find("acting[].acting_env_steps_per_sec", Some((2, 16)));
        assert_eq!(sps.ratio, Some(1.25));
        assert!(sps.higher_is_better);
        // CPU is summed over the processes; the older report has none.
        let cpu = find("acting[].cpu_us_per_lock_step", Some((2, 16)));
        assert_eq!(cpu.current.median, 150.0);
        assert_eq!((cpu.baseline, cpu.ratio), (None, None));
        assert_eq!(
            find("training[].training_env_steps_per_sec", Some((2, 64))).ratio,
            Some(1.5)
        );
        assert_eq!(
            find("training[].ppo_update_ms", Some((2, 64))).ratio,
            Some(0.5)
        );
        let job = find("training[].training_env_steps_per_sec", Some((4, 64)));
        assert_eq!(
            (job.baseline, job.ratio),
            (None, None),
            "a row the older bench lacks"
        );
        // Ordered row by row: the round trip, acting's figures, then training's.
        assert_eq!(c[0].figure, "zenoh_rtt_us_p50");
        assert_eq!(c[1].figure, "acting[].lockstep_us_p50");
        assert_eq!(c.len(), 1 + 3 + 2 * 2);
        assert!(c[4..].iter().all(|x| x.figure.starts_with("training")));
    }

    #[test]
    fn the_baseline_runs_combine_into_medians_and_ranges() {
        let (current, older) = reports();
        let mut faster = older.clone();
        faster["zenoh_rtt_us_p50"] = json!(30.0);
        let mut slower = older.clone();
        slower["zenoh_rtt_us_p50"] = json!(80.0);
        let b = Baseline {
            bin_dir: PathBuf::from("/old"),
            launcher: PathBuf::from("/old/launcher"),
            args: vec!["bench".into(), "--json".into()],
        };
        let r = b.report(vec![older, faster, slower], [&current; 3]);
        assert_eq!(r.median["zenoh_rtt_us_p50"], 50.0);
        assert_eq!(r.command, vec!["/old/launcher", "bench", "--json"]);
        let rtt = &r.comparison[0];
        assert_eq!(
            rtt.baseline,
            Some(Range {
                median: 50.0,
                min: 30.0,
                max: 80.0
            })
        );
        assert_eq!(rtt.ratio, Some(0.8));
    }
}
