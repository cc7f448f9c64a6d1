//! `launcher replay`: a trained ClosedRooms team plays two episodes in separate processes
//! from read-only checkpoints, and the GIF, the PNG frames, the recorded frames and the
//! recorded messages agree with each other and with the run.

use std::path::Path;
use std::time::Duration;

use e2e::*;

/// Frames of an animated GIF, decoded.
fn gif_frames(path: &Path) -> (usize, (u16, u16)) {
    let file = std::fs::File::open(path).expect("open the GIF");
    let mut opts = gif::DecodeOptions::new();
    opts.set_color_output(gif::ColorOutput::Indexed);
    let mut d = opts.read_info(file).expect("a GIF");
    let size = (d.width(), d.height());
    let mut n = 0;
    while d.read_next_frame().expect("a whole frame").is_some() {
        n += 1;
    }
    (n, size)
}

#[test]
fn a_replay_draws_every_step_of_the_episodes_with_the_indices_sent() {
    let _heavy = heavy_lock();
    let scratch = Scratch::new("replay");
    let run = scratch.join("run");
    let run_s = run.display().to_string();
    let launcher = binary("launcher", "CC_LAUNCHER_BIN");
    let up = [
        "up",
        "--env",
        "closedrooms",
        "--agents",
        "2",
        "--steps",
        "12k",
        "--eval-episodes",
        "10",
        "--quiet",
        "--run-dir",
        &run_s,
    ];
    let mut cmd = command(&launcher);
    cmd.args(up);
    Child::spawn(cmd, scratch.path(), "replay-up").expect_success(Duration::from_secs(600));
    let checkpoints = |k: usize| {
        std::fs::read_dir(run.join(format!("agent-{k}/checkpoints")))
            .map(|d| d.count())
            .unwrap_or(0)
    };
    let before = (checkpoints(0), checkpoints(1));

    let gif = scratch.join("out/replay.gif");
    let gif_s = gif.display().to_string();
    let out = run_cli(
        &launcher,
        &[
            "replay",
            &run_s,
            "--episodes",
            "2",
            "--seed",
            "5",
            "--quiet",
            "--out",
            &gif_s,
        ],
        scratch.path(),
        "replay",
    );
    assert!(
        out.status.success(),
        "launcher replay failed:\n{}",
        out.stderr
    );
    assert!(out.stdout.contains("of 2 episodes"), "{}", out.stdout);

    let dir = only_subdir(&run, "replay-");
    let frames: Vec<serde_json::Value> = std::fs::read_to_string(dir.join("frames.jsonl"))
        .expect("frames.jsonl")
        .lines()
        .map(|l| serde_json::from_str(l).expect("a frame"))
        .collect();
    // Two episodes of one copy: the second starts at the one frame after the first whose
    // done flag is set.
    let starts = frames.iter().skip(1).filter(|f| f["done"] == true).count();
    assert_eq!(
        starts, 1,
        "two episodes, so one episode start after the first"
    );
    assert!(frames
        .iter()
        .enumerate()
        .all(|(i, f)| f["step"] == i as u64));
    for f in &frames {
        assert_eq!(
            f["grid"].as_array().map(Vec::len),
            Some(5),
            "ClosedRooms is 5 rows"
        );
        assert_eq!(f["views"].as_array().map(Vec::len), Some(2));
    }
    let (n, (w, h)) = gif_frames(&gif);
    assert_eq!(n, frames.len(), "one GIF frame per recorded step");
    assert!(w > 7 * 30 && h >= 5 * 30, "{w}×{h}");
    let pngs = std::fs::read_dir(dir.join("frames"))
        .expect("PNG frames")
        .count();
    assert_eq!(pngs, frames.len());
    for k in 0..2 {
        let m = std::fs::read_to_string(dir.join(format!("messages-agent-{k}.csv")))
            .expect("the recorded messages");
        let rows: Vec<&str> = m.lines().skip(1).collect();
        assert_eq!(m.lines().next(), Some("step,copy,sender,index"));
        assert_eq!(
            rows.len(),
            frames.len(),
            "agent {k}: one index per step of copy 0"
        );
        for (t, row) in rows.iter().enumerate() {
            let f: Vec<u64> = row
                .split(',')
                .map(|x| x.parse().expect("a number"))
                .collect();
            assert_eq!(&f[..3], &[t as u64, 0, k as u64], "{row}");
            assert!(f[3] < 8, "index {} of K = 8", f[3]);
        }
    }
    let s = read_json(&dir.join("summary.json"));
    assert_eq!(s["eval"]["episodes"], 2);
    assert_eq!(
        (checkpoints(0), checkpoints(1)),
        before,
        "a replay leaves the run's checkpoints alone"
    );
}
