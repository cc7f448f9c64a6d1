//! `cargo bench -p agent --bench actnet`: time of the acting forward pass
//! ([`agent::fastnet::ActNet::forward`]) of a Bottleneck agent's network (3 frames of a
//! 5 × 5 × 11 view, discrete messages from one peer with K = 8, hidden 32, 5 actions) at
//! B = 16 and 64 rows, in the SSE2 build and, where the CPU has them, the AVX2 + FMA build.
//! Inputs are one-hot like the real ones. Prints the median of 15 batches of 2000 passes.
//!
//! Under `cargo test` (no `--bench` argument) it only checks, in a few passes, that both
//! builds give finite probabilities that sum to one and agree up to the rounding of the
//! fused multiply-adds.

use std::time::Instant;

use agent::fastnet::ActNet;
use agent::net::{with_torch_rng, NetShape, Policy};
use rand::{Rng, SeedableRng};
use tch::{nn, Device};

fn main() {
    let timing = std::env::args().any(|a| a == "--bench");
    let shape = NetShape {
        obs_in: 3 * 275,
        msg_in: 9,
        hidden: 32,
        actions: 5,
        spherical: false,
        set: None,
    };
    let vs = nn::VarStore::new(Device::Cpu);
    let _policy = with_torch_rng(0, || Policy::new(&vs.root(), shape));
    let mut net = match ActNet::from_vars(&vs.variables(), shape) {
        Ok(n) => n,
        Err(e) => panic!("acting copy: {e}"),
    };
    let mut rng = rand_pcg::Pcg64::seed_from_u64(1);
    println!("acting forward pass, Bottleneck network (obs 825, msg 9, hidden 32, 5 actions)");
    for b in [16usize, 64] {
        // One cell type set per cell and frame (25 of 275 per frame), one index per peer.
        let mut obs = vec![0.0f32; b * shape.obs_in as usize];
        for row in obs.chunks_mut(275) {
            for cell in 0..25 {
                row[cell * 11 + rng.random_range(0..11)] = 1.0;
            }
        }
        let mut msg = vec![0.0f32; b * 9];
        for row in msg.chunks_mut(9) {
            row[rng.random_range(0..9)] = 1.0;
        }
        let (mut z, mut p, mut v) = (vec![0.0; b * 32], vec![0.0; b * 5], vec![0.0; b]);
        if !timing {
            let mut outs = Vec::new();
            for wide in [false, true] {
                net.set_wide(wide);
                net.forward(&obs, &msg, b, &mut z, &mut p, &mut v);
                for row in p.chunks(5) {
                    let sum: f32 = row.iter().sum();
                    assert!(
                        row.iter().all(|x| x.is_finite()) && (sum - 1.0).abs() < 1e-5,
                        "B = {b}: probabilities {row:?}"
                    );
                }
                outs.push((z.clone(), p.clone(), v.clone()));
            }
            let near = |x: &[f32], y: &[f32]| {
                x.len() == y.len()
                    && x.iter()
                        .zip(y)
                        .all(|(a, b)| (a - b).abs() <= 1e-5 * (1.0 + b.abs()))
            };
            let (n, w) = (&outs[0], &outs[1]);
            assert!(
                near(&n.0, &w.0) && near(&n.1, &w.1) && near(&n.2, &w.2),
                "B = {b}: the two builds differ by more than rounding"
            );
            println!("  B = {b:>2}: ok (run `cargo bench -p agent --bench actnet` for timings)");
            continue;
        }
        for wide in [false, true] {
            net.set_wide(wide);
            if wide && !net.wide() {
                println!("  B = {b:>2}: no AVX2 and FMA on this CPU");
                continue;
            }
            let mut batches = Vec::new();
            for _ in 0..15 {
                let t = Instant::now();
                for _ in 0..2000 {
                    net.forward(&obs, &msg, b, &mut z, &mut p, &mut v);
                }
                batches.push(t.elapsed().as_secs_f64() / 2000.0 * 1e6);
            }
            batches.sort_by(f64::total_cmp);
            let med = batches[batches.len() / 2];
            println!(
                "  B = {b:>2}, {}: {med:.2} µs per pass, {:.3} µs per row",
                if wide { "AVX2+FMA" } else { "SSE2" },
                med / b as f64
            );
        }
    }
}
