//! Training curves from the env server's episodes and the agents' metrics, and their
//! mean ± std band over seeds.

use super::*;
use runfiles::metrics::MetricsTable;

/// One bin of a training curve.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CurvePoint {
    /// Centre of the bin, in training env steps (lock-steps × copies).
    pub env_steps: f64,
    /// Share of the bin's training episodes that succeeded.
    pub success_rate: f64,
    /// Mean over the bin's episodes of the mean return over agents.
    pub mean_return: f64,
    /// Training episodes that ended in the bin.
    pub episodes: u64,
}

/// The text of a CSV file without a last row cut short (a killed writer).
pub(super) fn read_whole_rows(path: &Path, what: &str) -> Result<String> {
    let mut text = std::fs::read_to_string(path)
        .with_context(|| format!("reading {} ({what})", path.display()))?;
    if !text.ends_with('\n') {
        let keep = text.rfind('\n').map_or(0, |i| i + 1);
        if keep < text.len() {
            tracing::debug!(file = %path.display(), "ignoring a last row cut short");
        }
        text.truncate(keep);
    }
    Ok(text)
}

pub(super) fn column(headers: &csv::StringRecord, name: &str) -> Option<usize> {
    headers.iter().position(|h| h == name)
}

/// Parses a CSV number; an empty field (NaN in the writers) is `None`.
pub(super) fn num(field: &str) -> Option<f64> {
    if field.is_empty() {
        return None;
    }
    field.parse::<f64>().ok().filter(|v| !v.is_nan())
}

/// A run's training curve from its `episodes.csv`: the training episodes (phase
/// `train`) in `bins` bins of equal width in env steps over the training budget (the
/// `steps` of `config.json`, or further if the run went further), each with its success
/// rate and mean return; empty bins are left out.
///
/// The `step` column of `episodes.csv` is the 0-based lock-step at which the episode
/// ended, so the episode ended after `(step + 1) × copies` env steps (`copies` from
/// `config.json`).
///
/// A compact record ([`crate::records`]) has no `episodes.csv` but the curve already
/// binned in `curve.csv`: then that is returned as it is (its bins, whatever `bins` is).
pub fn training_curve(run_dir: &Path, bins: usize) -> Result<Vec<CurvePoint>> {
    if bins == 0 {
        bail!("a training curve needs at least one bin");
    }
    let path = run_dir.join("episodes.csv");
    let binned = run_dir.join(crate::records::CURVE_FILE);
    if !path.exists() && binned.is_file() {
        return crate::records::read_curve(&binned);
    }
    let cfg = RunConfig::read(run_dir)?;
    let text = read_whole_rows(
        &path,
        "the env server writes it during training; rerun the cell if it is missing",
    )?;
    let mut rd = csv::Reader::from_reader(text.as_bytes());
    let headers = rd
        .headers()
        .with_context(|| format!("parsing the header of {}", path.display()))?
        .clone();
    let (Some(c_step), Some(c_phase), Some(c_success), Some(c_return)) = (
        column(&headers, "step"),
        column(&headers, "phase"),
        column(&headers, "success"),
        column(&headers, "mean_return"),
    ) else {
        bail!(
            "{} is not an env server episodes.csv: it lacks one of the columns step, phase, \
             success, mean_return",
            path.display()
        );
    };
    let copies = cfg.copies.max(1) as f64;
    let mut eps: Vec<(f64, f64, f64)> = Vec::new();
    for (i, rec) in rd.records().enumerate() {
        let rec = rec.with_context(|| format!("parsing {}", path.display()))?;
        if rec.get(c_phase) != Some("train") {
            continue;
        }
        let bad = || {
            anyhow!(
                "{} row {}: expected numbers in step, success and mean_return",
                path.display(),
                i + 2
            )
        };
        let step = rec.get(c_step).and_then(num).ok_or_else(bad)?;
        let success = rec.get(c_success).and_then(num).ok_or_else(bad)?;
        let ret = rec.get(c_return).and_then(num).ok_or_else(bad)?;
        eps.push(((step + 1.0) * copies, success, ret));
    }
    let hi = eps
        .iter()
        .map(|e| e.0)
        .fold(cfg.steps as f64, f64::max)
        .max(1.0);
    let width = hi / bins as f64;
    let mut acc = vec![(0u64, 0.0f64, 0.0f64); bins];
    for &(x, s, r) in &eps {
        let i = ((x / width).ceil() as usize)
            .saturating_sub(1)
            .min(bins - 1);
        acc[i].0 += 1;
        acc[i].1 += s;
        acc[i].2 += r;
    }
    Ok(acc
        .iter()
        .enumerate()
        .filter(|(_, a)| a.0 > 0)
        .map(|(i, &(n, s, r))| CurvePoint {
            env_steps: (i as f64 + 0.5) * width,
            success_rate: s / n as f64,
            mean_return: r / n as f64,
            episodes: n,
        })
        .collect())
}

/// A point of a curve averaged over seeds (or agents).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BandPoint {
    /// Grid position.
    pub x: f64,
    /// Mean over the curves that cover `x`.
    pub mean: f64,
    /// Sample standard deviation over them (0 for one curve).
    pub std: f64,
    /// How many curves cover `x`.
    pub n: usize,
}

/// Mean ± sample std of several curves on a common grid of `grid` evenly spaced points
/// from the smallest first x to the largest last x. Each curve is linearly interpolated
/// where it is defined (between its own first and last x, never extrapolated); grid
/// points no curve covers are left out. Points with a non-finite coordinate are ignored.
pub fn mean_band(curves: &[Vec<(f64, f64)>], grid: usize) -> Vec<BandPoint> {
    let curves: Vec<Vec<(f64, f64)>> = curves
        .iter()
        .map(|c| {
            let mut c: Vec<(f64, f64)> = c
                .iter()
                .copied()
                .filter(|p| p.0.is_finite() && p.1.is_finite())
                .collect();
            c.sort_by(|a, b| a.0.total_cmp(&b.0));
            c
        })
        .filter(|c| !c.is_empty())
        .collect();
    if curves.is_empty() || grid == 0 {
        return Vec::new();
    }
    let lo = curves.iter().map(|c| c[0].0).fold(f64::INFINITY, f64::min);
    let hi = curves
        .iter()
        .map(|c| c[c.len() - 1].0)
        .fold(f64::NEG_INFINITY, f64::max);
    let xs: Vec<f64> = if grid == 1 || hi <= lo {
        vec![lo]
    } else {
        (0..grid)
            .map(|i| lo + (hi - lo) * i as f64 / (grid - 1) as f64)
            .collect()
    };
    let mut out = Vec::with_capacity(xs.len());
    for x in xs {
        let ys: Vec<f64> = curves.iter().filter_map(|c| interpolate(c, x)).collect();
        if let (Some(mean), std) = mean_std(&ys) {
            out.push(BandPoint {
                x,
                mean,
                std: std.unwrap_or(0.0),
                n: ys.len(),
            });
        }
    }
    out
}

/// `c` (sorted by x) at `x`, linear between neighbours; `None` outside its range.
pub(super) fn interpolate(c: &[(f64, f64)], x: f64) -> Option<f64> {
    let (first, last) = (c.first()?, c.last()?);
    if x < first.0 || x > last.0 {
        return None;
    }
    let i = c.partition_point(|p| p.0 < x);
    let b = c[i.min(c.len() - 1)];
    if b.0 == x || i == 0 {
        return Some(b.1);
    }
    let a = c[i - 1];
    let t = (x - a.0) / (b.0 - a.0);
    Some(a.1 + t * (b.1 - a.1))
}

// Agent metrics

/// One agent's communication metrics over training, each as `(global_step, value)`;
/// `global_step` is the env steps this agent acted in during training (lock-steps ×
/// copies), the same unit as the env steps of [`CurvePoint`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct AgentMetrics {
    /// Agent id (from the `agent-<k>` folder).
    pub agent: usize,
    /// `comm/message_entropy`: entropy (bits) of the indices sent in each rollout.
    pub message_entropy: Vec<(f64, f64)>,
    /// `comm/index_churn`: share of the probe set whose index changed at each update.
    pub index_churn: Vec<(f64, f64)>,
    /// Bytes this agent published on the discrete topic per env step, per update
    /// interval (from the cumulative `comm/bytes_msg`).
    pub bytes_msg_per_step: Vec<(f64, f64)>,
    /// The same on the latent topic (from the cumulative `comm/bytes_latent`).
    pub bytes_latent_per_step: Vec<(f64, f64)>,
}

/// Every agent's [`AgentMetrics`] of a run, from `agent-<k>/metrics.csv` (sorted by k;
/// agents without the file are left out). A column the file lacks gives an empty
/// series; empty fields (NaN) are skipped.
///
/// `comm/bytes_msg` and `comm/bytes_latent` are cumulative counters (header included)
/// since the agent process started, so the rate over an update interval is
/// Δbytes / Δglobal_step. A counter that went down (a resumed process starts again at
/// 0) counts from 0; an interval whose `global_step` did not grow is skipped.
pub fn agent_metrics(run_dir: &Path) -> Result<Vec<AgentMetrics>> {
    let mut agents: Vec<(usize, PathBuf)> = Vec::new();
    let rd = std::fs::read_dir(run_dir)
        .with_context(|| format!("listing {} (a run folder)", run_dir.display()))?;
    for e in rd {
        let e = e.with_context(|| format!("listing {}", run_dir.display()))?;
        let name = e.file_name().to_string_lossy().into_owned();
        let Some(k) = name.strip_prefix("agent-").and_then(|k| k.parse().ok()) else {
            continue;
        };
        let path = e.path().join("metrics.csv");
        if path.is_file() {
            agents.push((k, path));
        }
    }
    agents.sort();
    agents
        .into_iter()
        .map(|(k, path)| read_metrics(k, &path))
        .collect()
}

pub(super) fn read_metrics(agent: usize, path: &Path) -> Result<AgentMetrics> {
    let t = MetricsTable::read(path).with_context(|| {
        format!(
            "reading {} (the agent writes it after each PPO update)",
            path.display()
        )
    })?;
    let Some(steps) = t.values("global_step") else {
        bail!(
            "{} is not an agent metrics.csv: it has no global_step column",
            path.display()
        );
    };
    let col = |name| t.values(name).unwrap_or_else(|| vec![None; t.len()]);
    let (entropy, churn) = (col("comm/message_entropy"), col("comm/index_churn"));
    let bytes = [col("comm/bytes_msg"), col("comm/bytes_latent")];
    let mut m = AgentMetrics {
        agent,
        ..Default::default()
    };
    let mut prev_step = 0.0;
    let mut prev_bytes = [0.0f64; 2];
    for (i, step) in steps.into_iter().enumerate() {
        let Some(step) = step else {
            continue;
        };
        if let Some(v) = entropy[i] {
            m.message_entropy.push((step, v));
        }
        if let Some(v) = churn[i] {
            m.index_churn.push((step, v));
        }
        let dstep = step - prev_step;
        for (j, series) in [&mut m.bytes_msg_per_step, &mut m.bytes_latent_per_step]
            .into_iter()
            .enumerate()
        {
            let Some(b) = bytes[j][i] else { continue };
            let db = if b >= prev_bytes[j] {
                b - prev_bytes[j]
            } else {
                b
            };
            prev_bytes[j] = b;
            if dstep > 0.0 {
                series.push((step, db / dstep));
            }
        }
        prev_step = step;
    }
    Ok(m)
}
