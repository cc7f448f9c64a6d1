//! Episode replays: the states an env server recorded at evaluation
//! (`env-server serve --record-frames`), with the cluster index each agent sent at each
//! step (`agent --record-messages`), drawn as an animated GIF and as PNG frames.
//!
//! A frame shows copy 0's grid (walls, floor, goals, doors, food), each agent as a disc
//! in its own colour with the outline of its 5 × 5 view, and beside the grid, per agent,
//! the index it sent at that step with the codebook size (or that it sends none).

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use env_server::server::Frame;
use plotters::coord::Shift;
use plotters::prelude::*;
use runfiles::metrics::MetricsTable;

use crate::report::{ensure_font, FONT};

/// Pixels per grid cell.
const CELL: i32 = 36;
/// Width of the panel beside the grid.
const PANEL: i32 = 420;
/// Milliseconds per frame of the GIF.
const FRAME_MS: u32 = 400;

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

/// Reads a `--record-frames` file.
pub fn read_frames(path: &Path) -> Result<Vec<Frame>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            serde_json::from_str(l)
                .with_context(|| format!("{} line {}: not a frame", path.display(), i + 1))
        })
        .collect()
}

/// The indices sent in copy 0, by (agent, step), from the `messages-agent-<k>.csv` files
/// of `--record-messages` in `dir` (an agent without a file sent none).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SentIndices(HashMap<(usize, u64), u8>);

impl SentIndices {
    /// Reads the files of agents `0..agents` in `dir`.
    pub fn read(dir: &Path, agents: usize) -> Result<Self> {
        let mut m = HashMap::new();
        for k in 0..agents {
            let path = dir.join(format!("messages-agent-{k}.csv"));
            if !path.exists() {
                continue;
            }
            let t =
                MetricsTable::read(&path).with_context(|| format!("reading {}", path.display()))?;
            let (Some(step), Some(copy), Some(index)) =
                (t.values("step"), t.values("copy"), t.values("index"))
            else {
                bail!("{} has no step, copy and index columns", path.display());
            };
            for ((s, c), i) in step.into_iter().zip(copy).zip(index) {
                if let (Some(s), Some(0.0), Some(i)) = (s, c, i) {
                    m.insert((k, s as u64), i as u8);
                }
            }
        }
        Ok(Self(m))
    }

    /// The index agent `agent` sent at `step`.
    pub fn get(&self, agent: usize, step: u64) -> Option<u8> {
        self.0.get(&(agent, step)).copied()
    }
}

/// What a replay shows beside the grid.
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

/// The size in pixels of a frame of `grid`.
fn frame_size(frames: &[Frame]) -> (u32, u32) {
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
fn draw_frame<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    f: &Frame,
    (episode, ended): (usize, bool),
    sent: &SentIndices,
    legend: &Legend<'_>,
) -> Result<()>
where
    DB::ErrorType: 'static,
{
    let e = |e: DrawingAreaErrorKind<DB::ErrorType>| anyhow::anyhow!("drawing a frame: {e:?}");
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
        let said = match (legend.k, sent.get(k, f.step)) {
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
fn episodes(frames: &[Frame]) -> Vec<(usize, bool)> {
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

/// Writes `frames` as an animated GIF `gif` and, with `png_dir`, one PNG per frame
/// (`frame-0001.png`, …). Returns the number of frames.
pub fn draw(
    frames: &[Frame],
    sent: &SentIndices,
    legend: &Legend<'_>,
    gif: &Path,
    png_dir: Option<&Path>,
) -> Result<usize> {
    if frames.is_empty() {
        bail!("no frames to draw: the env server recorded none");
    }
    ensure_font()?;
    let size = frame_size(frames);
    let eps = episodes(frames);
    if let Some(parent) = gif.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    {
        let root = BitMapBackend::gif(gif, size, FRAME_MS)
            .map_err(|e| anyhow::anyhow!("creating {}: {e:?}", gif.display()))?
            .into_drawing_area();
        for (f, &ep) in frames.iter().zip(&eps) {
            draw_frame(&root, f, ep, sent, legend)?;
            root.present()
                .map_err(|e| anyhow::anyhow!("writing {}: {e:?}", gif.display()))?;
        }
    }
    if let Some(dir) = png_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        for (i, (f, &ep)) in frames.iter().zip(&eps).enumerate() {
            let path = dir.join(format!("frame-{:04}.png", i + 1));
            let root = BitMapBackend::new(&path, size).into_drawing_area();
            draw_frame(&root, f, ep, sent, legend)?;
            root.present()
                .map_err(|e| anyhow::anyhow!("writing {}: {e:?}", path.display()))?;
        }
    }
    Ok(frames.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(step: u64, done: bool) -> Frame {
        Frame {
            step,
            grid: vec![
                "#####".into(),
                "#0.G#".into(),
                "#.1.#".into(),
                "#####".into(),
            ],
            views: vec![vec!["?????".into(); 5], vec!["?????".into(); 5]],
            rewards: vec![0.0, 0.0],
            done,
            success: done,
        }
    }

    #[test]
    fn a_replay_has_one_gif_frame_and_one_png_per_frame() {
        let dir = tempfile::tempdir().unwrap();
        let frames = [
            frame(0, false),
            frame(1, false),
            frame(2, true),
            frame(3, false),
        ];
        assert_eq!(
            episodes(&frames),
            vec![(1, false), (1, false), (2, true), (2, false)]
        );
        let m = dir.path().join("messages-agent-1.csv");
        std::fs::write(&m, "step,copy,sender,index\n1,0,1,5\n1,1,1,6\n").unwrap();
        let sent = SentIndices::read(dir.path(), 2).unwrap();
        assert_eq!(sent.get(1, 1), Some(5), "copy 0's index");
        assert_eq!(sent.get(0, 1), None, "agent 0 wrote no file");
        let gif = dir.path().join("r/replay.gif");
        let pngs = dir.path().join("r/frames");
        let legend = Legend {
            title: "test",
            k: Some(8),
        };
        assert_eq!(draw(&frames, &sent, &legend, &gif, Some(&pngs)).unwrap(), 4);
        let bytes = std::fs::read(&gif).unwrap();
        assert_eq!(&bytes[..6], b"GIF89a");
        // One image descriptor per frame: each frame's graphic control extension.
        let frames_in_gif = bytes
            .windows(3)
            .filter(|w| w == &[0x21, 0xF9, 0x04])
            .count();
        assert_eq!(frames_in_gif, 4);
        assert_eq!(std::fs::read_dir(&pngs).unwrap().count(), 4);
        let (w, h) = frame_size(&frames);
        let png = std::fs::read(pngs.join("frame-0001.png")).unwrap();
        assert_eq!(&png[1..4], b"PNG");
        let (pw, ph) = (
            u32::from_be_bytes(png[16..20].try_into().unwrap()),
            u32::from_be_bytes(png[20..24].try_into().unwrap()),
        );
        assert_eq!((pw, ph), (w, h));
        assert!(draw(&[], &sent, &legend, &gif, None).is_err());
    }
}
