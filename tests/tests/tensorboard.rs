//! TensorBoard event files, read back by TensorBoard's own reader: a short ClosedRooms
//! run, then `EventAccumulator` (from the `tensorboard` package on PyPI) loads every
//! agent's file and the env server's, and each scalar must equal its `metrics.csv` value
//! (to float32 precision) at the same `global_step`.
//!
//! Needs the Python of a venv with `tensorboard` in `CLUSTERCOMM_TB_PYTHON`, which
//! `./run.sh test` installs and sets (`scripts/env.sh`, `ensure_tensorboard`); without it
//! the test says so on stderr and passes (`CC_E2E_REQUIRE_TENSORBOARD=1` makes that a
//! failure, as CI does).

use std::path::Path;
use std::process::Command;
use std::time::Duration;

use e2e::*;
use runfiles::metrics::MetricsTable;
use serde_json::Value;

/// Prints each folder's scalars and texts as TensorBoard's reader sees them.
const READER: &str = r#"
import json, sys
from tensorboard.backend.event_processing import event_accumulator as ea
out = {}
for d in sys.argv[1:]:
    acc = ea.EventAccumulator(d, size_guidance={ea.SCALARS: 0, ea.TENSORS: 0})
    acc.Reload()
    tags = acc.Tags()
    out[d] = {
        "scalars": {t: [[e.step, e.value] for e in acc.Scalars(t)] for t in tags["scalars"]},
        "texts": {t: [e.tensor_proto.string_val[0].decode() for e in acc.Tensors(t)]
                  for t in tags["tensors"]},
    }
print(json.dumps(out))
"#;

fn python() -> Option<String> {
    let py = std::env::var("CLUSTERCOMM_TB_PYTHON").ok();
    if py.is_none() {
        assert!(
            std::env::var_os("CC_E2E_REQUIRE_TENSORBOARD").is_none_or(|v| v != "1"),
            "CC_E2E_REQUIRE_TENSORBOARD=1 but CLUSTERCOMM_TB_PYTHON is not set (./run.sh test sets it)"
        );
        eprintln!(
            "[e2e] SKIPPED tensorboard test: CLUSTERCOMM_TB_PYTHON is not set (./run.sh test \
             installs TensorBoard and sets it)"
        );
    }
    py
}

fn read_back(python: &str, dirs: &[&Path]) -> Value {
    let out = Command::new(python)
        .arg("-c")
        .arg(READER)
        .args(dirs)
        .output()
        .expect("run TensorBoard's reader");
    assert!(
        out.status.success(),
        "TensorBoard's reader failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("the reader prints JSON")
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-5 * a.abs().max(b.abs()).max(1.0)
}

#[test]
fn event_files_hold_the_metrics_and_tensorboard_reads_them() {
    let Some(python) = python() else {
        return;
    };
    let _heavy = heavy_lock();
    let scratch = Scratch::new("tensorboard");
    let dir = scratch.join("run");
    let dir_s = dir.display().to_string();
    let args = [
        "up",
        "--env",
        "closedrooms",
        "--agents",
        "2",
        "--steps",
        "12k",
        "--eval-episodes",
        "20",
        "--quiet",
        "--run-dir",
        &dir_s,
    ];
    let mut cmd = command(&binary("launcher", "CC_LAUNCHER_BIN"));
    cmd.args(args);
    let mut child = Child::spawn(cmd, scratch.path(), "tb-up");
    child.expect_success(Duration::from_secs(600));

    let agents = [dir.join("agent-0"), dir.join("agent-1")];
    let read = read_back(&python, &[&dir, &agents[0], &agents[1]]);
    for a in &agents {
        let got = &read[a.display().to_string()];
        let table = MetricsTable::read(&a.join("metrics.csv")).expect("metrics.csv");
        assert!(table.len() >= 2, "a run of several updates");
        let steps = table.values("global_step").expect("global_step");
        let mut compared = 0;
        for name in table.columns().iter().skip(2) {
            let csv = table.values(name).expect("a column of the header");
            let expected: Vec<(u64, f64)> = steps
                .iter()
                .zip(&csv)
                .filter_map(|(s, v)| Some(((*s)? as u64, (*v)?)))
                .collect();
            let points = got["scalars"][name.as_str()].as_array();
            if expected.is_empty() {
                assert!(
                    points.is_none(),
                    "{name}: no value in metrics.csv, yet an event"
                );
                continue;
            }
            let points = points.unwrap_or_else(|| panic!("{}: no scalar {name}", a.display()));
            assert_eq!(points.len(), expected.len(), "{name}: one point per row");
            for (p, (step, v)) in points.iter().zip(&expected) {
                assert_eq!(
                    p[0].as_u64(),
                    Some(*step),
                    "{name}: the step is global_step"
                );
                let tb = p[1].as_f64().expect("a number");
                assert!(
                    close(tb, *v),
                    "{name} at {step}: {tb} in TensorBoard, {v} in metrics.csv"
                );
            }
            compared += 1;
        }
        assert!(compared >= 20, "only {compared} scalars compared");
        for tag in ["charts/episodic_return", "losses/value_loss", "charts/SPS"] {
            assert!(
                got["scalars"][tag].is_array(),
                "{tag} missing (CleanRL's name)"
            );
        }
        let config = got["texts"]["config"][0]
            .as_str()
            .expect("the config as text");
        assert!(config.contains("\"closedrooms\""), "{config}");
    }

    let env = &read[dir_s.as_str()];
    let summary = read_json(&dir.join("summary.json"));
    let success = env["scalars"]["team/success_rate"]
        .as_array()
        .expect("the team's training curve");
    assert!(success.len() >= 2, "{success:?}");
    let episodes: f64 = env["scalars"]["team/episodes"]
        .as_array()
        .expect("episodes per window")
        .iter()
        .map(|p| p[1].as_f64().unwrap_or(0.0))
        .sum();
    let stats = read_json(&dir.join("env-stats.json"));
    let trained = stats["train"]["episodes"].as_f64().expect("train episodes");
    assert_eq!(episodes, trained, "every training episode in one window");
    let eval = env["scalars"]["eval/success_rate"][0][1]
        .as_f64()
        .expect("the evaluation's success");
    let want = summary["eval"]["success_rate"]
        .as_f64()
        .expect("eval success");
    assert!(
        close(eval, want),
        "eval success {eval} in TensorBoard, {want} in summary.json"
    );
    let config = env["texts"]["config"][0].as_str().expect("the env config");
    assert!(config.contains("closedrooms"), "{config}");
}
