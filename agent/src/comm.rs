//! What an agent feeds its message encoder: the other agents' previous messages, one-hot
//! over K indices plus silence for the discrete modes, vectors plus a silence flag for the
//! continuous baselines. A copy whose episode just started hears silence.

use protocol::SILENCE;

use crate::config::CommMode;

/// Length of the message-encoder input for `mode` (0: no message encoder).
pub fn msg_in_dim(mode: CommMode, agents: usize, k: usize, hidden: usize) -> usize {
    let others = agents.saturating_sub(1);
    match mode {
        CommMode::None | CommMode::Random => 0,
        CommMode::Cluster | CommMode::ClusterSpherical => others * (k + 1),
        CommMode::Latent | CommMode::Centroid => others * (hidden + 1),
    }
}

/// Writes the one-hot message input of `copies` copies into `out` (copies × others·(K+1)).
///
/// `received[j]` holds the indices sent by the j-th other agent (in agent-id order,
/// skipping oneself), or `None` if nothing arrived in time (silence). `fresh[b]` marks
/// copies whose episode just started: they hear silence whatever was sent.
pub fn discrete_input(
    out: &mut [f32],
    received: &[Option<&[u8]>],
    fresh: &[bool],
    copies: usize,
    k: usize,
) {
    let width = k + 1;
    let row = received.len() * width;
    debug_assert_eq!(out.len(), copies * row);
    out.iter_mut().for_each(|x| *x = 0.0);
    for b in 0..copies {
        for (j, msg) in received.iter().enumerate() {
            let idx = match msg {
                Some(m) if !fresh[b] => m.get(b).copied().unwrap_or(SILENCE),
                _ => SILENCE,
            };
            let slot = if (idx as usize) < k { idx as usize } else { k };
            out[b * row + j * width + slot] = 1.0;
        }
    }
}

/// Writes the vector message input into `out` (copies × others·(dim+1)); the last entry of
/// each agent's slot is 1 for silence.
pub fn latent_input(
    out: &mut [f32],
    received: &[Option<&[f32]>],
    fresh: &[bool],
    copies: usize,
    dim: usize,
) {
    let width = dim + 1;
    let row = received.len() * width;
    debug_assert_eq!(out.len(), copies * row);
    out.iter_mut().for_each(|x| *x = 0.0);
    for b in 0..copies {
        for (j, msg) in received.iter().enumerate() {
            let base = b * row + j * width;
            match msg {
                Some(v) if !fresh[b] && v.len() >= (b + 1) * dim => {
                    out[base..base + dim].copy_from_slice(&v[b * dim..(b + 1) * dim]);
                }
                _ => out[base + dim] = 1.0,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dims() {
        assert_eq!(msg_in_dim(CommMode::Cluster, 4, 8, 32), 27);
        assert_eq!(msg_in_dim(CommMode::Latent, 2, 8, 32), 33);
        assert_eq!(msg_in_dim(CommMode::None, 4, 8, 32), 0);
    }

    #[test]
    fn one_hot_with_silence() {
        // Two other agents, K = 2, two copies; agent 1 silent, copy 1 fresh.
        let mut out = vec![9.0; 2 * 2 * 3];
        let a: &[u8] = &[1, 0];
        discrete_input(&mut out, &[Some(a), None], &[false, true], 2, 2);
        assert_eq!(
            out,
            vec![
                0.0, 1.0, 0.0, 0.0, 0.0, 1.0, // copy 0: index 1 | silence
                0.0, 0.0, 1.0, 0.0, 0.0, 1.0, // copy 1: fresh → silence | silence
            ]
        );
    }

    #[test]
    fn out_of_range_index_reads_as_silence() {
        let mut out = vec![0.0; 3];
        let a: &[u8] = &[7];
        discrete_input(&mut out, &[Some(a)], &[false], 1, 2);
        assert_eq!(out, vec![0.0, 0.0, 1.0]);
    }

    #[test]
    fn vectors_with_silence_flag() {
        let mut out = vec![9.0; 2 * 3];
        let v: &[f32] = &[0.5, -0.5, 1.0, 2.0];
        latent_input(&mut out, &[Some(v)], &[false, true], 2, 2);
        assert_eq!(out, vec![0.5, -0.5, 0.0, 0.0, 0.0, 1.0]);
    }
}
