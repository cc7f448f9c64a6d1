//! Episode replays: the states an env server recorded at evaluation
//! (`env-server serve --record-frames`), with the cluster index each agent sent at each
//! step (`agent --record-messages`), drawn as an animated GIF and as PNG frames.
//!
//! A frame shows copy 0's grid (walls, floor, goals, doors, food), each agent as a disc
//! in its own colour with the outline of its 5 × 5 view, and beside the grid, per agent,
//! the index it sent at that step with the codebook size (or that it sends none): see
//! `env_server::picture`.

use std::collections::HashMap;
use std::path::Path;

use anyhow::{bail, Context, Result};
use env_server::picture::{self, Legend};
use env_server::server::Frame;
use runfiles::metrics::MetricsTable;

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
            // With --msg-indices M the first of the M indices is drawn.
            let index = t.values("index").or_else(|| t.values("index_0"));
            let (Some(step), Some(copy), Some(index)) = (t.values("step"), t.values("copy"), index)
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
    let lookup = |agent, step| sent.get(agent, step);
    if let Some(parent) = gif.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent)
            .with_context(|| format!("creating {}", parent.display()))?;
    }
    picture::gif(frames, &lookup, legend, gif)?;
    if let Some(dir) = png_dir {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
        let size = picture::frame_size(frames);
        for (i, (f, at)) in frames.iter().zip(picture::episodes(frames)).enumerate() {
            let path = dir.join(format!("frame-{:04}.png", i + 1));
            picture::png(f, at, &lookup, legend, size, &path)?;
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
            picture::episodes(&frames),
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
        let (w, h) = picture::frame_size(&frames);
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
