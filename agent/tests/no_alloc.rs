//! An acting step allocates nothing: [`Learner::step`] between two updates, in training
//! and in evaluation, for every mode that learns, counted by a global allocator that
//! tallies this thread's allocations.
//!
//! The rollout's buffers reach their size in the first rollout and keep it after each
//! update (they are cleared, not dropped), so from the second rollout on a step only
//! writes into memory it has.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use agent::config::{AgentConfig, CommMode};
use agent::learner::{Learner, LearnerSpec, Observed};

/// The system allocator, counting the allocations of each thread.
struct Counting;

thread_local! {
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

// SAFETY: every call is passed on to the system allocator unchanged; the count is a
// thread-local cell, which allocates nothing.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        ALLOCS.with(|c| c.set(c.get() + 1));
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        ALLOCS.with(|c| c.set(c.get() + 1));
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        ALLOCS.with(|c| c.set(c.get() + 1));
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocs() -> u64 {
    ALLOCS.with(Cell::get)
}

/// A 5 × 5 view of 11 channels, as Bottleneck's.
const OBS_DIM: usize = 5 * 5 * 11;

/// Allocations of each of `steps` acting steps of a learner of `mode` after it has run
/// two updates (training) or, with `train` false, in evaluation after them.
fn allocations_per_step(mode: CommMode, train: bool, steps: usize) -> Vec<u64> {
    let copies = 16;
    let cfg = AgentConfig {
        comm: mode,
        ..AgentConfig::default()
    }
    .resolve("bottleneck", 2)
    .expect("config");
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
    let mut l = Learner::new(cfg, spec).expect("learner");
    let msg_in = l.msg_in();
    let mut frame = vec![0u8; copies * OBS_DIM];
    let msg = vec![0.0f32; copies * msg_in];
    let mut rewards = vec![0.0f32; copies];
    let mut dones = vec![false; copies];
    let no_cut = vec![false; copies];
    let mut x = 12345u64;
    let mut next = move || {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        x
    };
    let mut step = |l: &mut Learner, train: bool, frame: &mut [u8]| {
        frame.fill(0);
        for cell in frame.chunks_mut(11) {
            if next() % 5 != 0 {
                cell[(next() % 11) as usize] = 1;
            }
        }
        for (d, r) in dones.iter_mut().zip(rewards.iter_mut()) {
            *d = next() % 50 == 0;
            *r = (next() % 3) as f32 - 1.0;
        }
        let o = Observed {
            frame: protocol::Frames::Cells(frame),
            rewards: &rewards,
            dones: &dones,
            truncated: &no_cut,
            final_obs: protocol::Frames::Cells(&[]),
            missed: false,
            cut: false,
        };
        let before = allocs();
        let updated = l.step(&o, &msg, &msg, train).expect("step").is_some();
        (allocs() - before, updated)
    };
    // Two rollouts and their updates: every buffer has reached its size.
    let mut updates = 0;
    while updates < 2 {
        updates += usize::from(step(&mut l, true, &mut frame).1);
    }
    if !train {
        l.discard_rollout();
    }
    assert!(
        steps < num_steps,
        "the counted steps stay inside one rollout"
    );
    (0..steps)
        .map(|_| {
            let (n, updated) = step(&mut l, train, &mut frame);
            assert!(!updated, "no update among the counted steps");
            n
        })
        .collect()
}

#[test]
fn an_acting_step_allocates_nothing() {
    for mode in [
        CommMode::None,
        CommMode::Cluster,
        CommMode::ClusterSpherical,
        CommMode::Centroid,
        CommMode::Latent,
    ] {
        for train in [true, false] {
            let per_step = allocations_per_step(mode, train, 20);
            assert!(
                per_step.iter().all(|&n| n == 0),
                "{mode:?} ({}): allocations per step {per_step:?}",
                if train { "training" } else { "evaluation" }
            );
        }
    }
}
