//! `cargo bench -p agent --bench update`: wall time of one PPO update
//! (`time/update_ms`: the epochs and the codebook refit) of a Bottleneck agent with the
//! run's defaults (2 agents, Cluster mode with K = 8, 3 frames of a 5 × 5 × 11 view,
//! hidden 32, 5 actions, 64 steps per copy, 4 epochs of 4 minibatches) at B = 16 and 64
//! copies, libtorch on one thread as in the agents. The rollouts are made up: every view
//! cell shows one of its 11 channels or, one time in five, is hidden (all zero), and the
//! message input holds one index per copy. Prints the median and the fastest of the timed
//! updates, by the wall clock (`time/update_ms`) and by this thread's CPU time (less
//! sensitive to other processes on a busy machine), and the last update's losses (which
//! must not depend on how the update is computed).
//!
//! Under `cargo test` (no `--bench` argument) it only runs two updates per size and checks
//! that their statistics are finite.

use agent::config::{AgentConfig, CommMode};
use agent::learner::{Learner, LearnerSpec, Observed, UpdateStats};
use rand::{Rng, SeedableRng};

/// One frame's observation length: a 5 × 5 view of 11 channels.
const OBS_DIM: usize = 5 * 5 * 11;

/// CPU time of the calling thread, in milliseconds.
fn thread_cpu_ms() -> f64 {
    let mut t = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `t` is a valid timespec for the call to write into.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut t) };
    assert_eq!(rc, 0, "clock_gettime(CLOCK_THREAD_CPUTIME_ID)");
    t.tv_sec as f64 * 1e3 + t.tv_nsec as f64 * 1e-6
}

/// Steps `l` until it has run `updates` more updates; returns their statistics and the
/// thread CPU time of each step that updated (the update and that step's acting).
fn run_updates(
    l: &mut Learner,
    rng: &mut impl Rng,
    copies: usize,
    updates: usize,
) -> Vec<(UpdateStats, f64)> {
    let msg_in = l.msg_in();
    let mut frame = vec![0u8; copies * OBS_DIM];
    let mut msg = vec![0.0f32; copies * msg_in];
    let mut rewards = vec![0.0f32; copies];
    let mut dones = vec![false; copies];
    let no_cut = vec![false; copies];
    let mut out = Vec::new();
    while out.len() < updates {
        frame.fill(0);
        for cell in frame.chunks_mut(11) {
            if rng.random_range(0..5) != 0 {
                cell[rng.random_range(0..11)] = 1;
            }
        }
        msg.fill(0.0);
        for row in msg.chunks_mut(msg_in.max(1)) {
            let i = rng.random_range(0..row.len());
            row[i] = 1.0;
        }
        for (d, r) in dones.iter_mut().zip(rewards.iter_mut()) {
            *d = rng.random_range(0..100) == 0;
            *r = rng.random_range(-1.0..1.0);
        }
        let cpu = thread_cpu_ms();
        let o = Observed {
            frame: protocol::Frames::Cells(&frame),
            rewards: &rewards,
            dones: &dones,
            truncated: &no_cut,
            final_obs: protocol::Frames::Cells(&[]),
            missed: false,
            cut: false,
        };
        match l.step(&o, &msg, &msg, true) {
            Ok(Some(stats)) => out.push((stats, thread_cpu_ms() - cpu)),
            Ok(None) => {}
            Err(e) => panic!("step: {e}"),
        }
    }
    out
}

fn main() {
    let timing = std::env::args().any(|a| a == "--bench");
    println!(
        "PPO update, Bottleneck agent (obs {}, Cluster K = 8, hidden 32, 5 actions), one thread",
        3 * OBS_DIM
    );
    for copies in [16usize, 64] {
        let cfg = AgentConfig {
            comm: CommMode::Cluster,
            ..AgentConfig::default()
        };
        let cfg = match cfg.resolve("bottleneck", 2) {
            Ok(c) => c,
            Err(e) => panic!("config: {e}"),
        };
        let num_steps = cfg.num_steps;
        let spec = LearnerSpec {
            agent: 0,
            agents: 2,
            copies,
            obs_dim: OBS_DIM,
            actions: 5,
            noop: 0,
            total_steps: 100_000_000,
            seed: 7,
            may_lack_body: false,
        };
        let mut l = match Learner::new(cfg, spec) {
            Ok(l) => l,
            Err(e) => panic!("learner: {e}"),
        };
        let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
        let (warm, timed) = if timing {
            (2, if copies >= 64 { 12 } else { 30 })
        } else {
            (0, 2)
        };
        run_updates(&mut l, &mut rng, copies, warm);
        let stats = run_updates(&mut l, &mut rng, copies, timed);
        for (s, _) in &stats {
            assert!(
                s.value_loss.is_finite() && s.policy_loss.is_finite() && s.approx_kl.is_finite(),
                "B = {copies}: update {} has non-finite losses: {s:?}",
                s.update
            );
        }
        let last = &stats[stats.len() - 1].0;
        if !timing {
            println!(
                "  B = {copies:>2}: ok (run `cargo bench -p agent --bench update` for timings)"
            );
            continue;
        }
        let sorted = |f: &dyn Fn(&(UpdateStats, f64)) -> f64| {
            let mut v: Vec<f64> = stats.iter().map(f).collect();
            v.sort_by(f64::total_cmp);
            v
        };
        let (wall, cpu) = (sorted(&|s| s.0.update_ms), sorted(&|s| s.1));
        println!(
            "  B = {copies:>2} ({} rows per update, {} updates): wall median {:.2} ms, fastest \
             {:.2} ms; CPU median {:.2} ms, fastest {:.2} ms; last update: value_loss {:.6}, \
             policy_loss {:.6}, approx_kl {:.6}",
            num_steps * copies,
            wall.len(),
            wall[wall.len() / 2],
            wall[0],
            cpu[cpu.len() / 2],
            cpu[0],
            last.value_loss,
            last.policy_loss,
            last.approx_kl
        );
    }
}
