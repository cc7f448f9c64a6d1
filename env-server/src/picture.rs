//! Pictures of environment states: the grid, each agent in its own colour with the
//! outline of its view, goals, doors and food, and beside the grid a legend (a title, the
//! episode and step, and per agent the index it sent). `launcher replay` draws its GIFs
//! and frames with it; `env-server render --png` one state.

use std::path::Path;
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontStyle;

use crate::server::Frame;
use crate::{Error, Result};

/// The font family the pictures (and the launcher's figures) use.
pub const FONT: &str = "sans-serif";
/// DejaVu Sans (Bitstream Vera license, `env-server/assets/DejaVuSans-LICENSE.txt`).
pub static FONT_BYTES: &[u8] = include_bytes!("../assets/DejaVuSans.ttf");

/// Registers the embedded font once; every later call returns the first outcome.
pub fn ensure_font() -> Result<()> {
    static REGISTERED: OnceLock<std::result::Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            plotters::style::register_font(FONT, FontStyle::Normal, FONT_BYTES)
                .map_err(|_| "the embedded DejaVu Sans font does not parse".to_owned())
        })
        .clone()
        .map_err(Error::Draw)
}

/// Pixels per grid cell.
const CELL: i32 = 36;
/// Width of the panel beside the grid.
const PANEL: i32 = 420;
/// Milliseconds per frame of a GIF.
pub const FRAME_MS: u32 = 400;

/// One colour per agent (matplotlib's tab10, agent 0 first).
const AGENT_COLORS: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
];

/// What a picture shows beside the grid.
pub struct Legend<'a> {
    /// The environment and method, the first line.
    pub title: &'a str,
    /// The codebook size K of agents that send indices; `None` where none do.
    pub k: Option<usize>,
}

fn cell_color(c: char) -> RGBColor {
    match c {
        '#' => RGBColor(64, 64, 64),
        'G' => RGBColor(120, 200, 120),
        'R' => RGBColor(200, 40, 40),
        'r' => RGBColor(245, 170, 170),
        'B' => RGBColor(40, 70, 200),
        'b' => RGBColor(170, 185, 245),
        'F' => RGBColor(240, 170, 40),
        '?' => RGBColor(200, 200, 200),
        _ => RGBColor(245, 245, 240),
    }
}

/// The size in pixels of pictures of `frames` (all of one size, that of the largest).
pub fn frame_size(frames: &[Frame]) -> (u32, u32) {
    let (w, h) = frames.iter().fold((1, 1), |(w, h), f| {
        let fw = f.grid.iter().map(|r| r.chars().count()).max().unwrap_or(0);
        (w.max(fw), h.max(f.grid.len()))
    });
    let agents = frames.first().map_or(0, |f| f.views.len()) as i32;
    let width = w as i32 * CELL + PANEL;
    let height = (h as i32 * CELL).max(110 + 34 * agents);
    (width as u32, height as u32)
}

/// Draws one frame; `episode` counts from 1, `ended`: the step before ended an episode.
pub fn draw_frame<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    f: &Frame,
    (episode, ended): (usize, bool),
    sent: &dyn Fn(usize, u64) -> Option<u8>,
    legend: &Legend<'_>,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| Error::Draw(format!("drawing a frame: {e:?}"));
    area.fill(&WHITE).map_err(e)?;
    let mut agents_at: Vec<Option<(i32, i32)>> = vec![None; f.views.len()];
    for (y, row) in f.grid.iter().enumerate() {
        for (x, c) in row.chars().enumerate() {
            let (x0, y0) = (x as i32 * CELL, y as i32 * CELL);
            let agent = c.to_digit(10).map(|d| d as usize);
            let base = if agent.is_some() { '.' } else { c };
            area.draw(&Rectangle::new(
                [(x0, y0), (x0 + CELL, y0 + CELL)],
                cell_color(base).filled(),
            ))
            .map_err(e)?;
            area.draw(&Rectangle::new(
                [(x0, y0), (x0 + CELL, y0 + CELL)],
                RGBColor(210, 210, 205).stroke_width(1),
            ))
            .map_err(e)?;
            if let Some(k) = agent {
                if let Some(slot) = agents_at.get_mut(k) {
                    *slot = Some((x as i32, y as i32));
                }
            }
        }
    }
    for (k, at) in agents_at.iter().enumerate() {
        let Some((x, y)) = *at else { continue };
        let color = AGENT_COLORS[k % AGENT_COLORS.len()];
        let r = f.views[k].len() as i32 / 2;
        area.draw(&Rectangle::new(
            [
                ((x - r) * CELL + 2, (y - r) * CELL + 2),
                ((x + r + 1) * CELL - 2, (y + r + 1) * CELL - 2),
            ],
            color.stroke_width(3),
        ))
        .map_err(e)?;
        let centre = (x * CELL + CELL / 2, y * CELL + CELL / 2);
        area.draw(&Circle::new(centre, CELL / 2 - 4, color.filled()))
            .map_err(e)?;
        area.draw(&Text::new(
            k.to_string(),
            (centre.0 - 6, centre.1 - 10),
            (FONT, 20).into_font().color(&WHITE),
        ))
        .map_err(e)?;
    }
    let px = f.grid.iter().map(|r| r.chars().count()).max().unwrap_or(0) as i32 * CELL + 14;
    let font = |size| (FONT, size).into_font();
    area.draw(&Text::new(legend.title.to_owned(), (px, 10), font(20)))
        .map_err(e)?;
    let status = if ended {
        if f.success {
            " · last one: success"
        } else {
            " · last one: failure"
        }
    } else {
        ""
    };
    area.draw(&Text::new(
        format!("episode {episode}, step {}{status}", f.step),
        (px, 38),
        font(16),
    ))
    .map_err(e)?;
    for k in 0..f.views.len() {
        let color = AGENT_COLORS[k % AGENT_COLORS.len()];
        let said = match (legend.k, sent(k, f.step)) {
            (Some(kk), Some(i)) => format!("agent {k}: sent {i} (of K = {kk})"),
            (Some(_), None) => format!("agent {k}: sent nothing"),
            (None, _) => format!("agent {k}: no discrete message"),
        };
        area.draw(&Text::new(
            said,
            (px, 72 + 30 * k as i32),
            font(17).color(&color),
        ))
        .map_err(e)?;
    }
    Ok(())
}

/// The episode each frame belongs to (1 for the first; a frame whose `done` is set
/// starts the next one), and whether an episode ended just before it (the first frame's
/// flag belongs to what came before the replay).
pub fn episodes(frames: &[Frame]) -> Vec<(usize, bool)> {
    let mut ep = 1;
    frames
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let ended = i > 0 && f.done;
            ep += ended as usize;
            (ep, ended)
        })
        .collect()
}

/// One picture of `frame` as a PNG at `path`, `size` pixels ([`frame_size`]).
pub fn png(
    frame: &Frame,
    at: (usize, bool),
    sent: &dyn Fn(usize, u64) -> Option<u8>,
    legend: &Legend<'_>,
    size: (u32, u32),
    path: &Path,
) -> Result<()> {
    ensure_font()?;
    let root = BitMapBackend::new(path, size).into_drawing_area();
    draw_frame(&root, frame, at, sent, legend)?;
    root.present()
        .map_err(|e| Error::Draw(format!("writing {}: {e:?}", path.display())))
}

/// `frames` as an animated GIF at `path`, [`FRAME_MS`] per frame.
pub fn gif(
    frames: &[Frame],
    sent: &dyn Fn(usize, u64) -> Option<u8>,
    legend: &Legend<'_>,
    path: &Path,
) -> Result<()> {
    ensure_font()?;
    let size = frame_size(frames);
    let root = BitMapBackend::gif(path, size, FRAME_MS)
        .map_err(|e| Error::Draw(format!("creating {}: {e:?}", path.display())))?
        .into_drawing_area();
    for (f, at) in frames.iter().zip(episodes(frames)) {
        draw_frame(&root, f, at, sent, legend)?;
        root.present()
            .map_err(|e| Error::Draw(format!("writing {}: {e:?}", path.display())))?;
    }
    Ok(())
}
