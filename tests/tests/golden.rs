//! Golden values: what the system does today, recorded, so that a change meant to keep
//! behaviour (a redesign, a refactor) is proven to keep it.
//!
//! * the wire bytes of every step and control payload, for fixed contents;
//! * a short fixed-seed ClosedRooms run of separate processes (`launcher up`, 20k env
//!   steps, seed 7, 200 evaluation episodes, deadlines no stall reaches): its evaluation
//!   result and every agent's first and last `metrics.csv` rows (all columns but
//!   wall-clock timings).
//!
//! The values live in `tests/golden/`. A run is deterministic (lock-step, seeded
//! environments and learners, one intra-op thread), and with the agents' pinned numerics
//! the same on every x86-64 CPU with AVX2: a test forces the code paths other CPUs would
//! take and requires the recorded bits under each. A change of libtorch may move the
//! floats, and a change that alters learning on purpose changes them. Then, and only
//! then, record them again with `CLUSTERCOMM_GOLDEN_RECORD=1 cargo test --release -p e2e
//! --test golden` and say why in the commit.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use e2e::*;
use protocol::{
    encode, AgentState, Centroids, Control, Episode, EpisodeStats, Latent, Msg, Obs, ObsKind,
    Phase, RunInfo, Space, Status, SILENCE,
};

fn golden_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("golden")
}

fn recording() -> bool {
    std::env::var_os("CLUSTERCOMM_GOLDEN_RECORD").is_some_and(|v| v != "0")
}

/// Compares `actual` with the recorded file `name` (or writes it in record mode).
fn check_or_record(name: &str, actual: &serde_json::Value, compare: impl Fn(&serde_json::Value)) {
    let path = golden_dir().join(name);
    if recording() {
        std::fs::create_dir_all(golden_dir()).expect("create tests/golden");
        let text = serde_json::to_string_pretty(actual).expect("golden values serialise");
        std::fs::write(&path, text + "\n").expect("write golden file");
        eprintln!("recorded {}", path.display());
        return;
    }
    let recorded = read_json(&path);
    compare(&recorded);
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// One of each payload the processes exchange, with fixed contents.
fn payloads() -> BTreeMap<&'static str, String> {
    let obs = Obs {
        step: 41,
        phase: Phase::Train,
        obs: vec![0, 1, 0, 0, 1, 0, 0, 1, 1, 0, 0, 0],
        rewards: vec![-0.03125, 0.96875, 0.0],
        dones: vec![false, true, true],
        truncated: vec![false, false, true],
        final_obs: vec![0, 0, 1, 0],
        dense: Vec::new(),
        final_dense: Vec::new(),
        successes: vec![false, true, false],
        missed: true,
    };
    let eval_obs = Obs {
        phase: Phase::Eval,
        missed: false,
        ..obs.clone()
    };
    let dense_obs = Obs {
        obs: Vec::new(),
        final_obs: Vec::new(),
        dense: vec![0.5, -1.25, 3.0, 0.0, 0.125, -0.0625],
        final_dense: vec![2.5, -4.0],
        ..obs.clone()
    };
    let mut m = BTreeMap::new();
    m.insert("obs", hex(&encode(&obs)));
    m.insert("obs_eval", hex(&encode(&eval_obs)));
    m.insert("obs_dense", hex(&encode(&dense_obs)));
    m.insert(
        "act",
        hex(&encode(&protocol::Act {
            step: 41,
            actions: vec![0, 4, 2],
        })),
    );
    m.insert(
        "msg_k8",
        hex(&encode(&Msg {
            step: 41,
            indices: vec![7, 0, 3, 5, 1],
        })),
    );
    m.insert(
        "msg_k16_silence",
        hex(&encode(&Msg {
            step: 9,
            indices: vec![15, SILENCE, 2],
        })),
    );
    m.insert(
        "latent",
        hex(&encode(&Latent {
            step: 41,
            dim: 2,
            values: vec![0.5, -1.25, 3.0, 0.0],
        })),
    );
    m.insert(
        "centroids",
        hex(&encode(&Centroids {
            k: 2,
            dim: 2,
            centres: vec![1.0, 2.0, -0.5, 0.25],
        })),
    );
    m.insert(
        "status",
        hex(&encode(&Status {
            agent: 1,
            state: AgentState::Updating,
            step: 128,
        })),
    );
    m.insert(
        "episodes",
        hex(&encode(&EpisodeStats {
            step: 64,
            phase: Phase::Eval,
            episodes: vec![Episode {
                copy: 3,
                returns: vec![0.75, -0.5],
                success: true,
                steps: 12,
            }],
        })),
    );
    m.insert(
        "run_info",
        hex(&encode(&RunInfo {
            env: "closedrooms".into(),
            agents: 2,
            copies: 16,
            obs_kind: ObsKind::Cells,
            spaces: vec![
                Space {
                    obs_dim: 825,
                    actions: 5,
                    noop_action: 0,
                };
                2
            ],
            max_steps: 32,
            train_steps: 50_000,
            comm: Some(protocol::CommMode::ClusterSpherical),
            k: Some(8),
        })),
    );
    m.insert(
        "run_info_dense",
        hex(&encode(&RunInfo {
            env: "pettingzoo:mpe2:simple_speaker_listener_v4".into(),
            agents: 2,
            copies: 4,
            obs_kind: ObsKind::Dense,
            spaces: vec![
                Space {
                    obs_dim: 3,
                    actions: 3,
                    noop_action: 0,
                },
                Space {
                    obs_dim: 11,
                    actions: 5,
                    noop_action: 0,
                },
            ],
            max_steps: 25,
            train_steps: 1_000_000,
            comm: Some(protocol::CommMode::Cluster),
            k: Some(4),
        })),
    );
    m.insert(
        "control",
        hex(&encode(&Control::Shutdown {
            reason: "done".into(),
        })),
    );
    m
}

#[test]
fn every_payload_has_the_recorded_wire_bytes() {
    let actual = payloads();
    let value = serde_json::to_value(&actual).expect("hex strings serialise");
    check_or_record("wire.json", &value, |recorded| {
        for (name, hex) in &actual {
            let want = recorded
                .get(*name)
                .and_then(|v| v.as_str())
                .unwrap_or_else(|| panic!("tests/golden/wire.json has no `{name}`"));
            assert_eq!(hex, want, "the wire bytes of `{name}` changed");
        }
        let names = recorded.as_object().map_or(0, |o| o.len());
        assert_eq!(names, actual.len(), "wire.json names other payloads");
    });
}

/// Decodes `bytes` as a `T` and encodes it again: the bytes a Rust receiver accepts.
fn reencode<T: protocol::Payload>(bytes: &[u8]) -> Vec<u8> {
    let v: T = protocol::decode(bytes, &protocol::Expect::default())
        .unwrap_or_else(|e| panic!("the recorded bytes do not decode: {e}"));
    encode(&v)
}

/// The recorded bytes are also what `python/tests/test_wire.py` encodes byte for byte,
/// so this is Rust's decoder on the Python client's bytes: each decodes, and encodes back
/// to the same bytes.
#[test]
fn every_recorded_payload_decodes_and_encodes_back_to_the_same_bytes() {
    let recorded = read_json(&golden_dir().join("wire.json"));
    let recorded = recorded.as_object().expect("wire.json is an object");
    for (name, hex) in recorded {
        let hex = hex.as_str().expect("hex strings");
        let bytes: Vec<u8> = (0..hex.len())
            .step_by(2)
            .map(|i| u8::from_str_radix(&hex[i..i + 2], 16).expect("hex digits"))
            .collect();
        let again = match name.as_str() {
            "obs" | "obs_eval" | "obs_dense" => reencode::<Obs>(&bytes),
            "act" => reencode::<protocol::Act>(&bytes),
            "msg_k8" | "msg_k16_silence" => reencode::<Msg>(&bytes),
            "latent" => reencode::<Latent>(&bytes),
            "centroids" => reencode::<Centroids>(&bytes),
            "status" => reencode::<Status>(&bytes),
            "episodes" => reencode::<EpisodeStats>(&bytes),
            "run_info" | "run_info_dense" => reencode::<RunInfo>(&bytes),
            "control" => reencode::<Control>(&bytes),
            other => panic!("wire.json names an unknown payload `{other}`"),
        };
        assert_eq!(again, bytes, "`{name}` does not encode back to its bytes");
    }
}

/// Columns of `metrics.csv` that measure the machine, not the learning.
const TIMINGS: [&str; 3] = ["time/update_ms", "charts/SPS", "time/wall_s"];

/// The first and last rows of a metrics file, as column → value, timings left out.
fn first_and_last_rows(path: &Path) -> serde_json::Value {
    let text =
        std::fs::read_to_string(path).unwrap_or_else(|e| panic!("read {}: {e}", path.display()));
    let mut lines = text.lines();
    let header: Vec<&str> = lines
        .next()
        .expect("metrics.csv has a header")
        .split(',')
        .collect();
    let rows: Vec<&str> = lines.filter(|l| !l.is_empty()).collect();
    assert!(
        rows.len() >= 2,
        "{} has {} rows",
        path.display(),
        rows.len()
    );
    let pick = |line: &str| {
        let cells: serde_json::Map<String, serde_json::Value> = header
            .iter()
            .zip(line.split(','))
            .filter(|(h, _)| !TIMINGS.contains(h))
            .map(|(h, v)| (h.to_string(), serde_json::Value::String(v.to_string())))
            .collect();
        serde_json::Value::Object(cells)
    };
    serde_json::json!({
        "rows": rows.len(),
        "first": pick(rows[0]),
        "last": pick(rows[rows.len() - 1]),
    })
}

/// Two printed numbers agree to the 6 decimals `metrics.csv` keeps (one unit of the last
/// place for a rounding that fell the other way), or are the same text.
fn same_number(a: &str, b: &str) -> bool {
    if a == b {
        return true;
    }
    match (a.parse::<f64>(), b.parse::<f64>()) {
        (Ok(x), Ok(y)) => (x - y).abs() <= 1.5e-6 * x.abs().max(1.0),
        _ => false,
    }
}

fn compare_rows(
    agent: &str,
    which: &str,
    actual: &serde_json::Value,
    recorded: &serde_json::Value,
) {
    let (Some(a), Some(r)) = (actual.as_object(), recorded.as_object()) else {
        panic!("{agent} {which}: rows must be objects");
    };
    let columns: Vec<&String> = r.keys().collect();
    assert_eq!(
        a.keys().collect::<Vec<_>>(),
        columns,
        "{agent} {which}: the metrics.csv columns changed"
    );
    let changed: Vec<String> = r
        .iter()
        .filter_map(|(col, want)| {
            let got = a[col].as_str().unwrap_or_default();
            let want = want.as_str().unwrap_or_default();
            (!same_number(got, want)).then(|| format!("`{col}` is {got}, recorded {want}"))
        })
        .collect();
    assert!(
        changed.is_empty(),
        "{agent} {which} row changed:\n{}",
        changed.join("\n")
    );
}

/// Runs the golden configuration with `env` added to the launcher's environment (which
/// its agents inherit) and returns what is recorded of it, after checking that it had no
/// timing-dependent event and that every agent pinned its numerics (unless `env` turns the
/// pinning off).
fn golden_run(tag: &str, env: &[(&str, &str)]) -> serde_json::Value {
    let _heavy = heavy_lock();
    let scratch = Scratch::new(tag);
    let dir = scratch.join("run");
    let dir_s = dir.display().to_string();
    let args = [
        "up",
        "--env",
        "closedrooms",
        "--agents",
        "2",
        "--comm",
        "cluster",
        "--steps",
        "20k",
        "--seed",
        "7",
        "--eval-episodes",
        "200",
        "--quiet",
        "--run-dir",
        &dir_s,
        // Deadlines far beyond any stall of a loaded machine: a late message heard as
        // silence, or a late action replaced by the no-op, would make the run depend on
        // timing.
        "--agent-arg=--msg-deadline-ms=10000",
        "--env-arg=--step-deadline-ms=10000",
    ];
    let mut cmd = command(&binary("launcher", "CC_LAUNCHER_BIN"));
    cmd.args(args);
    for (k, v) in env {
        cmd.env(k, v);
    }
    let mut child = Child::spawn(cmd, scratch.path(), "golden-up");
    match child.wait_timeout(Duration::from_secs(600)) {
        Some(s) if s.success() => {}
        other => panic!(
            "`launcher {}` with {env:?} ended with {other:?}:\n{}",
            args.join(" "),
            child.log_tail(40)
        ),
    }
    let summary = read_json(&dir.join("summary.json"));
    for (counter, ptr) in [
        ("missed actions", "/missed_actions"),
        ("absent steps", "/absent_steps"),
    ] {
        assert_eq!(
            json_u64s(&summary, ptr).iter().sum::<u64>(),
            0,
            "{counter} make a run depend on timing: the golden run needs none"
        );
    }
    let native = env
        .iter()
        .any(|(k, v)| *k == "CLUSTERCOMM_NUMERICS" && *v == "native");
    let mut agents = serde_json::Map::new();
    for k in 0..2 {
        let name = format!("agent-{k}");
        let counters = read_json(&dir.join(&name).join("counters.json"));
        let mode = counters.pointer("/numerics/mode").and_then(|m| m.as_str());
        let want = if native { "native" } else { "pinned" };
        assert_eq!(mode, Some(want), "{name}'s numerics with {env:?}");
        if !native {
            assert_eq!(
                counters
                    .pointer("/numerics/mkl_cbwr")
                    .and_then(|m| m.as_str()),
                Some("COMPATIBLE,STRICT"),
                "{name}: MKL reports the pinned branch"
            );
        }
        agents.insert(
            name.clone(),
            first_and_last_rows(&dir.join(&name).join("metrics.csv")),
        );
    }
    let eval = summary.get("eval").cloned().expect("summary.json has eval");
    serde_json::json!({
        "env_steps": summary.get("env_steps"),
        "eval": {
            "episodes": eval.get("episodes"),
            "mean_reward": eval.get("mean_reward"),
            "success_rate": eval.get("success_rate"),
            "mean_steps": eval.get("mean_steps"),
        },
        "agents": agents,
    })
}

/// Asserts that a golden run's values are the recorded ones.
fn assert_recorded(actual: &serde_json::Value, recorded: &serde_json::Value, how: &str) {
    assert_eq!(
        actual["env_steps"], recorded["env_steps"],
        "{how}: env steps changed"
    );
    for field in ["episodes", "mean_reward", "success_rate", "mean_steps"] {
        assert_eq!(
            actual["eval"][field], recorded["eval"][field],
            "{how}: the evaluation's {field} changed"
        );
    }
    for k in 0..2 {
        let name = format!("agent-{k}");
        let (a, r) = (&actual["agents"][&name], &recorded["agents"][&name]);
        assert_eq!(
            a["rows"], r["rows"],
            "{how}: {name}: number of updates changed"
        );
        compare_rows(&format!("{how}: {name}"), "first", &a["first"], &r["first"]);
        compare_rows(&format!("{how}: {name}"), "last", &a["last"], &r["last"]);
    }
}

#[test]
fn a_fixed_seed_closedrooms_run_gives_the_recorded_result() {
    let actual = golden_run("golden-closedrooms", &[]);
    check_or_record("closedrooms-seed7.json", &actual, |recorded| {
        assert_recorded(&actual, recorded, "the machine's own paths");
    });
}

/// The code paths another CPU would take, forced here: MKL's other branches, libtorch's
/// other vector widths (whichever this CPU has; one it lacks falls back to the widest it
/// has), and our own passes without AVX2. The pinned numerics must give the recorded bits
/// under every one of them, which is what makes the record hold on other machines.
#[test]
fn the_golden_run_gives_the_same_bits_on_every_code_path_forced_here() {
    if recording() {
        return;
    }
    let recorded = read_json(&golden_dir().join("closedrooms-seed7.json"));
    let paths: [&[(&str, &str)]; 3] = [
        &[("MKL_CBWR", "AUTO"), ("ATEN_CPU_CAPABILITY", "default")],
        &[("MKL_CBWR", "AVX512"), ("ATEN_CPU_CAPABILITY", "avx512")],
        &[("CLUSTERCOMM_SIMD", "off")],
    ];
    for (i, env) in paths.into_iter().enumerate() {
        let actual = golden_run(&format!("golden-path-{i}"), env);
        assert_recorded(&actual, &recorded, &format!("forced {env:?}"));
    }
}
