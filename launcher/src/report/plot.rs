//! Figures: training curves, agent metrics and probability of improvement, as SVG
//! (plotters, with an embedded font for the layout). One vector format only: it is what
//! the docs link and what `--report-only` rebuilds from the records, so no bitmap copy
//! of a figure is written (or committed); any SVG converter makes one where needed.

use super::*;

pub(crate) use env_server::picture::FONT;

/// Registers the embedded font (the env server's, shared with its pictures).
pub(crate) fn ensure_font() -> Result<()> {
    env_server::picture::ensure_font().map_err(|e| anyhow!(e))
}

/// A method's colour, the same in every figure.
pub(super) fn method_color(method: &str, fallback: usize) -> RGBColor {
    const BY_RANK: [RGBColor; 6] = [
        RGBColor(127, 127, 127), // NoComm: grey
        RGBColor(31, 119, 180),  // LatentComm: blue
        RGBColor(214, 39, 40),   // ClusterComm: red
        RGBColor(255, 127, 14),  // ClusterComm (Spher.): orange
        RGBColor(44, 160, 44),   // CentroidComm: green
        RGBColor(140, 86, 75),   // Random: brown
    ];
    const OTHERS: [RGBColor; 4] = [
        RGBColor(148, 103, 189),
        RGBColor(227, 119, 194),
        RGBColor(188, 189, 34),
        RGBColor(23, 190, 207),
    ];
    match method_rank(method) {
        Some(r) => BY_RANK[r],
        None => OTHERS[fallback % OTHERS.len()],
    }
}

/// `1500000` → `1.5M`, `400000` → `400k`.
pub(super) fn fmt_steps(x: f64) -> String {
    let trim = |s: String| {
        if s.contains('.') {
            s.trim_end_matches('0').trim_end_matches('.').to_owned()
        } else {
            s
        }
    };
    let a = x.abs();
    if a >= 1e6 {
        format!("{}M", trim(format!("{:.2}", x / 1e6)))
    } else if a >= 1e3 {
        format!("{}k", trim(format!("{:.1}", x / 1e3)))
    } else {
        format!("{x:.0}")
    }
}

pub(super) struct Line {
    label: String,
    color: RGBColor,
    band: Vec<BandPoint>,
}

pub(super) struct Panel {
    caption: String,
    y_desc: String,
    /// Fixed y range, or fitted to the data.
    y_range: Option<(f64, f64)>,
    /// A fitted range starts at 0 (non-negative quantities: bytes, bits, shares).
    from_zero: bool,
    lines: Vec<Line>,
    legend: bool,
}

pub(super) fn y_range(p: &Panel) -> (f64, f64) {
    if let Some(r) = p.y_range {
        return r;
    }
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for l in &p.lines {
        for b in &l.band {
            lo = lo.min(b.mean - b.std);
            hi = hi.max(b.mean + b.std);
        }
    }
    if !lo.is_finite() || !hi.is_finite() {
        return (0.0, 1.0);
    }
    if p.from_zero {
        return (0.0, hi.max(1e-9) * 1.08);
    }
    if hi - lo < 1e-9 {
        return (lo - 1.0, hi + 1.0);
    }
    let pad = (hi - lo) * 0.05;
    (lo - pad, hi + pad)
}

/// The corner of a panel with the fewest curve points (bands included) under it: the
/// legend goes there. Lower right first on ties (learning curves rise).
pub(super) fn legend_corner(panel: &Panel, x_hi: f64, (y0, y1): (f64, f64)) -> SeriesLabelPosition {
    let corners = [
        (SeriesLabelPosition::LowerRight, true, false),
        (SeriesLabelPosition::UpperRight, true, true),
        (SeriesLabelPosition::LowerLeft, false, false),
        (SeriesLabelPosition::UpperLeft, false, true),
    ];
    let span = (y1 - y0).max(1e-12);
    let count = |right: bool, upper: bool| {
        let in_x = |x: f64| {
            if right {
                x >= 0.6 * x_hi
            } else {
                x <= 0.4 * x_hi
            }
        };
        let in_y = |y: f64| {
            let t = (y - y0) / span;
            let rows = 0.12 * panel.lines.len() as f64 + 0.05;
            if upper {
                t >= 1.0 - rows
            } else {
                t <= rows
            }
        };
        panel
            .lines
            .iter()
            .flat_map(|l| l.band.iter())
            .filter(|b| in_x(b.x) && (in_y(b.mean) || in_y(b.mean + b.std) || in_y(b.mean - b.std)))
            .count()
    };
    corners
        .into_iter()
        .min_by_key(|&(_, right, upper)| count(right, upper))
        .map(|c| c.0)
        .expect("four corners")
}

pub(super) fn draw_err<E: std::error::Error + Send + Sync>(
    e: DrawingAreaErrorKind<E>,
) -> anyhow::Error {
    anyhow!("drawing the figure: {e}")
}

pub(super) fn draw_figure<DB: DrawingBackend>(
    root: DrawingArea<DB, Shift>,
    title: &str,
    panels: &[Panel],
    cols: usize,
) -> Result<()> {
    root.fill(&WHITE).map_err(draw_err)?;
    // Room above the title: the embedded font's ascent is not counted by `titled`.
    let body = root
        .margin(14, 0, 0, 0)
        .titled(title, (FONT, 40))
        .map_err(draw_err)?;
    let cols = cols.clamp(1, panels.len().max(1));
    let rows = panels.len().div_ceil(cols).max(1);
    let areas = body.split_evenly((rows, cols));
    let x_hi = panels
        .iter()
        .flat_map(|p| p.lines.iter().flat_map(|l| l.band.iter().map(|b| b.x)))
        .fold(0.0f64, f64::max)
        .max(1.0);
    for (panel, area) in panels.iter().zip(areas.iter()) {
        let (y0, y1) = y_range(panel);
        let mut chart = ChartBuilder::on(area)
            .caption(&panel.caption, (FONT, 30))
            .margin(20)
            .x_label_area_size(70)
            .y_label_area_size(95)
            .build_cartesian_2d(0.0..x_hi, y0..y1)
            .map_err(draw_err)?;
        let x_fmt = |x: &f64| fmt_steps(*x);
        let y_fmt = |y: &f64| {
            let span = y1 - y0;
            let prec = if span >= 20.0 {
                0
            } else if span >= 2.0 {
                1
            } else if span >= 0.05 {
                2
            } else {
                4
            };
            fixed(*y, prec)
        };
        chart
            .configure_mesh()
            .x_desc("env steps")
            .y_desc(panel.y_desc.as_str())
            .x_labels(8)
            .y_labels(8)
            .x_label_formatter(&x_fmt)
            .y_label_formatter(&y_fmt)
            .label_style((FONT, 22))
            .axis_desc_style((FONT, 26))
            .max_light_lines(2)
            .light_line_style(RGBColor(238, 238, 238))
            .bold_line_style(RGBColor(200, 200, 200))
            .draw()
            .map_err(draw_err)?;
        // Bands first, so that every line stays on top of every band.
        for l in &panel.lines {
            if l.band.len() < 2 || l.band.iter().all(|b| b.std == 0.0) {
                continue;
            }
            let clamp = |y: f64| y.clamp(y0, y1);
            let mut pts: Vec<(f64, f64)> = l
                .band
                .iter()
                .map(|b| (b.x, clamp(b.mean + b.std)))
                .collect();
            pts.extend(l.band.iter().rev().map(|b| (b.x, clamp(b.mean - b.std))));
            chart
                .draw_series(std::iter::once(Polygon::new(
                    pts,
                    l.color.mix(0.18).filled(),
                )))
                .map_err(draw_err)?;
        }
        for l in &panel.lines {
            let color = l.color;
            let style = color.stroke_width(3);
            let s = if l.band.len() == 1 {
                let b = l.band[0];
                chart
                    .draw_series(std::iter::once(Circle::new(
                        (b.x, b.mean),
                        5,
                        color.filled(),
                    )))
                    .map_err(draw_err)?
            } else {
                chart
                    .draw_series(LineSeries::new(l.band.iter().map(|b| (b.x, b.mean)), style))
                    .map_err(draw_err)?
            };
            s.label(l.label.as_str()).legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 30, y)], color.stroke_width(4))
            });
        }
        if panel.legend && !panel.lines.is_empty() {
            chart
                .configure_series_labels()
                .position(legend_corner(panel, x_hi, (y0, y1)))
                .margin(15)
                .legend_area_size(40)
                .label_font((FONT, 22))
                .background_style(WHITE.mix(0.85))
                .border_style(RGBColor(120, 120, 120))
                .draw()
                .map_err(draw_err)?;
        }
    }
    root.present().map_err(draw_err)?;
    Ok(())
}

/// Something drawn into an SVG by [`render_figure`].
pub(super) trait Figure {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<()>;
}

/// Panels side by side under a title ([`draw_figure`]).
pub(super) struct Panels<'a> {
    title: &'a str,
    panels: &'a [Panel],
    cols: usize,
}

impl Figure for Panels<'_> {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<()> {
        draw_figure(root, self.title, self.panels, self.cols)
    }
}

pub(super) fn render(
    title: &str,
    panels: &[Panel],
    cols: usize,
    size: (u32, u32),
    svg: &Path,
) -> Result<()> {
    render_figure(
        &Panels {
            title,
            panels,
            cols,
        },
        size,
        svg,
    )
}

/// Draws `fig` into `svg` (written atomically; its folder is created).
pub(super) fn render_figure(fig: &impl Figure, size: (u32, u32), svg: &Path) -> Result<()> {
    ensure_font()?;
    if let Some(dir) = svg.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    let mut text = String::new();
    fig.draw(SVGBackend::with_string(&mut text, size).into_drawing_area())
        .with_context(|| format!("drawing {}", svg.display()))?;
    write_atomic(svg, text.as_bytes())
}

/// The probability-of-improvement figure: one row per [`Improvement`], its point estimate
/// and 95 % interval on a 0–1 axis, with the no-difference line at 0.5.
pub(super) struct ImprovementFigure<'a>(&'a [Improvement]);

impl ImprovementFigure<'_> {
    fn label(i: &Improvement) -> String {
        format!(
            "{}: P({} > {})",
            env_heading(&i.env),
            method_name(&i.x),
            method_name(&i.y)
        )
    }
}

impl Figure for ImprovementFigure<'_> {
    fn draw<DB: DrawingBackend>(&self, root: DrawingArea<DB, Shift>) -> Result<()> {
        let items = self.0;
        root.fill(&WHITE).map_err(draw_err)?;
        let n = items.len().max(1) as f64;
        let mut chart = ChartBuilder::on(&root)
            .margin(24)
            .caption(
                format!(
                    "Probability of improvement on success rate (95 % bootstrap CI, {} resamples)",
                    stats::BOOTSTRAP_SAMPLES
                ),
                (FONT, 26),
            )
            .x_label_area_size(50)
            .y_label_area_size(520)
            .build_cartesian_2d(0.0f64..1.0f64, -0.5f64..(n - 0.5))
            .map_err(draw_err)?;
        chart
            .configure_mesh()
            .disable_y_mesh()
            .x_desc("P(X > Y)")
            .y_labels(items.len().max(1))
            .y_label_formatter(&|y: &f64| {
                let k = y.round();
                if (y - k).abs() > 1e-6 || k < 0.0 {
                    return String::new();
                }
                // Rows from the top: the first item is drawn highest.
                let idx = items.len().checked_sub(1 + k as usize);
                idx.and_then(|i| items.get(i))
                    .map(Self::label)
                    .unwrap_or_default()
            })
            .label_style((FONT, 18))
            .axis_desc_style((FONT, 20))
            .draw()
            .map_err(draw_err)?;
        chart
            .draw_series(std::iter::once(PathElement::new(
                vec![(0.5, -0.5), (0.5, n - 0.5)],
                BLACK.mix(0.5).stroke_width(2),
            )))
            .map_err(draw_err)?;
        let row = |i: usize| (items.len() - 1 - i) as f64;
        let color = |i: &Improvement| method_color(&i.y, 0);
        chart
            .draw_series(items.iter().enumerate().map(|(k, i)| {
                let y = row(k);
                Rectangle::new(
                    [
                        (i.estimate.lo, y - 0.25),
                        (i.estimate.hi.max(i.estimate.lo + 0.004), y + 0.25),
                    ],
                    color(i).mix(0.35).filled(),
                )
            }))
            .map_err(draw_err)?;
        chart
            .draw_series(
                items
                    .iter()
                    .enumerate()
                    .map(|(k, i)| Circle::new((i.estimate.point, row(k)), 7, color(i).filled())),
            )
            .map_err(draw_err)?;
        root.present().map_err(draw_err)?;
        Ok(())
    }
}

/// Draws [`improvements`] as one SVG figure (rows top to bottom in the given order);
/// fails when there is nothing to compare.
pub fn plot_improvement(items: &[Improvement], svg: &Path) -> Result<()> {
    if items.is_empty() {
        bail!("no environment has both sides of a comparison to plot");
    }
    let height = 160 + 60 * items.len() as u32;
    render_figure(&ImprovementFigure(items), (1500, height), svg)
}

/// Draws the training curves of one environment: success rate (left, with the legend)
/// and mean return (right) against training env steps, one line per method (the
/// paper's names via [`method_name`], with the number of seeds) = the mean over its seeds on a common grid
/// ([`mean_band`]), with a shaded ± std band. Writes a 1600×800 SVG (atomically). Fails when no method has a single point.
pub fn plot_curves(
    title: &str,
    series: &[(String, Vec<Vec<CurvePoint>>)],
    svg: &Path,
) -> Result<()> {
    let band = |f: fn(&CurvePoint) -> f64| -> Vec<Line> {
        series
            .iter()
            .enumerate()
            .map(|(i, (method, seeds))| {
                let curves: Vec<Vec<(f64, f64)>> = seeds
                    .iter()
                    .map(|c| c.iter().map(|p| (p.env_steps, f(p))).collect())
                    .collect();
                let n = seeds.iter().filter(|c| !c.is_empty()).count();
                Line {
                    label: format!(
                        "{} ({n} seed{})",
                        method_name(method),
                        if n == 1 { "" } else { "s" }
                    ),
                    color: method_color(method, i),
                    band: mean_band(&curves, GRID_POINTS),
                }
            })
            .filter(|l| !l.band.is_empty())
            .collect()
    };
    let success = band(|p| p.success_rate);
    if success.is_empty() {
        bail!("nothing to plot for {title}: no run has a training episode");
    }
    let panels = [
        Panel {
            caption: "success rate (mean ± std over seeds)".into(),
            y_desc: "success rate".into(),
            y_range: Some((-0.02, 1.02)),
            from_zero: false,
            lines: success,
            legend: true,
        },
        Panel {
            caption: "return (mean over agents; mean ± std over seeds)".into(),
            y_desc: "mean return".into(),
            y_range: None,
            from_zero: false,
            lines: band(|p| p.mean_return),
            legend: false,
        },
    ];
    render(title, &panels, 2, (1600, 800), svg)
}

/// Draws the communication metrics of one environment from the agents' `metrics.csv`,
/// one line per method = the mean over all its agents and seeds on a common grid, with
/// a ± std band (say so in `title`; [`write_all`] does): message entropy (bits), index churn, and bytes per agent per env step
/// on the discrete and on the latent topic. A panel without data (e.g. every method
/// NoComm) is left out, and so is a method whose bytes on a topic are all zero (it does
/// not use that topic). Writes an SVG; fails when no panel has data.
pub fn plot_metrics(title: &str, series: &[(String, Vec<AgentMetrics>)], svg: &Path) -> Result<()> {
    let panels = metric_panels(series);
    if panels.is_empty() {
        bail!("nothing to plot for {title}: no agent metrics with communication data");
    }
    let size = if panels.len() > 2 {
        (1600, 1100)
    } else {
        (1600, 650)
    };
    render(title, &panels, 2, size, svg)
}

pub(super) fn metric_panels(series: &[(String, Vec<AgentMetrics>)]) -> Vec<Panel> {
    type Pick = fn(&AgentMetrics) -> &Vec<(f64, f64)>;
    let specs: [(&str, &str, Pick, bool); 4] = [
        (
            "message entropy (bits)",
            "bits",
            |m| &m.message_entropy,
            false,
        ),
        (
            "index churn (share of probe set)",
            "share",
            |m| &m.index_churn,
            false,
        ),
        (
            "bytes per agent per env step: discrete topic",
            "bytes / env step",
            |m| &m.bytes_msg_per_step,
            true,
        ),
        (
            "bytes per agent per env step: latent topic",
            "bytes / env step",
            |m| &m.bytes_latent_per_step,
            true,
        ),
    ];
    let mut panels = Vec::new();
    for (caption, y_desc, pick, skip_zero) in specs {
        let lines: Vec<Line> = series
            .iter()
            .enumerate()
            .filter_map(|(i, (method, agents))| {
                let curves: Vec<Vec<(f64, f64)>> = agents.iter().map(|a| pick(a).clone()).collect();
                if skip_zero && curves.iter().flatten().all(|p| p.1 == 0.0) {
                    return None;
                }
                let band = mean_band(&curves, GRID_POINTS);
                (!band.is_empty()).then(|| Line {
                    label: method_name(method).to_owned(),
                    color: method_color(method, i),
                    band,
                })
            })
            .collect();
        if !lines.is_empty() {
            panels.push(Panel {
                caption: caption.to_owned(),
                y_desc: y_desc.into(),
                y_range: None,
                from_zero: true,
                lines,
                legend: true,
            });
        }
    }
    panels
}
