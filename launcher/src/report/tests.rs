//! Tests of the report: records, tables, curves and figures.

use super::*;

fn ev(episodes: u64, mean_reward: f64, success_rate: f64, mean_steps: f64) -> EpisodeSummary {
    EpisodeSummary {
        episodes,
        mean_reward,
        success_rate,
        mean_steps,
    }
}

#[allow(clippy::too_many_arguments)]
pub(super) fn rec(
    env: &str,
    comm: &str,
    seed: u64,
    dir: &str,
    env_steps: u64,
    wall_seconds: f64,
    env_steps_per_sec: f64,
    eval: EpisodeSummary,
) -> RunRecord {
    RunRecord {
        env: env.into(),
        comm: comm.into(),
        seed,
        run_dir: dir.into(),
        env_steps,
        wall_seconds,
        env_steps_per_sec,
        eval,
        build: BuildInfo::default(),
        missed_actions: 0,
        absent_steps: 0,
        silences_received: 0,
        faults: false,
        channel: None,
    }
}

/// Three ClosedRooms seeds of ClusterComm given out of order (values chosen so that
/// mean and sample std are exact in binary) and an unevaluated Bottleneck run.
fn small_set() -> Vec<RunRecord> {
    vec![
        rec(
            "closedrooms",
            "cluster",
            2,
            "/o/c,2",
            50000,
            12.0,
            5000.0,
            ev(1000, 0.75, 1.0, 4.0),
        ),
        rec(
            "closedrooms",
            "cluster",
            0,
            "/o/c/0",
            50000,
            10.0,
            5000.0,
            ev(1000, 0.25, 0.5, 2.0),
        ),
        rec(
            "bottleneck:3",
            "random",
            0,
            "/o/b/0",
            1500000,
            100.0,
            15000.0,
            ev(0, 0.0, 0.0, 0.0),
        ),
        rec(
            "closedrooms",
            "cluster",
            1,
            "/o/c/1",
            50000,
            8.0,
            5000.0,
            ev(1000, 0.5, 0.75, 3.0),
        ),
    ]
}

#[test]
fn names_labels_and_folders() {
    assert_eq!(
        METHOD_ORDER.map(method_name),
        [
            "NoComm",
            "LatentComm",
            "ClusterComm",
            "ClusterComm (Spher.)",
            "CentroidComm",
            "Random"
        ]
    );
    assert_eq!(method_name("other"), "other");
    assert_eq!(env_label("bottleneck", 3), "bottleneck:3");
    assert_eq!(env_label("ClosedRooms", 2), "closedrooms");
    assert_eq!(env_dir("bottleneck:3"), "bottleneck-3");
    assert_eq!(env_dir("a b/c"), "a_b_c");
    assert_eq!(env_label_from_dir("bottleneck-4"), "bottleneck:4");
    assert_eq!(env_label_from_dir("redbluedoors"), "redbluedoors");
    assert_eq!(env_heading("bottleneck:3"), "Bottleneck, 3 agents");
    assert_eq!(env_heading("lbf"), "Level-based Foraging");
    assert_eq!(env_heading("closedrooms"), "ClosedRooms");
    assert_eq!(fmt_steps(1_500_000.0), "1.5M");
    assert_eq!(fmt_steps(400_000.0), "400k");
    assert_eq!(fmt_steps(2_500.0), "2.5k");
    assert_eq!(fmt_steps(0.0), "0");
    assert_eq!(fixed(-0.001, 2), "0.00");
    assert_eq!(fixed(-0.006, 2), "-0.01");
    assert_eq!(fixed(0.126, 1), "0.1");
}

#[test]
fn markdown_has_one_table_per_env_in_the_papers_layout() {
    let runs = vec![
        rec(
            "closedrooms",
            "cluster",
            1,
            "/r/1",
            50000,
            8.0,
            6250.0,
            ev(1000, 0.82, 0.99, 3.05),
        ),
        rec(
            "bottleneck:3",
            "random",
            0,
            "/r/2",
            1500000,
            100.0,
            15000.0,
            ev(0, 0.0, 0.0, 0.0),
        ),
        rec(
            "closedrooms",
            "none",
            0,
            "/r/3",
            50000,
            7.5,
            6666.0,
            ev(1000, 0.40, 0.49, 2.60),
        ),
        rec(
            "closedrooms",
            "cluster",
            0,
            "/r/4",
            50000,
            10.0,
            5000.0,
            ev(1000, 0.80, 0.97, 3.15),
        ),
        rec(
            "bottleneck:3",
            "latent",
            0,
            "/r/5",
            1500000,
            200.0,
            7500.0,
            ev(1000, 0.6, 0.98, 12.07),
        ),
        rec(
            "closedrooms",
            "fancy",
            0,
            "/r/6",
            50000,
            1.0,
            50000.0,
            ev(10, 0.5, 0.5, 5.0),
        ),
        rec(
            "bottleneck:3",
            "random",
            1,
            "/r/7",
            1500000,
            300.0,
            5000.0,
            ev(1000, -0.76, 0.0, 26.83),
        ),
    ];
    let expected = "# Results\n\
\n\
Evaluation of the trained policies: for each run the mean over its evaluation episodes, then mean ± sample standard deviation over seeds. Commit: the git commit the runs were built from (dirty: with uncommitted changes; unknown: not recorded).\n\
\n\
Succ. IQM: the interquartile mean of the success rate over seeds with its 95 % stratified-bootstrap confidence interval (2000 resamples), after rliable (Agarwal et al., 2021). P(X > Y): the probability that a run of X has a higher success rate than a run of Y (ties count one half), with its 95 % bootstrap interval.\n\
\n\
## ClosedRooms\n\
\n\
| Algorithm | Rew. | Succ. | Steps | Succ. IQM [95 % CI] | Seeds | Env steps | Wall s | Commit |\n\
|:---|---:|---:|---:|---:|---:|---:|---:|:---|\n\
| NoComm | 0.40 | 0.49 | 2.60 | 0.49 [0.49, 0.49] | 1 | 50000 | 7.5 | unknown |\n\
| ClusterComm | 0.81 ± 0.01 | 0.98 ± 0.01 | 3.10 ± 0.07 | 0.98 [0.97, 0.99] | 2 | 50000 | 9.0 | unknown |\n\
| fancy | 0.50 | 0.50 | 5.00 | 0.50 [0.50, 0.50] | 1 | 50000 | 1.0 | unknown |\n\
\n\
P(ClusterComm > NoComm) = 1.00 [1.00, 1.00].\n\
\n\
## Bottleneck, 3 agents\n\
\n\
| Algorithm | Rew. | Succ. | Steps | Succ. IQM [95 % CI] | Seeds | Env steps | Wall s | Commit |\n\
|:---|---:|---:|---:|---:|---:|---:|---:|:---|\n\
| LatentComm | 0.60 | 0.98 | 12.07 | 0.98 [0.98, 0.98] | 1 | 1500000 | 200.0 | unknown |\n\
| Random | -0.76 | 0.00 | 26.83 | 0.00 [0.00, 0.00] | 1 of 2 | 1500000 | 200.0 | unknown |\n";
    assert_eq!(results_markdown(&runs), expected);
    // Deterministic whatever the input order within a cell.
    let mut shuffled = runs.clone();
    shuffled.swap(0, 3);
    assert_eq!(results_markdown(&shuffled), expected);
}

#[test]
fn csv_has_every_field_in_table_order() {
    assert_eq!(
            results_csv(&small_set()),
            "env,comm,method,seed,run_dir,env_steps,wall_seconds,env_steps_per_sec,episodes,mean_reward,success_rate,mean_steps,commit,dirty,missed_actions,absent_steps,silences_received,faults\n\
             closedrooms,cluster,ClusterComm,0,/o/c/0,50000,10,5000,1000,0.25,0.5,2,unknown,,0,0,0,false\n\
             closedrooms,cluster,ClusterComm,1,/o/c/1,50000,8,5000,1000,0.5,0.75,3,unknown,,0,0,0,false\n\
             closedrooms,cluster,ClusterComm,2,\"/o/c,2\",50000,12,5000,1000,0.75,1,4,unknown,,0,0,0,false\n\
             bottleneck:3,random,Random,0,/o/b/0,1500000,100,15000,0,0,0,0,unknown,,0,0,0,false\n"
        );
}

#[test]
fn json_holds_runs_and_tables_in_order() {
    let expected = r#"{
  "commits": [
    "unknown"
  ],
  "bootstrap_samples": 2000,
  "runs": [
    {
      "env": "closedrooms",
      "comm": "cluster",
      "seed": 0,
      "run_dir": "/o/c/0",
      "env_steps": 50000,
      "wall_seconds": 10.0,
      "env_steps_per_sec": 5000.0,
      "eval": {
        "episodes": 1000,
        "mean_reward": 0.25,
        "success_rate": 0.5,
        "mean_steps": 2.0
      },
      "build": {
        "commit": "unknown",
        "dirty": null
      },
      "missed_actions": 0,
      "absent_steps": 0,
      "silences_received": 0,
      "faults": false
    },
    {
      "env": "closedrooms",
      "comm": "cluster",
      "seed": 1,
      "run_dir": "/o/c/1",
      "env_steps": 50000,
      "wall_seconds": 8.0,
      "env_steps_per_sec": 5000.0,
      "eval": {
        "episodes": 1000,
        "mean_reward": 0.5,
        "success_rate": 0.75,
        "mean_steps": 3.0
      },
      "build": {
        "commit": "unknown",
        "dirty": null
      },
      "missed_actions": 0,
      "absent_steps": 0,
      "silences_received": 0,
      "faults": false
    },
    {
      "env": "closedrooms",
      "comm": "cluster",
      "seed": 2,
      "run_dir": "/o/c,2",
      "env_steps": 50000,
      "wall_seconds": 12.0,
      "env_steps_per_sec": 5000.0,
      "eval": {
        "episodes": 1000,
        "mean_reward": 0.75,
        "success_rate": 1.0,
        "mean_steps": 4.0
      },
      "build": {
        "commit": "unknown",
        "dirty": null
      },
      "missed_actions": 0,
      "absent_steps": 0,
      "silences_received": 0,
      "faults": false
    },
    {
      "env": "bottleneck:3",
      "comm": "random",
      "seed": 0,
      "run_dir": "/o/b/0",
      "env_steps": 1500000,
      "wall_seconds": 100.0,
      "env_steps_per_sec": 15000.0,
      "eval": {
        "episodes": 0,
        "mean_reward": 0.0,
        "success_rate": 0.0,
        "mean_steps": 0.0
      },
      "build": {
        "commit": "unknown",
        "dirty": null
      },
      "missed_actions": 0,
      "absent_steps": 0,
      "silences_received": 0,
      "faults": false
    }
  ],
  "tables": {
    "closedrooms": {
      "cluster": {
        "method": "ClusterComm",
        "seeds": 3,
        "runs": 3,
        "mean_reward": {
          "mean": 0.5,
          "std": 0.25
        },
        "success_rate": {
          "mean": 0.75,
          "std": 0.25
        },
        "mean_steps": {
          "mean": 3.0,
          "std": 1.0
        },
        "success_iqm": {
          "point": 0.75,
          "lo": 0.5,
          "hi": 1.0
        },
        "reward_iqm": {
          "point": 0.5,
          "lo": 0.25,
          "hi": 0.75
        },
        "env_steps": 50000.0,
        "wall_seconds": 10.0,
        "commits": [
          "unknown"
        ]
      }
    },
    "bottleneck:3": {
      "random": {
        "method": "Random",
        "seeds": 0,
        "runs": 1,
        "mean_reward": {
          "mean": null,
          "std": null
        },
        "success_rate": {
          "mean": null,
          "std": null
        },
        "mean_steps": {
          "mean": null,
          "std": null
        },
        "success_iqm": null,
        "reward_iqm": null,
        "env_steps": 1500000.0,
        "wall_seconds": 100.0,
        "commits": [
          "unknown"
        ]
      }
    }
  },
  "improvements": []
}
"#;
    let got = results_json(&small_set()).unwrap();
    assert_eq!(got, expected);
    // And the runs read back as records.
    let v: serde_json::Value = serde_json::from_str(&got).unwrap();
    let back: Vec<RunRecord> = serde_json::from_value(v["runs"].clone()).unwrap();
    assert_eq!(back[2], small_set()[0]);
}

fn write(path: &Path, text: &str) {
    std::fs::create_dir_all(path.parent().unwrap()).unwrap();
    std::fs::write(path, text).unwrap();
}

fn config_json(copies: usize, steps: u64) -> String {
    crate::run::test_config_json(copies, steps, 0).to_string()
}

#[test]
fn training_curve_bins_training_episodes_by_env_steps() {
    let dir = tempfile::tempdir().unwrap();
    write(&dir.path().join("config.json"), &config_json(2, 8));
    // Episodes end after (step + 1) × 2 env steps: 2, 4, 6, 8. The eval row and the
    // last row, cut short by a kill, do not count.
    write(
        &dir.path().join("episodes.csv"),
        "step,phase,copy,success,steps,mean_return,return_0,return_1\n\
             0,train,0,1,1,0.50000,0.5,0.5\n\
             1,train,1,0,2,-0.25000,-0.25,-0.25\n\
             2,train,0,1,3,0.25000,0.25,0.25\n\
             3,train,1,1,4,0.75000,0.75,0.75\n\
             5,eval,0,0,9,-1.00000,-1,-1\n\
             4,train,0,1",
    );
    let c = training_curve(dir.path(), 2).unwrap();
    assert_eq!(
        c,
        vec![
            CurvePoint {
                env_steps: 2.0,
                success_rate: 0.5,
                mean_return: 0.125,
                episodes: 2
            },
            CurvePoint {
                env_steps: 6.0,
                success_rate: 1.0,
                mean_return: 0.5,
                episodes: 2
            },
        ]
    );
    // Finer bins: one episode each, empty bins left out.
    let c = training_curve(dir.path(), 8).unwrap();
    let xs: Vec<f64> = c.iter().map(|p| p.env_steps).collect();
    assert_eq!(xs, vec![1.5, 3.5, 5.5, 7.5]);
    assert_eq!(c[1].success_rate, 0.0);
    assert!(training_curve(dir.path(), 0).is_err());
}

#[test]
fn training_curve_errors_name_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let e = format!("{:#}", training_curve(dir.path(), 10).unwrap_err());
    assert!(e.contains("config.json"), "{e}");
    write(&dir.path().join("config.json"), &config_json(2, 8));
    let e = format!("{:#}", training_curve(dir.path(), 10).unwrap_err());
    assert!(e.contains("episodes.csv") && e.contains("rerun"), "{e}");
    write(&dir.path().join("episodes.csv"), "a,b\n1,2\n");
    let e = format!("{:#}", training_curve(dir.path(), 10).unwrap_err());
    assert!(
        e.contains("episodes.csv") && e.contains("mean_return"),
        "{e}"
    );
    write(
        &dir.path().join("episodes.csv"),
        "step,phase,copy,success,steps,mean_return\n0,train,0,x,1,0.5\n",
    );
    let e = format!("{:#}", training_curve(dir.path(), 10).unwrap_err());
    assert!(e.contains("episodes.csv row 2"), "{e}");
    write(&dir.path().join("config.json"), "{");
    let e = format!("{:#}", training_curve(dir.path(), 10).unwrap_err());
    assert!(e.contains("parsing") && e.contains("config.json"), "{e}");
}

#[test]
fn mean_band_interpolates_onto_a_common_grid() {
    let b = mean_band(
        &[vec![(0.0, 0.0), (10.0, 1.0)], vec![(10.0, 1.0), (0.0, 1.0)]],
        3,
    );
    let xs: Vec<f64> = b.iter().map(|p| p.x).collect();
    let means: Vec<f64> = b.iter().map(|p| p.mean).collect();
    assert_eq!(xs, vec![0.0, 5.0, 10.0]);
    assert_eq!(means, vec![0.5, 0.75, 1.0]);
    assert!((b[0].std - 0.5f64.sqrt()).abs() < 1e-12);
    assert_eq!(b[2].std, 0.0);
    // A curve covers only its own range; no extrapolation.
    let b = mean_band(
        &[vec![(5.0, 1.0), (10.0, 1.0)], vec![(0.0, 0.0), (10.0, 0.0)]],
        3,
    );
    assert_eq!(b.iter().map(|p| p.n).collect::<Vec<_>>(), vec![1, 2, 2]);
    assert_eq!(b[0].mean, 0.0);
    assert_eq!(b[1].mean, 0.5);
    assert!(mean_band(&[], 10).is_empty());
    assert!(mean_band(&[vec![(1.0, f64::NAN)]], 10).is_empty());
}

const METRICS_HEADER: &str =
    "global_step,update,comm/index_churn,comm/message_entropy,comm/bytes_msg,comm/bytes_latent\n";

#[test]
fn agent_metrics_turn_cumulative_bytes_into_rates() {
    let dir = tempfile::tempdir().unwrap();
    write(
        &dir.path().join("agent-1/metrics.csv"),
        &format!(
            "{METRICS_HEADER}512,1,,0,726,0\n1024,2,0.5,2.5,1430,0\n1024,3,0.25,2,1500,0\n\
                 2048,4,0.125,3,100,0\n"
        ),
    );
    write(
        &dir.path().join("agent-0/metrics.csv"),
        "global_step,update\n512,1\n",
    );
    std::fs::create_dir_all(dir.path().join("agent-2")).unwrap();
    let m = agent_metrics(dir.path()).unwrap();
    assert_eq!(m.len(), 2);
    assert_eq!(m[0].agent, 0);
    assert!(m[0].message_entropy.is_empty() && m[0].bytes_msg_per_step.is_empty());
    let a = &m[1];
    assert_eq!(a.agent, 1);
    assert_eq!(
        a.index_churn,
        vec![(1024.0, 0.5), (1024.0, 0.25), (2048.0, 0.125)]
    );
    assert_eq!(
        a.message_entropy,
        vec![(512.0, 0.0), (1024.0, 2.5), (1024.0, 2.0), (2048.0, 3.0)]
    );
    // The interval whose global_step did not grow is skipped; the counter that went
    // down (a resumed process) counts from 0.
    assert_eq!(
        a.bytes_msg_per_step,
        vec![
            (512.0, 726.0 / 512.0),
            (1024.0, 704.0 / 512.0),
            (2048.0, 100.0 / 1024.0)
        ]
    );
    assert_eq!(
        a.bytes_latent_per_step,
        vec![(512.0, 0.0), (1024.0, 0.0), (2048.0, 0.0)]
    );
    write(&dir.path().join("agent-3/metrics.csv"), "update\n1\n");
    let e = format!("{:#}", agent_metrics(dir.path()).unwrap_err());
    assert!(e.contains("agent-3") && e.contains("global_step"), "{e}");
}

fn synthetic_curve(seed: u64, speed: f64) -> Vec<CurvePoint> {
    (0..50)
        .map(|i| {
            let x = (i as f64 + 0.5) * 1000.0;
            let s = 1.0 - (-x / speed).exp() - 0.03 * ((seed as f64 + i as f64) * 1.7).sin().abs();
            CurvePoint {
                env_steps: x,
                success_rate: s.clamp(0.0, 1.0),
                mean_return: s - 0.2,
                episodes: 10,
            }
        })
        .collect()
}

#[test]
fn plot_curves_writes_one_svg_with_the_lines_and_the_legend_and_no_png() {
    let dir = tempfile::tempdir().unwrap();
    let series: Vec<(String, Vec<Vec<CurvePoint>>)> =
        [("none", 30000.0), ("cluster", 8000.0), ("latent", 6000.0)]
            .iter()
            .map(|&(m, speed)| {
                (
                    m.to_owned(),
                    (0..3)
                        .map(|s| synthetic_curve(s, speed * (1.0 + 0.1 * s as f64)))
                        .collect(),
                )
            })
            .collect();
    let svg = dir.path().join("sub/curves-closedrooms.svg");
    plot_curves("ClosedRooms: training", &series, &svg).unwrap();
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(
        text.starts_with("<svg") && text.contains("width=\"1600\""),
        "{}",
        &text[..200]
    );
    // The lines are drawn: ClusterComm's red (214, 39, 40) appears.
    assert!(
        text.to_ascii_uppercase().matches("#D62728").count() > 2,
        "no ClusterComm line"
    );
    for s in [
        "NoComm (3 seeds)",
        "ClusterComm (3 seeds)",
        "LatentComm (3 seeds)",
        "env steps",
        "success rate",
        "ClosedRooms: training",
    ] {
        assert!(text.contains(s), "svg lacks {s}");
    }
    // One file, no bitmap copy and no temp file left behind.
    let names: Vec<String> = std::fs::read_dir(dir.path().join("sub"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["curves-closedrooms.svg"]);
    // Nothing to draw is an error, not an empty figure.
    let empty = vec![("none".to_owned(), vec![Vec::new()])];
    assert!(plot_curves("x", &empty, &svg).is_err());
}

/// A `summary.json` as the launcher writes it (fields the report does not read
/// included, as in a real file).
fn summary_json(comm: &str, seed: u64, eval: Option<EpisodeSummary>) -> String {
    let eval = serde_json::to_string(&eval).unwrap();
    format!(
        r#"{{
  "env": "closedrooms",
  "agents": 2,
  "comm": "{comm}",
  "seed": {seed},
  "env_steps": 4000,
  "wall_seconds": {wall},
  "env_steps_per_sec": 2000.0,
  "eval": {eval},
  "train_last": {{"episodes": 1, "mean_reward": 0.0, "success_rate": 0.0, "mean_steps": 1.0}},
  "missed_actions": [0, 0],
  "malformed": 0,
  "lockstep_us_p50": 596.0,
  "lockstep_us_p99": 1700.0
}}
"#,
        wall = 2.0 + seed as f64
    )
}

/// A run folder of `launcher up` with its env server and agent files.
fn fake_run(dir: &Path, comm: &str, seed: u64, with_files: bool) {
    write(&dir.join("config.json"), &config_json(4, 4000));
    write(
        &dir.join("summary.json"),
        &summary_json(comm, seed, Some(ev(100, 0.5 + 0.1 * seed as f64, 0.9, 3.0))),
    );
    if !with_files {
        return;
    }
    let mut eps = String::from("step,phase,copy,success,steps,mean_return,return_0,return_1\n");
    for step in (0..1000u64).step_by(5) {
        let p = if comm == "none" {
            0.5
        } else {
            step as f64 / 1000.0
        };
        let success = u8::from(((step * 7 + seed) % 100) as f64 / 100.0 < p);
        eps.push_str(&format!(
            "{step},train,{},{success},3,{}.0,0,0\n",
            step % 4,
            success
        ));
    }
    eps.push_str("1001,eval,0,1,3,1.0,1,1\n");
    write(&dir.join("episodes.csv"), &eps);
    for k in 0..2 {
        let mut m = String::from(METRICS_HEADER);
        for u in 1..=10u64 {
            let (churn, entropy, msg, latent) = match comm {
                "cluster" => (
                    format!("{}", 0.5 / u as f64),
                    format!("{}", 3.0 - 1.0 / u as f64),
                    22 * 100 * u,
                    0,
                ),
                _ => (String::new(), String::new(), 0, 0),
            };
            m.push_str(&format!(
                "{},{u},{churn},{entropy},{msg},{latent}\n",
                400 * u
            ));
        }
        write(&dir.join(format!("agent-{k}/metrics.csv")), &m);
    }
}

#[test]
fn write_all_writes_every_file_of_a_synthetic_experiment() {
    let out = tempfile::tempdir().unwrap();
    let runs_dir = out.path().join("runs");
    for comm in ["cluster", "none"] {
        for seed in 0..2 {
            fake_run(
                &runs_dir.join(format!("closedrooms/{comm}/seed-{seed}")),
                comm,
                seed,
                true,
            );
        }
    }
    // A Bottleneck cell without episodes.csv or agent folders, and an unfinished one.
    fake_run(
        &runs_dir.join("bottleneck-3/latent/seed-0"),
        "latent",
        0,
        false,
    );
    std::fs::create_dir_all(runs_dir.join("bottleneck-3/latent/seed-1")).unwrap();

    let runs = scan_runs(out.path()).unwrap();
    let cells: Vec<(String, String, u64)> = runs
        .iter()
        .map(|r| (r.env.clone(), r.comm.clone(), r.seed))
        .collect();
    assert_eq!(
        cells,
        vec![
            ("bottleneck:3".into(), "latent".into(), 0),
            ("closedrooms".into(), "none".into(), 0),
            ("closedrooms".into(), "none".into(), 1),
            ("closedrooms".into(), "cluster".into(), 0),
            ("closedrooms".into(), "cluster".into(), 1),
        ]
    );
    assert_eq!(runs[0].run_dir, runs_dir.join("bottleneck-3/latent/seed-0"));
    assert_eq!(runs[0].eval.episodes, 100);

    let written = write_all(out.path(), &runs, false).unwrap();
    let names: Vec<String> = written
        .iter()
        .map(|p| p.strip_prefix(out.path()).unwrap().display().to_string())
        .collect();
    assert_eq!(
        names,
        [
            "results.md",
            "results.csv",
            "results.json",
            "improvement.svg",
            "curves-closedrooms.svg",
            "metrics-closedrooms.svg"
        ]
    );
    for p in &written {
        assert!(std::fs::metadata(p).unwrap().len() > 100, "{}", p.display());
    }
    let md = std::fs::read_to_string(out.path().join("results.md")).unwrap();
    assert!(md.contains("## Bottleneck, 3 agents\n"), "{md}");
    assert!(
        md.contains("| LatentComm | 0.50 | 0.90 | 3.00 | 0.90 [0.90, 0.90] | 1 | 4000 | 2.0 |"),
        "{md}"
    );
    assert!(
            md.contains(
                "| ClusterComm | 0.55 ± 0.07 | 0.90 ± 0.00 | 3.00 ± 0.00 | 0.90 [0.90, 0.90] | 2 | 4000 | 2.5 |"
            ),
            "{md}"
        );
    // The metrics figure has ClusterComm only: NoComm sends nothing.
    let svg = std::fs::read_to_string(out.path().join("metrics-closedrooms.svg")).unwrap();
    assert!(svg.contains("ClusterComm") && !svg.contains("NoComm"));
    assert!(svg.contains("message entropy") && !svg.contains("latent topic"));
    if std::env::var_os("CC_REPORT_KEEP").is_some() {
        let keep = std::path::PathBuf::from(std::env::var_os("CC_REPORT_KEEP").unwrap());
        std::fs::create_dir_all(&keep).unwrap();
        for p in &written {
            std::fs::copy(p, keep.join(p.file_name().unwrap())).unwrap();
        }
    }
}

/// Gives a run folder's `summary.json` the build `commit` (`dirty`).
fn set_build(dir: &Path, commit: &str, dirty: bool) {
    let path = dir.join("summary.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    v["build"] = serde_json::json!({"commit": commit, "dirty": dirty});
    write(&path, &v.to_string());
}

#[test]
fn a_cell_of_mixed_commits_is_refused_unless_allowed() {
    let out = tempfile::tempdir().unwrap();
    let runs_dir = out.path().join("runs/closedrooms");
    let (a, b) = ("a".repeat(40), "b".repeat(40));
    for seed in 0..3 {
        let dir = runs_dir.join(format!("cluster/seed-{seed}"));
        fake_run(&dir, "cluster", seed, false);
        set_build(&dir, if seed == 1 { &b } else { &a }, seed == 1);
    }
    // NoComm: seed 0 from b, seed 1 recorded before builds were (commit unknown).
    fake_run(&runs_dir.join("none/seed-0"), "none", 0, false);
    set_build(&runs_dir.join("none/seed-0"), &b, false);
    fake_run(&runs_dir.join("none/seed-1"), "none", 1, false);
    let runs = scan_runs(out.path()).unwrap();
    assert_eq!(runs[1].build, BuildInfo::default());
    assert_eq!(
        mixed_cells(runs.iter().map(|r| (
            r.env.as_str(),
            r.comm.as_str(),
            r.seed,
            r.build.commit.as_str()
        ))),
        vec![
            MixedCell {
                env: "closedrooms".into(),
                comm: "none".into(),
                commits: vec![(b.clone(), vec![0]), ("unknown".into(), vec![1])],
            },
            MixedCell {
                env: "closedrooms".into(),
                comm: "cluster".into(),
                commits: vec![(a.clone(), vec![0, 2]), (b.clone(), vec![1])],
            },
        ]
    );

    // A run whose own processes differ in build is refused even alone in its cell.
    assert_eq!(
        mixed_cells([("closedrooms", "latent", 0, crate::summary::MIXED)]),
        vec![MixedCell {
            env: "closedrooms".into(),
            comm: "latent".into(),
            commits: vec![(crate::summary::MIXED.into(), vec![0])],
        }]
    );
    assert!(mixed_cells([("closedrooms", "latent", 0, a.as_str())]).is_empty());

    let e = format!("{:#}", write_all(out.path(), &runs, false).unwrap_err());
    for needle in [
        "closedrooms / ClusterComm: aaaaaaaaaaaa (seeds 0, 2), bbbbbbbbbbbb (seed 1)",
        "closedrooms / NoComm: bbbbbbbbbbbb (seed 0), unknown (seed 1)",
        "--allow-mixed",
        "rerun",
    ] {
        assert!(e.contains(needle), "{needle:?} not in {e}");
    }
    assert!(!out.path().join("results.md").exists(), "written anyway");

    write_all(out.path(), &runs, true).unwrap();
    let md = std::fs::read_to_string(out.path().join("results.md")).unwrap();
    assert!(
        md.contains("| mixed: aaaaaaaaaaaa (seeds 0, 2); bbbbbbbbbbbb, dirty (seed 1) |\n"),
        "{md}"
    );
    assert!(
        md.contains("| mixed: bbbbbbbbbbbb (seed 0); unknown (seed 1) |\n"),
        "{md}"
    );
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.path().join("results.json")).unwrap())
            .unwrap();
    assert_eq!(json["commits"], serde_json::json!([b, "unknown", a]));
    assert_eq!(
        json["tables"]["closedrooms"]["cluster"]["commits"],
        serde_json::json!([a, b])
    );
    assert_eq!(
        json["runs"][3]["build"],
        serde_json::json!({"commit": b, "dirty": true})
    );
    let csv = std::fs::read_to_string(out.path().join("results.csv")).unwrap();
    assert!(csv.contains(&format!(",{b},true,0,0,0,false\n")), "{csv}");
    assert!(csv.contains(",unknown,,0,0,0,false\n"), "{csv}");
}

#[test]
fn cells_of_one_commit_each_are_aggregated_and_named() {
    let out = tempfile::tempdir().unwrap();
    let runs_dir = out.path().join("runs/closedrooms");
    let (a, b) = ("a".repeat(40), "b".repeat(40));
    for seed in 0..2 {
        let dir = runs_dir.join(format!("cluster/seed-{seed}"));
        fake_run(&dir, "cluster", seed, false);
        // The same commit, once built with uncommitted changes: not mixed.
        set_build(&dir, &a, seed == 1);
        let dir = runs_dir.join(format!("none/seed-{seed}"));
        fake_run(&dir, "none", seed, false);
        set_build(&dir, &b, false);
    }
    let runs = scan_runs(out.path()).unwrap();
    write_all(out.path(), &runs, false).unwrap();
    let md = std::fs::read_to_string(out.path().join("results.md")).unwrap();
    assert!(
            md.contains("| NoComm | 0.55 ± 0.07 | 0.90 ± 0.00 | 3.00 ± 0.00 | 0.90 [0.90, 0.90] | 2 | 4000 | 2.5 | bbbbbbbbbbbb |\n"),
            "{md}"
        );
    assert!(
        md.contains("| aaaaaaaaaaaa (seed 0); aaaaaaaaaaaa, dirty (seed 1) |\n"),
        "{md}"
    );
    assert!(!md.contains("mixed"), "{md}");
}

/// Merges `fields` into a run folder's `summary.json`.
fn patch_summary(dir: &Path, fields: serde_json::Value) {
    let path = dir.join("summary.json");
    let mut v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    for (k, x) in fields.as_object().unwrap() {
        v[k] = x.clone();
    }
    write(&path, &v.to_string());
}

#[test]
fn runs_that_lost_steps_or_messages_without_faults_are_flagged() {
    let out = tempfile::tempdir().unwrap();
    let runs_dir = out.path().join("runs/closedrooms");
    let dir = |c: &str, s: u64| runs_dir.join(format!("{c}/seed-{s}"));
    for (c, s) in [("cluster", 0), ("cluster", 1), ("none", 0), ("none", 1)] {
        fake_run(&dir(c, s), c, s, false);
    }
    let agent = |silences: u64| serde_json::json!({"agent": 0, "silences_received": silences});
    // No fault plan, yet missed actions and silences.
    patch_summary(
        &dir("cluster", 0),
        serde_json::json!({"missed_actions": [0, 3], "absent_steps": [0, 0],
                "bandwidth": {"phase": "train", "copies": 4, "agents": [agent(0), agent(5)]}}),
    );
    // Faults were injected (a summary written before absent_steps was top-level):
    // losses are expected.
    patch_summary(
        &dir("cluster", 1),
        serde_json::json!({"missed_actions": [0, 1], "faults": {
                "plan": [{"kind": "kill", "agent": 1, "at": 100}],
                "absent_steps": [0, 7], "silences_received": [2, 0]}}),
    );
    // No fault plan, an agent absent for 4 lock-steps.
    patch_summary(&dir("none", 1), serde_json::json!({"absent_steps": [4, 0]}));
    let runs = scan_runs(out.path()).unwrap();
    let flagged: Vec<(&str, u64)> = runs
        .iter()
        .filter(|r| r.unexpected_losses())
        .map(|r| (r.comm.as_str(), r.seed))
        .collect();
    assert_eq!(flagged, [("none", 1), ("cluster", 0)]);

    let md = results_markdown(&runs);
    assert!(
        md.ends_with(
            "\n**Losses without injected faults** (actions, agents or messages lost with \
                 no fault plan; look at the run's logs): NoComm seed 1 (0 missed actions, 4 \
                 absent steps, 0 silences received); ClusterComm seed 0 (3 missed actions, 0 \
                 absent steps, 5 silences received).\n"
        ),
        "{md}"
    );
    let csv = results_csv(&runs);
    let row = |c: &str, s: u64| {
        csv.lines()
            .find(|l| l.contains(&format!("/{c}/seed-{s},")))
            .unwrap()
            .rsplit(',')
            .take(4)
            .collect::<Vec<_>>()
    };
    assert_eq!(row("cluster", 0), ["false", "5", "0", "3"]);
    assert_eq!(row("cluster", 1), ["true", "2", "7", "1"]);
    assert_eq!(row("none", 0), ["false", "0", "0", "0"]);
    assert_eq!(row("none", 1), ["false", "0", "4", "0"]);
    // Without losses, no note.
    assert!(!results_markdown(&runs[..1]).contains("Losses"));
}

#[test]
fn scan_names_a_corrupt_summary() {
    let out = tempfile::tempdir().unwrap();
    write(
        &out.path().join("runs/lbf/none/seed-0/summary.json"),
        "{ not json",
    );
    let e = format!("{:#}", scan_runs(out.path()).unwrap_err());
    assert!(
        e.contains("seed-0/summary.json") && e.contains("rerun"),
        "{e}"
    );
    let e = format!("{:#}", scan_runs(&out.path().join("nowhere")).unwrap_err());
    assert!(e.contains("nowhere/runs"), "{e}");
}
