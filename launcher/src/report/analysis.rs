//! What an index means: the messages a trained team sent at evaluation
//! (`agent --record-messages`) joined with the ground truth the env server recorded at the
//! same step (`env-server serve --record-truth`), per agent: codebook usage, message
//! entropy, and the mutual information between the message and each ground-truth
//! variable, with its estimation bias corrected (Miller–Madow) and bounded (a permutation
//! null: the same estimate with the variable shuffled across samples).
//!
//! A message is the whole tuple of an agent's M indices (`--msg-indices`); a row with a
//! silent part (before the first codebook fit) is no message and is left out.

use std::collections::HashMap;

use rand::{Rng, SeedableRng};
use rand_pcg::Pcg64Mcg;
use runfiles::metrics::MetricsTable;

use super::*;

/// Permutations of the null distribution of each estimate.
pub const NULL_PERMUTATIONS: usize = 200;

/// One agent's evaluation messages, each with the ground truth of the state it answered.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct AgentSamples {
    /// Agent id.
    pub agent: usize,
    /// The message of each sample, as an index into `labels`.
    pub messages: Vec<u32>,
    /// Each distinct message: its index, or its M indices joined by `.`.
    pub labels: Vec<String>,
    /// Per ground-truth variable (in [`Samples::variables`] order), one value per sample.
    pub truth: Vec<Vec<i64>>,
    /// Rows of the messages file without a recorded state, or with a silent part.
    pub unmatched: usize,
}

/// Every agent's samples of one evaluation.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Samples {
    /// The environment's ground-truth variables (`truth.csv`'s columns after the keys).
    pub variables: Vec<String>,
    /// Per agent, in id order; an agent that sent no messages has no samples.
    pub agents: Vec<AgentSamples>,
}

/// (step, copy, agent) of a row whose three keys are numbers.
fn key_of(row: [Option<f64>; 3]) -> Option<(u64, u64, u64)> {
    Some((row[0]? as u64, row[1]? as u64, row[2]? as u64))
}

/// Reads `truth.csv` and the `messages-agent-<k>.csv` of agents `0..agents` in `dir` and
/// joins them on (step, copy, agent).
pub fn read_samples(dir: &Path, agents: usize) -> Result<Samples> {
    let truth_path = dir.join("truth.csv");
    let truth = MetricsTable::read(&truth_path)
        .with_context(|| format!("reading {}", truth_path.display()))?;
    let keys = ["step", "copy", "agent"];
    let cols: Vec<Vec<Option<f64>>> = keys
        .iter()
        .map(|k| {
            truth
                .values(k)
                .ok_or_else(|| anyhow!("{} has no {k} column", truth_path.display()))
        })
        .collect::<Result<_>>()?;
    let variables: Vec<String> = truth.columns()[3..].to_vec();
    let values: Vec<Vec<Option<f64>>> = variables
        .iter()
        .map(|v| truth.values(v).unwrap_or_default())
        .collect();
    let mut at: HashMap<(u64, u64, u64), usize> = HashMap::new();
    let rows = cols[0].iter().zip(&cols[1]).zip(&cols[2]);
    for (r, ((&step, &copy), &agent)) in rows.enumerate() {
        if let Some(k) = key_of([step, copy, agent]) {
            at.insert(k, r);
        }
    }
    let mut out = Samples {
        variables,
        agents: Vec::new(),
    };
    for agent in 0..agents {
        let path = dir.join(format!("messages-agent-{agent}.csv"));
        if !path.exists() {
            continue;
        }
        let m = MetricsTable::read(&path).with_context(|| format!("reading {}", path.display()))?;
        let parts: Vec<Vec<Option<f64>>> = m
            .columns()
            .iter()
            .filter(|c| *c == "index" || c.starts_with("index_"))
            .filter_map(|c| m.values(c))
            .collect();
        let (Some(step), Some(copy)) = (m.values("step"), m.values("copy")) else {
            bail!("{} has no step and copy columns", path.display());
        };
        if parts.is_empty() {
            bail!("{} has no index columns", path.display());
        }
        let mut s = AgentSamples {
            agent,
            truth: vec![Vec::new(); out.variables.len()],
            ..Default::default()
        };
        let mut ids: HashMap<Vec<u8>, u32> = HashMap::new();
        for r in 0..step.len() {
            let tuple: Option<Vec<u8>> = parts
                .iter()
                .map(|p| p[r].filter(|&i| i >= 0.0 && i < protocol::SILENCE as f64))
                .map(|i| i.map(|i| i as u8))
                .collect();
            let row =
                key_of([step[r], copy[r], Some(agent as f64)]).and_then(|k| at.get(&k).copied());
            let (Some(tuple), Some(row)) = (tuple, row) else {
                s.unmatched += 1;
                continue;
            };
            let vals: Option<Vec<i64>> = values.iter().map(|v| v[row].map(|x| x as i64)).collect();
            let Some(vals) = vals else {
                s.unmatched += 1;
                continue;
            };
            let next = ids.len() as u32;
            let id = *ids.entry(tuple.clone()).or_insert_with(|| {
                let label: Vec<String> = tuple.iter().map(|i| i.to_string()).collect();
                s.labels.push(label.join("."));
                next
            });
            s.messages.push(id);
            for (col, v) in s.truth.iter_mut().zip(vals) {
                col.push(v);
            }
        }
        out.agents.push(s);
    }
    Ok(out)
}

/// Entropy in bits of a histogram with `n` samples.
fn entropy<'a>(counts: impl Iterator<Item = &'a u64>, n: u64) -> f64 {
    let h: f64 = counts
        .filter(|&&c| c > 0)
        .map(|&c| {
            let p = c as f64 / n as f64;
            -p * p.log2()
        })
        .sum();
    // One bin gives −0: print it as 0.
    h.max(0.0) + 0.0
}

/// Plug-in mutual information (bits) of paired samples, and the numbers of occupied
/// bins of x, y and (x, y).
fn plug_in(x: &[u32], y: &[i64]) -> (f64, usize, usize, usize) {
    let n = x.len() as u64;
    if n == 0 {
        return (0.0, 0, 0, 0);
    }
    let mut hx: HashMap<u32, u64> = HashMap::new();
    let mut hy: HashMap<i64, u64> = HashMap::new();
    let mut hxy: HashMap<(u32, i64), u64> = HashMap::new();
    for (&a, &b) in x.iter().zip(y) {
        *hx.entry(a).or_default() += 1;
        *hy.entry(b).or_default() += 1;
        *hxy.entry((a, b)).or_default() += 1;
    }
    let mi = entropy(hx.values(), n) + entropy(hy.values(), n) - entropy(hxy.values(), n);
    (mi.max(0.0), hx.len(), hy.len(), hxy.len())
}

/// The mutual information between an agent's messages and one variable.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct MiEstimate {
    /// Samples.
    pub n: usize,
    /// Plug-in estimate H(X) + H(Y) − H(X, Y), bits (biased upwards).
    pub plug_in: f64,
    /// Miller–Madow: each entropy corrected by (bins − 1) / (2 n ln 2), clipped at 0.
    pub miller_madow: f64,
    /// Mean plug-in estimate with the variable shuffled across samples (the bias of an
    /// estimate where there is no dependence).
    pub null_mean: f64,
    /// 95th percentile of the same: a plug-in estimate above it is unlikely without a
    /// dependence.
    pub null_p95: f64,
    /// The variable's entropy, bits: the most a message can say about it.
    pub h_variable: f64,
}

/// [`MiEstimate`] of `x` and `y` (same length), the null from [`NULL_PERMUTATIONS`]
/// shuffles drawn from `seed`.
pub fn mutual_information(x: &[u32], y: &[i64], seed: u64) -> MiEstimate {
    let n = x.len();
    let (mi, bx, by, bxy) = plug_in(x, y);
    let mut hy: HashMap<i64, u64> = HashMap::new();
    for &b in y {
        *hy.entry(b).or_default() += 1;
    }
    let h_variable = entropy(hy.values(), n.max(1) as u64);
    let mm = if n == 0 {
        0.0
    } else {
        let c = |bins: usize| (bins.max(1) - 1) as f64 / (2.0 * n as f64 * std::f64::consts::LN_2);
        // I(X; Y) ≤ H(Y): capped at the corrected entropy of the variable.
        (mi + c(bx) + c(by) - c(bxy)).clamp(0.0, h_variable + c(by))
    };
    let mut rng = Pcg64Mcg::seed_from_u64(seed);
    let mut shuffled = y.to_vec();
    let mut null: Vec<f64> = (0..NULL_PERMUTATIONS)
        .map(|_| {
            for i in (1..shuffled.len()).rev() {
                shuffled.swap(i, rng.random_range(0..=i));
            }
            plug_in(x, &shuffled).0
        })
        .collect();
    null.sort_by(f64::total_cmp);
    MiEstimate {
        n,
        plug_in: mi,
        miller_madow: mm,
        null_mean: null.iter().sum::<f64>() / null.len().max(1) as f64,
        null_p95: null
            .get((null.len() * 95 / 100).min(null.len().saturating_sub(1)))
            .copied()
            .unwrap_or(0.0),
        h_variable,
    }
}

/// One agent's analysis.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct AgentAnalysis {
    /// Agent id.
    pub agent: usize,
    /// Messages analysed.
    pub samples: usize,
    /// Distinct messages sent.
    pub used: usize,
    /// Possible messages: K^M.
    pub possible: f64,
    /// Entropy of the messages, bits.
    pub entropy: f64,
    /// Each distinct message with its count, most frequent first.
    pub usage: Vec<(String, usize)>,
    /// Per variable, in [`Analysis::variables`] order.
    pub mi: Vec<MiEstimate>,
}

/// The whole analysis of one evaluation.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Analysis {
    /// Environment label.
    pub env: String,
    /// The run's mode.
    pub comm: String,
    /// Codebook size K and indices per message M.
    pub k: usize,
    /// Indices per message M.
    pub msg_indices: usize,
    /// Ground-truth variables.
    pub variables: Vec<String>,
    /// Agents that sent messages.
    pub agents: Vec<AgentAnalysis>,
    /// Agents of the team.
    pub team: usize,
}

/// Analyses `samples` of a team of `team` agents running `comm` with codebook `k`, `m`.
pub fn analyse(
    samples: &Samples,
    env: &str,
    comm: CommMode,
    team: usize,
    (k, m): (usize, usize),
) -> Analysis {
    let agents = samples
        .agents
        .iter()
        .filter(|a| !a.messages.is_empty())
        .map(|a| {
            let mut counts = vec![0usize; a.labels.len()];
            for &x in &a.messages {
                counts[x as usize] += 1;
            }
            let hist: Vec<u64> = counts.iter().map(|&c| c as u64).collect();
            let mut usage: Vec<(String, usize)> = a
                .labels
                .iter()
                .cloned()
                .zip(counts.iter().copied())
                .collect();
            usage.sort_by(|x, y| y.1.cmp(&x.1).then_with(|| x.0.cmp(&y.0)));
            AgentAnalysis {
                agent: a.agent,
                samples: a.messages.len(),
                used: a.labels.len(),
                possible: (k as f64).powi(m as i32),
                entropy: entropy(hist.iter(), a.messages.len() as u64),
                usage,
                mi: a
                    .truth
                    .iter()
                    .enumerate()
                    .map(|(v, y)| mutual_information(&a.messages, y, 1000 + v as u64))
                    .collect(),
            }
        })
        .collect();
    Analysis {
        env: env.to_owned(),
        comm: comm.to_string(),
        k,
        msg_indices: m,
        variables: samples.variables.clone(),
        agents,
        team,
    }
}

/// The table message × variable of one agent: for a variable of at most 12 values the
/// share of each value given the message, else its mean; the 16 most frequent messages.
fn index_table(a: &AgentSamples, var: usize, name: &str) -> String {
    let y = &a.truth[var];
    let mut values: Vec<i64> = y.clone();
    values.sort_unstable();
    values.dedup();
    let mut by_msg: Vec<Vec<i64>> = vec![Vec::new(); a.labels.len()];
    for (&x, &v) in a.messages.iter().zip(y) {
        by_msg[x as usize].push(v);
    }
    let mut order: Vec<usize> = (0..a.labels.len()).collect();
    order.sort_by(|&i, &j| by_msg[j].len().cmp(&by_msg[i].len()).then(i.cmp(&j)));
    let small = values.len() <= 12;
    let mut md = if small {
        let head: Vec<String> = values.iter().map(|v| format!("{name} = {v}")).collect();
        format!(
            "| Message | Count | {} |\n|---|---:|{}\n",
            head.join(" | "),
            "---:|".repeat(values.len())
        )
    } else {
        format!("| Message | Count | mean {name} | most frequent {name} (share) |\n|---|---:|---:|---|\n")
    };
    for &i in order.iter().take(16) {
        let vs = &by_msg[i];
        let n = vs.len().max(1) as f64;
        if small {
            let shares: Vec<String> = values
                .iter()
                .map(|v| fixed(vs.iter().filter(|&&x| x == *v).count() as f64 / n, 2))
                .collect();
            md.push_str(&format!(
                "| {} | {} | {} |\n",
                a.labels[i],
                vs.len(),
                shares.join(" | ")
            ));
        } else {
            let mean = vs.iter().map(|&x| x as f64).sum::<f64>() / n;
            let mut hist: HashMap<i64, usize> = HashMap::new();
            for &x in vs {
                *hist.entry(x).or_default() += 1;
            }
            let (mode, c) = hist
                .into_iter()
                .max_by(|a, b| a.1.cmp(&b.1).then(b.0.cmp(&a.0)))
                .unwrap_or((0, 0));
            md.push_str(&format!(
                "| {} | {} | {} | {mode} ({}) |\n",
                a.labels[i],
                vs.len(),
                fixed(mean, 2),
                fixed(c as f64 / n, 2)
            ));
        }
    }
    if order.len() > 16 {
        md.push_str(&format!(
            "\n({} rarer messages not shown.)\n",
            order.len() - 16
        ));
    }
    md
}

/// What an analysis without discrete messages says: none were sent (NoComm, Random), or
/// the mode sends vectors, which it does not measure.
pub fn no_messages(comm: &str) -> String {
    let name = method_name(comm);
    match comm.parse::<CommMode>() {
        Ok(m) if m.communicates() => format!(
            "{name} sent no cluster indices at evaluation (it sends vectors, which this \
             analysis does not measure)."
        ),
        _ => format!("{name} sends no messages: every mutual information is 0 bits."),
    }
}

/// `analysis.md`: usage and entropy per agent, the mutual-information table, and the
/// message × variable tables.
pub fn analysis_markdown(a: &Analysis, samples: &Samples) -> String {
    let mut md = format!(
        "# What each message means: {}, {} agents, {}\n\n\
         Messages sent at evaluation joined with the state each answered. K = {}, M = {} \
         (K^M = {} possible messages). Mutual information in bits: the plug-in estimate, \
         its Miller–Madow correction (the headline number), and the null: the plug-in \
         estimate with the variable shuffled across samples ({} permutations; mean and \
         95th percentile), what the estimate shows without any dependence.\n",
        env_heading(&a.env),
        a.team,
        method_name(&a.comm),
        a.k,
        a.msg_indices,
        (a.k as f64).powi(a.msg_indices as i32),
        NULL_PERMUTATIONS
    );
    if a.agents.is_empty() {
        md.push('\n');
        md.push_str(&no_messages(&a.comm));
        md.push('\n');
        return md;
    }
    md.push_str("\n## Usage\n\n| Agent | Messages | Distinct used | Entropy (bits) | Most frequent |\n|---:|---:|---:|---:|---|\n");
    for g in &a.agents {
        let top: Vec<String> = g
            .usage
            .iter()
            .take(4)
            .map(|(l, c)| format!("{l} ({})", fixed(*c as f64 / g.samples.max(1) as f64, 2)))
            .collect();
        md.push_str(&format!(
            "| {} | {} | {} of {} | {} | {} |\n",
            g.agent,
            g.samples,
            g.used,
            g.possible,
            fixed(g.entropy, 2),
            top.join(", ")
        ));
    }
    md.push_str("\n## Mutual information\n\n| Agent | Variable | H(variable) | MI plug-in | MI Miller–Madow | null mean | null 95th pct |\n|---:|---|---:|---:|---:|---:|---:|\n");
    for g in &a.agents {
        for (name, e) in a.variables.iter().zip(&g.mi) {
            md.push_str(&format!(
                "| {} | {name} | {} | {} | **{}** | {} | {} |\n",
                g.agent,
                fixed(e.h_variable, 3),
                fixed(e.plug_in, 3),
                fixed(e.miller_madow, 3),
                fixed(e.null_mean, 3),
                fixed(e.null_p95, 3)
            ));
        }
    }
    md.push_str("\n## Message × variable\n");
    for s in &samples.agents {
        if s.messages.is_empty() {
            continue;
        }
        for (v, name) in samples.variables.iter().enumerate() {
            md.push_str(&format!("\n### Agent {}, {name}\n\n", s.agent));
            md.push_str(&index_table(s, v, name));
        }
    }
    md
}

/// The mutual-information figure: per agent and variable, the Miller–Madow estimate
/// (bar) with the null's 95th percentile (black tick) and the variable's entropy (grey).
struct MiFigure<'a>(&'a Analysis);

impl Figure for MiFigure<'_> {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<()> {
        let a = self.0;
        root.fill(&WHITE).map_err(draw_err)?;
        let bars: Vec<(String, &MiEstimate)> = a
            .agents
            .iter()
            .flat_map(|g| {
                a.variables
                    .iter()
                    .zip(&g.mi)
                    .map(move |(v, e)| (format!("agent {} · {v}", g.agent), e))
            })
            .collect();
        let top = bars
            .iter()
            .map(|(_, e)| e.h_variable.max(e.miller_madow))
            .fold(0.5f64, f64::max)
            * 1.4; // room above the bars for the legend
        let n = bars.len().max(1);
        let mut chart = ChartBuilder::on(&root)
            .margin(24)
            .caption(
                format!(
                    "{} · {}: mutual information between message and state",
                    env_heading(&a.env),
                    method_name(&a.comm)
                ),
                (FONT, 24),
            )
            .x_label_area_size(60)
            .y_label_area_size(80)
            .build_cartesian_2d(-0.5f64..(n as f64 - 0.5), 0.0f64..top)
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .x_labels(n)
            .x_label_formatter(&|x: &f64| {
                let k = x.round();
                if (x - k).abs() > 1e-6 || k < 0.0 {
                    return String::new();
                }
                bars.get(k as usize)
                    .map(|b| b.0.clone())
                    .unwrap_or_default()
            })
            .y_desc("bits")
            .label_style((FONT, 16))
            .axis_desc_style((FONT, 20))
            .draw()
            .map_err(draw_err)?;
        let red = method_color(&a.comm, 0);
        chart
            .draw_series(bars.iter().enumerate().map(|(i, (_, e))| {
                let x = i as f64;
                Rectangle::new([(x - 0.3, 0.0), (x + 0.3, e.miller_madow)], red.filled())
            }))
            .map_err(draw_err)?
            .label("MI (Miller–Madow)")
            .legend(move |(x, y)| Rectangle::new([(x, y - 6), (x + 16, y + 6)], red.filled()));
        chart
            .draw_series(bars.iter().enumerate().map(|(i, (_, e))| {
                let x = i as f64;
                PathElement::new(
                    vec![(x - 0.4, e.h_variable), (x + 0.4, e.h_variable)],
                    BLACK.mix(0.35).stroke_width(3),
                )
            }))
            .map_err(draw_err)?
            .label("H(variable): the most there is to say")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLACK.mix(0.35)));
        chart
            .draw_series(bars.iter().enumerate().map(|(i, (_, e))| {
                let x = i as f64;
                PathElement::new(
                    vec![(x - 0.3, e.null_p95), (x + 0.3, e.null_p95)],
                    BLACK.stroke_width(3),
                )
            }))
            .map_err(draw_err)?
            .label("null, 95th percentile (shuffled variable)")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], BLACK.stroke_width(3)));
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::UpperRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.3))
            .label_font((FONT, 16))
            .draw()
            .map_err(draw_err)?;
        root.present().map_err(draw_err)?;
        Ok(())
    }
}

/// The usage figure: per agent, the share of each message, most frequent first.
struct UsageFigure<'a>(&'a Analysis);

impl Figure for UsageFigure<'_> {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<()> {
        let a = self.0;
        root.fill(&WHITE).map_err(draw_err)?;
        let (title, body) = root.split_vertically(50);
        title
            .draw(&Text::new(
                format!(
                    "{} · {}: share of each message at evaluation",
                    env_heading(&a.env),
                    method_name(&a.comm)
                ),
                (24, 12),
                (FONT, 24),
            ))
            .map_err(draw_err)?;
        let panels = body.split_evenly((1, a.agents.len().max(1)));
        for (g, area) in a.agents.iter().zip(panels) {
            let shown: Vec<&(String, usize)> = g.usage.iter().take(32).collect();
            let n = shown.len().max(1);
            let mut chart = ChartBuilder::on(&area)
                .margin(16)
                .caption(
                    format!(
                        "agent {}: {} of {} used, {} bits",
                        g.agent,
                        g.used,
                        g.possible,
                        fixed(g.entropy, 2)
                    ),
                    (FONT, 18),
                )
                .x_label_area_size(40)
                .y_label_area_size(60)
                .build_cartesian_2d(-0.5f64..(n as f64 - 0.5), 0.0f64..1.0f64)
                .map_err(draw_err)?;
            chart
                .configure_mesh()
                .disable_x_mesh()
                .x_labels(n.min(16))
                .x_label_formatter(&|x: &f64| {
                    let k = x.round();
                    if (x - k).abs() > 1e-6 || k < 0.0 {
                        return String::new();
                    }
                    shown
                        .get(k as usize)
                        .map(|s| s.0.clone())
                        .unwrap_or_default()
                })
                .y_desc("share")
                .label_style((FONT, 14))
                .draw()
                .map_err(draw_err)?;
            let color = method_color(&a.comm, 0);
            chart
                .draw_series(shown.iter().enumerate().map(|(i, (_, c))| {
                    let x = i as f64;
                    let share = *c as f64 / g.samples.max(1) as f64;
                    Rectangle::new([(x - 0.35, 0.0), (x + 0.35, share)], color.filled())
                }))
                .map_err(draw_err)?;
        }
        root.present().map_err(draw_err)?;
        Ok(())
    }
}

/// Writes `analysis.md`, `analysis.json`, `mi.svg` and `usage.svg` into `dir`;
/// returns the files written.
pub fn write_analysis(dir: &Path, a: &Analysis, samples: &Samples) -> Result<Vec<PathBuf>> {
    let mut files = Vec::new();
    let md = dir.join("analysis.md");
    write_atomic(&md, analysis_markdown(a, samples).as_bytes())?;
    let json = dir.join("analysis.json");
    write_atomic(&json, serde_json::to_string_pretty(a)?.as_bytes())?;
    files.extend([md, json]);
    if !a.agents.is_empty() {
        let svg = dir.join("mi.svg");
        let width = (300 + 180 * a.agents.len() * a.variables.len().max(1)) as u32;
        render_figure(&MiFigure(a), (width.max(1000), 700), &svg)?;
        let usvg = dir.join("usage.svg");
        render_figure(
            &UsageFigure(a),
            ((600 * a.agents.len()).max(800) as u32, 500),
            &usvg,
        )?;
        files.extend([svg, usvg]);
    }
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_message_that_names_a_fair_coin_carries_one_bit_and_noise_none() {
        let y: Vec<i64> = (0..4000).map(|i| (i * 7919 % 13 % 2) as i64).collect();
        let copy: Vec<u32> = y.iter().map(|&v| v as u32 * 3).collect();
        let e = mutual_information(&copy, &y, 1);
        assert!((e.plug_in - e.h_variable).abs() < 1e-9);
        assert!((e.miller_madow - 1.0).abs() < 0.01, "{e:?}");
        assert!(e.null_p95 < 0.01, "{e:?}");
        // Messages independent of y: 8 symbols by another hash.
        let noise: Vec<u32> = (0..4000u64)
            .map(|i| ((i * 2654435761) >> 7) as u32 % 8)
            .collect();
        let e = mutual_information(&noise, &y, 1);
        assert!(e.miller_madow < 0.01, "{e:?}");
        assert!(e.plug_in <= e.null_p95 * 3.0 + 1e-3, "{e:?}");
        assert!(
            e.plug_in >= e.miller_madow,
            "the correction only lowers a plug-in estimate"
        );
    }

    #[test]
    fn samples_join_messages_with_the_state_they_answered() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path();
        std::fs::write(
            p.join("truth.csv"),
            "step,copy,agent,goal_corner\n5,0,0,1\n5,0,1,1\n5,1,0,0\n5,1,1,0\n6,0,0,1\n6,0,1,1\n",
        )
        .unwrap();
        std::fs::write(
            p.join("messages-agent-0.csv"),
            "step,copy,sender,index_0,index_1\n5,0,0,3,1\n5,1,0,2,1\n6,0,0,3,1\n7,0,0,1,1\n6,1,0,255,1\n",
        )
        .unwrap();
        let s = read_samples(p, 2).unwrap();
        assert_eq!(s.variables, ["goal_corner"]);
        assert_eq!(s.agents.len(), 1, "agent 1 sent nothing");
        let a = &s.agents[0];
        assert_eq!(a.labels, ["3.1", "2.1"]);
        assert_eq!(a.messages, [0, 1, 0]);
        assert_eq!(a.truth, vec![vec![1, 0, 1]]);
        assert_eq!(a.unmatched, 2, "step 7 has no state, 6/1 a silent part");
        let an = analyse(&s, "closedrooms", CommMode::Cluster, 2, (4, 2));
        assert_eq!(an.agents[0].used, 2);
        assert_eq!(an.agents[0].possible, 16.0);
        let md = analysis_markdown(&an, &s);
        assert!(md.contains("| 3.1 | 2 | 0.00 | 1.00 |"), "{md}");
        let files = write_analysis(p, &an, &s).unwrap();
        let names: Vec<_> = files.iter().filter_map(|f| f.file_name()).collect();
        assert_eq!(
            names,
            ["analysis.md", "analysis.json", "mi.svg", "usage.svg"]
        );
    }

    #[test]
    fn a_team_without_indices_is_named_for_what_it_sends() {
        assert!(no_messages("random").starts_with("Random sends no messages"));
        assert!(no_messages("none").starts_with("NoComm sends no messages"));
        assert!(no_messages("latent").contains("it sends vectors"));
        let empty = analyse(
            &Samples::default(),
            "closedrooms",
            CommMode::Centroid,
            2,
            (8, 1),
        );
        assert!(analysis_markdown(&empty, &Samples::default())
            .contains("CentroidComm sent no cluster indices"));
    }
}
