//! What an agent feeds its message encoder: the other agents' previous messages, one-hot
//! over K indices plus silence for the discrete modes (M one-hots per sender with
//! `--msg-indices M`), vectors plus a silence flag for the
//! continuous baselines. A copy whose episode just started hears silence.

use protocol::SILENCE;

use crate::config::CommMode;
use crate::net::SetShape;

/// One sender's layout in the message input, for the set encoder: M one-hots over K plus
/// silence in the discrete modes, a vector plus its silence flag otherwise (`None`
/// without a channel).
pub fn set_shape(mode: CommMode, k: usize, m: usize, hidden: usize) -> Option<SetShape> {
    let group = match mode {
        CommMode::None | CommMode::Random => return None,
        CommMode::Cluster | CommMode::ClusterSpherical => k + 1,
        CommMode::Latent | CommMode::Centroid => {
            return Some(SetShape {
                slot: hidden as i64 + 1,
                group: hidden as i64 + 1,
            })
        }
    };
    Some(SetShape {
        slot: (m * group) as i64,
        group: group as i64,
    })
}

/// Length of the message-encoder input for `mode` (0: no message encoder), with `m`
/// indices per message in the discrete modes.
pub fn msg_in_dim(mode: CommMode, agents: usize, k: usize, m: usize, hidden: usize) -> usize {
    let others = agents.saturating_sub(1);
    match mode {
        CommMode::None | CommMode::Random => 0,
        CommMode::Cluster | CommMode::ClusterSpherical => others * m * (k + 1),
        CommMode::Latent | CommMode::Centroid => others * (hidden + 1),
    }
}

/// Writes the one-hot message input of `copies` copies into `out`
/// (copies × others·M·(K+1)): sender by sender, each of its M indices one-hot over K plus
/// silence.
///
/// `received[j]` holds the indices sent by the j-th other agent (in agent-id order,
/// skipping oneself; M per copy, copy-major), or `None` if nothing arrived in time
/// (silence). `fresh[b]` marks copies whose episode just started: they hear silence
/// whatever was sent.
pub fn discrete_input(
    out: &mut [f32],
    received: &[Option<&[u8]>],
    fresh: &[bool],
    copies: usize,
    k: usize,
    m: usize,
) {
    let width = k + 1;
    let row = received.len() * m * width;
    debug_assert_eq!(out.len(), copies * row);
    out.iter_mut().for_each(|x| *x = 0.0);
    for b in 0..copies {
        for (j, msg) in received.iter().enumerate() {
            for p in 0..m {
                let idx = match msg {
                    Some(heard) if !fresh[b] => heard.get(b * m + p).copied().unwrap_or(SILENCE),
                    _ => SILENCE,
                };
                let slot = if (idx as usize) < k { idx as usize } else { k };
                out[b * row + (j * m + p) * width + slot] = 1.0;
            }
        }
    }
}

/// What arrived from one other agent on a vector channel.
#[derive(Clone, Copy, Debug)]
pub enum Heard<'a> {
    /// B × dim vectors (LatentComm, and CentroidComm while training).
    Vectors(&'a [f32]),
    /// One index per copy into the sender's frozen centres (K × dim): CentroidComm at
    /// evaluation, after the centres were exchanged once. An index without a centre
    /// ([`SILENCE`] or out of range) reads as silence for that copy.
    Indices {
        /// One index per copy.
        indices: &'a [u8],
        /// The sender's centres, row-major.
        centres: &'a [f32],
    },
}

/// Writes the vector message input into `out` (copies × others·(dim+1)); the last entry of
/// each agent's slot is 1 for silence. Indices are looked up in the sender's centres, so a
/// CentroidComm receiver gets exactly the vector the sender would otherwise have sent.
pub fn latent_input(
    out: &mut [f32],
    received: &[Option<Heard<'_>>],
    fresh: &[bool],
    copies: usize,
    dim: usize,
) {
    let width = dim + 1;
    let row = received.len() * width;
    debug_assert_eq!(out.len(), copies * row);
    out.iter_mut().for_each(|x| *x = 0.0);
    for (b, &new_episode) in fresh.iter().enumerate().take(copies) {
        for (j, msg) in received.iter().enumerate() {
            let base = b * row + j * width;
            let src = match msg {
                _ if new_episode => None,
                Some(Heard::Vectors(v)) => v.get(b * dim..(b + 1) * dim),
                Some(Heard::Indices { indices, centres }) => indices
                    .get(b)
                    .and_then(|&i| centres.get(i as usize * dim..(i as usize + 1) * dim)),
                None => None,
            };
            match src {
                Some(v) => out[base..base + dim].copy_from_slice(v),
                None => out[base + dim] = 1.0,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dims() {
        assert_eq!(msg_in_dim(CommMode::Cluster, 4, 8, 1, 32), 27);
        assert_eq!(msg_in_dim(CommMode::Cluster, 4, 8, 2, 32), 54);
        assert_eq!(msg_in_dim(CommMode::Latent, 2, 8, 1, 32), 33);
        assert_eq!(msg_in_dim(CommMode::None, 4, 8, 1, 32), 0);
    }

    #[test]
    fn one_hot_with_silence() {
        // Two other agents, K = 2, two copies; agent 1 silent, copy 1 fresh.
        let mut out = vec![9.0; 2 * 2 * 3];
        let a: &[u8] = &[1, 0];
        discrete_input(&mut out, &[Some(a), None], &[false, true], 2, 2, 1);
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
        discrete_input(&mut out, &[Some(a)], &[false], 1, 2, 1);
        assert_eq!(out, vec![0.0, 0.0, 1.0]);
    }

    #[test]
    fn two_indices_per_message_each_get_their_one_hot() {
        // One other agent, K = 2, M = 2, two copies: copy 0 sends (1, 0), copy 1 (SILENCE, 1).
        let mut out = vec![9.0; 2 * 2 * 3];
        let a: &[u8] = &[1, 0, SILENCE, 1];
        discrete_input(&mut out, &[Some(a)], &[false, false], 2, 2, 2);
        assert_eq!(
            out,
            vec![
                0.0, 1.0, 0.0, 1.0, 0.0, 0.0, // copy 0: part 0 = 1 | part 1 = 0
                0.0, 0.0, 1.0, 0.0, 1.0, 0.0, // copy 1: silence | part 1 = 1
            ]
        );
    }

    #[test]
    fn vectors_with_silence_flag() {
        let mut out = vec![9.0; 2 * 3];
        let v: &[f32] = &[0.5, -0.5, 1.0, 2.0];
        latent_input(&mut out, &[Some(Heard::Vectors(v))], &[false, true], 2, 2);
        assert_eq!(out, vec![0.5, -0.5, 0.0, 0.0, 0.0, 1.0]);
    }

    #[test]
    fn indices_into_centres_read_exactly_as_the_vectors() {
        // Three centres of dim 2; the sender's vectors are its centres 2, 0 and 1.
        let centres: &[f32] = &[0.1, 0.2, -1.5, 3.25, 7.0, -0.125];
        let vectors: &[f32] = &[7.0, -0.125, 0.1, 0.2, -1.5, 3.25];
        let indices: &[u8] = &[2, 0, 1];
        let fresh = [false, false, true];
        let mut a = vec![9.0; 3 * 3];
        let mut b = vec![9.0; 3 * 3];
        latent_input(&mut a, &[Some(Heard::Vectors(vectors))], &fresh, 3, 2);
        latent_input(
            &mut b,
            &[Some(Heard::Indices { indices, centres })],
            &fresh,
            3,
            2,
        );
        assert_eq!(a, b);
        assert_eq!(&a[..3], &[7.0, -0.125, 0.0]);
        assert_eq!(&a[6..], &[0.0, 0.0, 1.0]);
    }

    #[test]
    fn an_index_without_a_centre_is_silence() {
        let centres: &[f32] = &[1.0, 2.0];
        let mut out = vec![9.0; 2 * 3];
        let indices: &[u8] = &[SILENCE, 5];
        latent_input(
            &mut out,
            &[Some(Heard::Indices { indices, centres })],
            &[false, false],
            2,
            2,
        );
        assert_eq!(out, vec![0.0, 0.0, 1.0, 0.0, 0.0, 1.0]);
    }
}
