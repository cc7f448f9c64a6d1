//! Compact run records (`launcher compact`): what the reports need of an experiment's
//! finished runs, small enough to commit, so that `launcher experiment --report-only`
//! rebuilds the tables and curves from them alone.
//!
//! Per run folder `runs/<env>/<comm>/seed-<s>/` a record keeps:
//!
//! - `config.json` and `summary.json`, as they are (the tables, the commit, the losses);
//! - `curve.csv`: the training curve already binned ([`report::training_curve`] with
//!   [`report::CURVE_BINS`] bins), in place of the env server's `episodes.csv` (one row per
//!   episode, megabytes); the reports read it when `episodes.csv` is absent;
//! - `agent-<k>/metrics.csv`: the columns [`KEPT_COLUMNS`] of each agent's metrics, at
//!   most [`KEPT_ROWS`] rows spread evenly over the run (the last row always kept).

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};

use crate::report::{self, CurvePoint};
use runfiles::metrics::MetricsTable;

/// The `metrics.csv` columns a record keeps: the x axis, the communication metrics of the
/// figures, and the learning signals that show a collapse.
pub const KEPT_COLUMNS: [&str; 10] = [
    "global_step",
    "update",
    "charts/success_rate",
    "policy/entropy",
    "losses/value_loss",
    "losses/approx_kl",
    "comm/message_entropy",
    "comm/index_churn",
    "comm/bytes_msg",
    "comm/bytes_latent",
];

/// The most `metrics.csv` rows a record keeps per agent.
pub const KEPT_ROWS: usize = 50;

/// The file a record keeps its binned training curve in.
pub const CURVE_FILE: &str = "curve.csv";

/// What [`compact`] wrote.
#[derive(Debug, Default)]
pub struct Compacted {
    /// Run folders written.
    pub runs: usize,
    /// Finished-looking folders left out, with the reason.
    pub skipped: Vec<(PathBuf, String)>,
    /// Bytes written.
    pub bytes: u64,
}

/// Writes the compact record of every finished run (a `summary.json` with an evaluation)
/// under `from/runs/` to the same place under `to/runs/`, replacing what was there.
pub fn compact(from: &Path, to: &Path) -> Result<Compacted> {
    if from == to {
        bail!("compact writes the records somewhere else: give another destination");
    }
    let runs = report::scan_runs(from)
        .with_context(|| format!("reading the runs of {}", from.display()))?;
    if runs.is_empty() {
        bail!(
            "{} holds no finished run (expected runs/<env>/<comm>/seed-<s>/summary.json)",
            from.display()
        );
    }
    let mut out = Compacted::default();
    for r in &runs {
        if r.eval.episodes == 0 {
            out.skipped
                .push((r.run_dir.clone(), "not evaluated".to_owned()));
            continue;
        }
        let rel = r
            .run_dir
            .strip_prefix(from)
            .with_context(|| format!("{} is not under {}", r.run_dir.display(), from.display()))?;
        let dest = to.join(rel);
        match compact_run(&r.run_dir, &dest) {
            Ok(bytes) => {
                out.runs += 1;
                out.bytes += bytes;
            }
            Err(e) => out.skipped.push((r.run_dir.clone(), format!("{e:#}"))),
        }
    }
    Ok(out)
}

/// The record of one run folder into `dest`; returns the bytes written.
pub fn compact_run(run_dir: &Path, dest: &Path) -> Result<u64> {
    std::fs::create_dir_all(dest).with_context(|| format!("creating {}", dest.display()))?;
    let mut bytes = 0;
    for f in ["config.json", "summary.json"] {
        let data = std::fs::read(run_dir.join(f))
            .with_context(|| format!("reading {}", run_dir.join(f).display()))?;
        report::write_atomic(&dest.join(f), &data)?;
        bytes += data.len() as u64;
    }
    let curve = report::training_curve(run_dir, report::CURVE_BINS)?;
    let text = curve_csv(&curve);
    report::write_atomic(&dest.join(CURVE_FILE), text.as_bytes())?;
    bytes += text.len() as u64;
    for k in 0.. {
        let m = run_dir.join(format!("agent-{k}")).join("metrics.csv");
        if !m.is_file() {
            break;
        }
        let text = reduce_metrics(&m)?;
        let d = dest.join(format!("agent-{k}"));
        std::fs::create_dir_all(&d).with_context(|| format!("creating {}", d.display()))?;
        report::write_atomic(&d.join("metrics.csv"), text.as_bytes())?;
        bytes += text.len() as u64;
    }
    Ok(bytes)
}

/// A binned curve as `env_steps,success_rate,mean_return,episodes` rows (rates and returns
/// to 6 decimals: far below what a figure shows, and half the bytes).
pub fn curve_csv(curve: &[CurvePoint]) -> String {
    let mut s = String::from("env_steps,success_rate,mean_return,episodes\n");
    for p in curve {
        s.push_str(&format!(
            "{},{:.6},{:.6},{}\n",
            p.env_steps, p.success_rate, p.mean_return, p.episodes
        ));
    }
    s
}

/// Reads a [`curve_csv`] file.
pub fn read_curve(path: &Path) -> Result<Vec<CurvePoint>> {
    let mut rd =
        csv::Reader::from_path(path).with_context(|| format!("reading {}", path.display()))?;
    let mut out = Vec::new();
    for (i, row) in rd.deserialize::<CurvePoint>().enumerate() {
        out.push(row.with_context(|| format!("{} row {}", path.display(), i + 2))?);
    }
    Ok(out)
}

/// The [`KEPT_COLUMNS`] of a `metrics.csv` (those it has), thinned to [`KEPT_ROWS`] rows.
fn reduce_metrics(path: &Path) -> Result<String> {
    let t = MetricsTable::read(path).with_context(|| format!("reading {}", path.display()))?;
    if t.column("global_step").is_none() {
        bail!("{} has no global_step column", path.display());
    }
    // A row cut short by a killed writer is left out, as the reports do.
    Ok(t.to_csv(&KEPT_COLUMNS, &thin(t.len(), KEPT_ROWS)))
}

/// At most `max` indices of `0..n`, spread evenly, the last one always among them.
fn thin(n: usize, max: usize) -> Vec<usize> {
    if n <= max {
        return (0..n).collect();
    }
    let mut v: Vec<usize> = (1..=max).map(|j| (j * n).div_ceil(max) - 1).collect();
    v.dedup();
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(path: &Path, text: &str) {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(path, text).unwrap();
    }

    /// A finished run folder with `episodes` training episodes and `updates` rows.
    fn fake_run(dir: &Path, updates: usize) {
        let cfg = crate::run::test_config_json(16, 4000, 3);
        write(&dir.join("config.json"), &cfg.to_string());
        let summary = serde_json::json!({
            "env": "closedrooms", "agents": 2, "comm": "cluster", "seed": 3,
            "env_steps": 4000, "wall_seconds": 2.0, "env_steps_per_sec": 2000.0,
            "eval": {"episodes": 10, "mean_reward": 0.5, "success_rate": 0.9, "mean_steps": 3.0},
        });
        write(&dir.join("summary.json"), &summary.to_string());
        let mut eps = String::from("step,phase,copy,success,mean_return,length\n");
        for s in 0..250u64 {
            eps.push_str(&format!(
                "{s},train,{},{},{},3\n",
                s % 16,
                u8::from(s % 3 == 0),
                s as f64 / 250.0
            ));
        }
        eps.push_str("250,eval,0,1,0.9,3\n");
        write(&dir.join("episodes.csv"), &eps);
        for k in 0..2 {
            let mut m = String::from(
                "global_step,update,losses/value_loss,comm/message_entropy,charts/SPS,time/wall_s\n",
            );
            for u in 1..=updates {
                m.push_str(&format!("{},{u},0.{u},{}.5,1000,{u}\n", u * 512, k + 1));
            }
            write(&dir.join(format!("agent-{k}/metrics.csv")), &m);
        }
    }

    #[test]
    fn thinning_spreads_and_keeps_the_last() {
        assert_eq!(thin(3, 50), [0, 1, 2]);
        let t = thin(1000, 50);
        assert_eq!(t.len(), 50);
        assert_eq!(t.last(), Some(&999));
        assert!(t.windows(2).all(|w| w[1] > w[0] && w[1] - w[0] == 20));
        assert_eq!(thin(0, 50), Vec::<usize>::new());
    }

    #[test]
    fn a_record_rebuilds_the_same_tables_and_curves() {
        let from = tempfile::tempdir().unwrap();
        let to = tempfile::tempdir().unwrap();
        let run = from.path().join("runs/closedrooms/cluster/seed-3");
        fake_run(&run, 120);
        // An unfinished cell is not a record.
        write(
            &from.path().join("runs/closedrooms/none/seed-0/config.json"),
            "{}",
        );
        let c = compact(from.path(), to.path()).unwrap();
        assert_eq!(c.runs, 1);
        let rec = to.path().join("runs/closedrooms/cluster/seed-3");
        assert!(!rec.join("episodes.csv").exists());
        assert!(c.bytes > 0 && c.bytes < 20_000, "{} bytes", c.bytes);

        // The same curve and the same table rows from the record as from the run.
        let want = report::training_curve(&run, report::CURVE_BINS).unwrap();
        let got = report::training_curve(&rec, report::CURVE_BINS).unwrap();
        assert_eq!(got.len(), want.len());
        for (g, w) in got.iter().zip(&want) {
            assert_eq!((g.env_steps, g.episodes), (w.env_steps, w.episodes));
            assert!(
                (g.success_rate - w.success_rate).abs() < 1e-6,
                "{g:?} {w:?}"
            );
            assert!((g.mean_return - w.mean_return).abs() < 1e-6, "{g:?} {w:?}");
        }
        let (a, b) = (
            report::scan_runs(from.path()).unwrap(),
            report::scan_runs(to.path()).unwrap(),
        );
        assert_eq!(report::results_markdown(&a), report::results_markdown(&b));

        // The metrics keep the named columns and 50 rows ending with the last update.
        let m = std::fs::read_to_string(rec.join("agent-1/metrics.csv")).unwrap();
        let lines: Vec<&str> = m.lines().collect();
        assert_eq!(
            lines[0],
            "global_step,update,losses/value_loss,comm/message_entropy"
        );
        assert_eq!(lines.len(), 1 + KEPT_ROWS);
        assert_eq!(lines.last(), Some(&"61440,120,0.120,2.5"));
        // And the figures read them.
        let am = report::agent_metrics(&rec).unwrap();
        assert_eq!(am.len(), 2);
    }

    #[test]
    fn nothing_finished_or_the_same_folder_is_an_error() {
        let from = tempfile::tempdir().unwrap();
        let e = compact(from.path(), &from.path().join("x")).unwrap_err();
        assert!(
            format!("{e:#}").contains("runs/<env>/<comm>/seed-<s>"),
            "{e:#}"
        );
        std::fs::create_dir_all(from.path().join("runs/lbf/none/seed-0")).unwrap();
        let e = compact(from.path(), &from.path().join("x")).unwrap_err();
        assert!(format!("{e:#}").contains("no finished run"), "{e:#}");
        let e = compact(from.path(), from.path()).unwrap_err();
        assert!(format!("{e:#}").contains("somewhere else"), "{e:#}");
    }
}
