//! The bits-versus-success frontier of a grid with channel axes (`launcher experiment
//! --k … --msg-indices …`): each method's evaluation success (mean ± std over seeds)
//! against the bits of content one agent sends per env step, NoComm at 0 bits and
//! LatentComm's 32 floats at 1024 as the two ends; as `frontier.md`, `frontier.csv` and
//! one figure per environment.

use super::*;

/// One method of one environment on the frontier.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct FrontierPoint {
    /// Environment label.
    pub env: String,
    /// The table row: `none`, `latent`, `cluster-k8-m2`, …
    pub method: String,
    /// The mode the row runs.
    pub comm: CommMode,
    /// Codebook size and indices per message where the mode has a codebook.
    pub k: Option<usize>,
    /// Indices per message M.
    pub msg_indices: Option<usize>,
    /// Bits of content per agent per env step at evaluation.
    pub bits: f64,
    /// Mean evaluation success over seeds.
    pub success: f64,
    /// Its sample standard deviation (0 with one seed).
    pub std: f64,
    /// Evaluated seeds.
    pub seeds: usize,
}

/// The bits a run's messages carry: its recorded channel, or for runs recorded without
/// one, what the mode alone says (0 for NoComm, 1024 for LatentComm).
fn run_bits(r: &RunRecord, comm: CommMode) -> Option<f64> {
    match (&r.channel, comm) {
        (Some(c), _) => Some(c.bits_per_env_step),
        (None, CommMode::None) => Some(0.0),
        (None, CommMode::Latent) => Some(1024.0),
        _ => None,
    }
}

/// Every evaluated method except Random, per environment in table order; a method whose
/// runs disagree on their bits, or record none, is left out.
pub fn frontier_points(runs: &[RunRecord]) -> Vec<FrontierPoint> {
    let mut out = Vec::new();
    for t in tables(runs) {
        for c in &t.cells {
            let evaluated = c.evaluated();
            let Some(first) = evaluated.first() else {
                continue;
            };
            let comm = match c.comm.split_once("-k") {
                Some((m, _)) => m.parse::<CommMode>(),
                None => c.comm.parse::<CommMode>(),
            };
            let Ok(comm) = comm else { continue };
            if comm == CommMode::Random {
                continue;
            }
            let bits: Vec<Option<f64>> = evaluated.iter().map(|r| run_bits(r, comm)).collect();
            let Some(b) = bits[0] else { continue };
            if bits.iter().any(|x| *x != Some(b)) {
                tracing::warn!(
                    env = t.env,
                    method = c.comm,
                    "runs differ in their bits; left off the frontier"
                );
                continue;
            }
            let scores = c.scores(|e| e.success_rate);
            let (mean, std) = mean_std(&scores);
            let channel = first.channel.as_ref().filter(|_| comm.uses_codebook());
            out.push(FrontierPoint {
                env: t.env.to_owned(),
                method: c.comm.to_owned(),
                comm,
                k: channel.map(|x| x.k),
                msg_indices: channel.map(|x| x.msg_indices),
                bits: b,
                success: mean.unwrap_or(f64::NAN),
                std: std.unwrap_or(0.0),
                seeds: scores.len(),
            });
        }
    }
    out
}

/// The fewest bits at which some method keeps at least `share` of LatentComm's mean
/// success in `env` (`None` without LatentComm, or where nothing does).
pub fn knee<'a>(points: &'a [FrontierPoint], env: &str, share: f64) -> Option<&'a FrontierPoint> {
    let here: Vec<&FrontierPoint> = points.iter().filter(|p| p.env == env).collect();
    let latent = here.iter().find(|p| p.comm == CommMode::Latent)?;
    let bar = share * latent.success;
    here.into_iter()
        .filter(|p| p.success >= bar)
        .min_by(|a, b| {
            a.bits
                .total_cmp(&b.bits)
                .then(b.success.total_cmp(&a.success))
        })
}

/// The points no other point beats with fewer or equal bits and higher success, by bits.
pub fn pareto(points: &[&FrontierPoint]) -> Vec<(f64, f64)> {
    let mut sorted: Vec<&&FrontierPoint> = points.iter().collect();
    sorted.sort_by(|a, b| {
        a.bits
            .total_cmp(&b.bits)
            .then(b.success.total_cmp(&a.success))
    });
    let mut best = f64::NEG_INFINITY;
    let mut out = Vec::new();
    for p in sorted {
        if p.success > best {
            best = p.success;
            out.push((p.bits, p.success));
        }
    }
    out
}

/// `frontier.md`: per environment, each method's bits and success, and the knee.
pub fn frontier_markdown(points: &[FrontierPoint]) -> String {
    let mut md = String::from(
        "# Bits per agent per env step against evaluation success\n\n\
         Bits are the content of one agent's message per env copy at evaluation: \
         M·⌈log2 K⌉ for ClusterComm with K centres and M indices, 32 per float for a \
         vector (LatentComm: 1024), 0 for NoComm; framing is not counted. Success is \
         the mean ± sample std over seeds of each run's evaluation.\n",
    );
    let mut envs: Vec<&str> = points.iter().map(|p| p.env.as_str()).collect();
    envs.dedup();
    for env in envs {
        md.push_str(&format!(
            "\n## {}\n\n| Method | K | M | Bits | Success | Seeds |\n|---|---:|---:|---:|---|---:|\n",
            env_heading(env)
        ));
        let mut here: Vec<&FrontierPoint> = points.iter().filter(|p| p.env == env).collect();
        here.sort_by(|a, b| a.bits.total_cmp(&b.bits).then(a.method.cmp(&b.method)));
        let opt = |x: Option<usize>| x.map_or("–".to_owned(), |v| v.to_string());
        for p in &here {
            md.push_str(&format!(
                "| {} | {} | {} | {} | {} ± {} | {} |\n",
                method_name(&p.method),
                opt(p.k),
                opt(p.msg_indices),
                p.bits,
                fixed(p.success, 3),
                fixed(p.std, 3),
                p.seeds
            ));
        }
        md.push('\n');
        for share in [0.95, 0.99] {
            match knee(points, env, share) {
                Some(p) => md.push_str(&format!(
                    "Fewest bits that keep ≥ {:.0} % of LatentComm's success: **{} bit{}** ({}, success {}).\n",
                    share * 100.0,
                    p.bits,
                    if p.bits == 1.0 { "" } else { "s" },
                    method_name(&p.method),
                    fixed(p.success, 3)
                )),
                None => {
                    md.push_str("No LatentComm runs here to measure the knee against.\n");
                    break;
                }
            }
        }
    }
    md
}

/// `frontier.csv`: one row per point.
pub fn frontier_csv(points: &[FrontierPoint]) -> String {
    let mut s = String::from("env,method,comm,k,msg_indices,bits,success_mean,success_std,seeds\n");
    let opt = |x: Option<usize>| x.map_or(String::new(), |v| v.to_string());
    for p in points {
        s.push_str(&format!(
            "{},{},{},{},{},{},{},{},{}\n",
            p.env,
            p.method,
            p.comm,
            opt(p.k),
            opt(p.msg_indices),
            p.bits,
            p.success,
            p.std,
            p.seeds
        ));
    }
    s
}

/// Where a number of bits sits on the figure's x axis: log2, with 0 bits one step left of
/// 1 bit.
fn x_of(bits: f64) -> f64 {
    if bits <= 0.0 {
        -1.0
    } else {
        bits.log2()
    }
}

/// One environment's frontier figure.
struct FrontierFigure<'a> {
    title: String,
    points: Vec<&'a FrontierPoint>,
}

impl Figure for FrontierFigure<'_> {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<()> {
        root.fill(&WHITE).map_err(draw_err)?;
        let x_hi = self
            .points
            .iter()
            .map(|p| x_of(p.bits))
            .fold(10.0f64, f64::max)
            .ceil();
        let mut chart = ChartBuilder::on(&root)
            .margin(24)
            .caption(&self.title, (FONT, 26))
            .x_label_area_size(60)
            .y_label_area_size(80)
            .build_cartesian_2d(-1.5f64..(x_hi + 0.5), 0.0f64..1.05f64)
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .x_desc("bits per agent per env step (log scale; NoComm at 0)")
            .y_desc("evaluation success")
            .x_labels(((x_hi + 3.0) as usize).max(2))
            .x_label_formatter(&|x: &f64| {
                let k = x.round();
                if (x - k).abs() > 1e-6 {
                    String::new()
                } else if k < 0.0 {
                    "0".into()
                } else {
                    format!("{}", 2f64.powi(k as i32))
                }
            })
            .label_style((FONT, 18))
            .axis_desc_style((FONT, 20))
            .draw()
            .map_err(draw_err)?;
        let mut front = pareto(&self.points);
        // Flat to the most bits shown: more bits buy nothing beyond the last step.
        let most = self.points.iter().map(|p| p.bits).fold(0.0, f64::max);
        if let Some(&(_, s)) = front.last().filter(|l| l.0 < most) {
            front.push((most, s));
        }
        chart
            .draw_series(std::iter::once(PathElement::new(
                front.iter().map(|&(b, s)| (x_of(b), s)).collect::<Vec<_>>(),
                BLACK.mix(0.35).stroke_width(2),
            )))
            .map_err(draw_err)?
            .label("frontier (no point has fewer bits and more success)")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.mix(0.35)));
        // One series per mode and M (the shape: circle 1, triangle 2, square more), so
        // the legend names each once.
        let mut groups: Vec<(CommMode, usize)> = self
            .points
            .iter()
            .map(|p| (p.comm, p.msg_indices.unwrap_or(1)))
            .collect();
        groups.sort();
        groups.dedup();
        let several_m = groups.iter().any(|g| g.1 > 1);
        for (i, (mode, m)) in groups.into_iter().enumerate() {
            let color = method_color(mode.as_str(), i);
            let mine: Vec<&&FrontierPoint> = self
                .points
                .iter()
                .filter(|p| p.comm == mode && p.msg_indices.unwrap_or(1) == m)
                .collect();
            chart
                .draw_series(mine.iter().map(|p| {
                    let x = x_of(p.bits);
                    PathElement::new(
                        vec![
                            (x, (p.success - p.std).max(0.0)),
                            (x, (p.success + p.std).min(1.05)),
                        ],
                        color.mix(0.6).stroke_width(2),
                    )
                }))
                .map_err(draw_err)?;
            let label = match (mode.uses_codebook() && several_m, m) {
                (true, m) => format!("{}, M = {m}", mode.paper_name()),
                (false, _) => mode.paper_name().to_owned(),
            };
            let at = |p: &FrontierPoint| (x_of(p.bits), p.success);
            let series = match m {
                1 => chart
                    .draw_series(mine.iter().map(|p| Circle::new(at(p), 7, color.filled())))
                    .map_err(draw_err)?,
                2 => chart
                    .draw_series(
                        mine.iter()
                            .map(|p| TriangleMarker::new(at(p), 9, color.mix(0.8).filled())),
                    )
                    .map_err(draw_err)?,
                _ => chart
                    .draw_series(mine.iter().map(|p| {
                        EmptyElement::at(at(p))
                            + Rectangle::new([(-6, -6), (6, 6)], color.mix(0.6).filled())
                    }))
                    .map_err(draw_err)?,
            };
            series.label(label).legend(move |(x, y)| match m {
                1 => Circle::new((x + 10, y), 7, color.filled()).into_dyn(),
                2 => TriangleMarker::new((x + 10, y), 9, color.mix(0.8).filled()).into_dyn(),
                _ => Rectangle::new([(x + 4, y - 6), (x + 16, y + 6)], color.mix(0.6).filled())
                    .into_dyn(),
            });
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.85))
            .border_style(BLACK.mix(0.3))
            .label_font((FONT, 18))
            .draw()
            .map_err(draw_err)?;
        root.present().map_err(draw_err)?;
        Ok(())
    }
}

/// Writes `frontier.md`, `frontier.csv` and `frontier-<env>.svg` into `out`; returns
/// the files written (none when no run has a point).
pub fn write_frontier(out: &Path, runs: &[RunRecord]) -> Result<Vec<PathBuf>> {
    let points = frontier_points(runs);
    if points.is_empty() {
        return Ok(Vec::new());
    }
    let mut written = Vec::new();
    let md = out.join("frontier.md");
    write_atomic(&md, frontier_markdown(&points).as_bytes())?;
    let csv_path = out.join("frontier.csv");
    write_atomic(&csv_path, frontier_csv(&points).as_bytes())?;
    written.extend([md, csv_path]);
    let mut envs: Vec<&str> = points.iter().map(|p| p.env.as_str()).collect();
    envs.dedup();
    for env in envs {
        let fig = FrontierFigure {
            title: format!(
                "{}: success against bits per agent per env step",
                env_heading(env)
            ),
            points: points.iter().filter(|p| p.env == env).collect(),
        };
        let svg = out.join(format!("frontier-{}.svg", env_dir(env)));
        render_figure(&fig, (1400, 800), &svg)?;
        written.push(svg);
    }
    Ok(written)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::summary::Channel;

    fn run(comm: &str, seed: u64, k: usize, m: usize, bits: f64, success: f64) -> RunRecord {
        let mut r = super::super::tests::rec(
            "closedrooms",
            comm,
            seed,
            "/nowhere",
            100,
            1.0,
            100.0,
            EpisodeSummary {
                episodes: 100,
                mean_reward: success,
                success_rate: success,
                mean_steps: 3.0,
            },
        );
        r.channel = Some(Channel {
            k,
            msg_indices: m,
            bits_per_env_step: bits,
        });
        r
    }

    fn grid() -> Vec<RunRecord> {
        vec![
            run("none", 0, 8, 1, 0.0, 0.5),
            run("none", 1, 8, 1, 0.0, 0.5),
            run("latent", 0, 8, 1, 1024.0, 1.0),
            run("latent", 1, 8, 1, 1024.0, 0.9),
            run("cluster-k2-m1", 0, 2, 1, 1.0, 0.75),
            run("cluster-k2-m1", 1, 2, 1, 1.0, 0.75),
            run("cluster-k4-m2", 0, 4, 2, 4.0, 0.875),
            run("cluster-k4-m2", 1, 4, 2, 4.0, 1.0),
            run("cluster-k64-m1", 0, 64, 1, 6.0, 0.5),
            run("random", 0, 8, 1, 0.0, 0.1),
        ]
    }

    #[test]
    fn points_knee_and_pareto() {
        let pts = frontier_points(&grid());
        let names: Vec<&str> = pts.iter().map(|p| p.method.as_str()).collect();
        assert_eq!(
            names,
            [
                "none",
                "latent",
                "cluster-k2-m1",
                "cluster-k4-m2",
                "cluster-k64-m1"
            ],
            "Random is no method on the frontier"
        );
        let k4 = &pts[3];
        assert_eq!(
            (k4.k, k4.msg_indices, k4.bits, k4.seeds),
            (Some(4), Some(2), 4.0, 2)
        );
        assert!((k4.success - 0.9375).abs() < 1e-12);
        assert_eq!(pts[1].k, None, "LatentComm has no codebook");
        // LatentComm's mean is 0.95: 95 % of it is 0.9025, first reached at 4 bits.
        let at = knee(&pts, "closedrooms", 0.95).unwrap();
        assert_eq!(at.method, "cluster-k4-m2");
        assert!(knee(&pts, "lbf", 0.95).is_none());
        let refs: Vec<&FrontierPoint> = pts.iter().collect();
        assert_eq!(
            pareto(&refs),
            vec![(0.0, 0.5), (1.0, 0.75), (4.0, 0.9375), (1024.0, 0.95)],
            "6 bits at 0.5 is beaten by fewer bits"
        );
        let md = frontier_markdown(&pts);
        assert!(
            md.contains("| cluster-k4-m2 | 4 | 2 | 4 | 0.938 ± 0.088 | 2 |"),
            "{md}"
        );
        assert!(
            md.contains("**4 bits** (cluster-k4-m2, success 0.938)"),
            "{md}"
        );
        let csv = frontier_csv(&pts);
        assert!(
            csv.lines()
                .any(|l| l == "closedrooms,none,none,,,0,0.5,0,2"),
            "{csv}"
        );
    }

    #[test]
    fn runs_that_disagree_on_their_bits_are_left_out_and_the_figure_is_drawn() {
        let mut runs = grid();
        runs.push(run("cluster-k2-m1", 2, 2, 2, 2.0, 0.75));
        let pts = frontier_points(&runs);
        assert!(pts.iter().all(|p| p.method != "cluster-k2-m1"));
        let dir = tempfile::tempdir().unwrap();
        let files = write_frontier(dir.path(), &runs).unwrap();
        let names: Vec<String> = files
            .iter()
            .map(|f| f.file_name().unwrap().to_string_lossy().into_owned())
            .collect();
        assert_eq!(
            names,
            ["frontier.md", "frontier.csv", "frontier-closedrooms.svg"]
        );
        assert!(std::fs::metadata(&files[2]).unwrap().len() > 10_000);
    }
}
