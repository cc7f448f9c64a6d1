//! Wire types, key expressions, codec and validation for ClusterComm.
//!
//! Only this crate knows the wire format and the key expressions. Every payload is
//! a 4-byte [`Header`] (magic, format version, [`Kind`]) followed by a bincode body.
//! Decoding ([`decode`]) validates everything a peer could get wrong or forge against
//! an [`Expect`] that the receiver fills from its own configuration; the typed
//! [`DecodeError`] says which field was wrong.
//!
//! Main types: [`Obs`], [`Act`], [`Msg`] (the discrete topic: a step number and one
//! cluster index per env copy, nothing else), [`Latent`], [`Status`], [`EpisodeStats`],
//! [`EnvCounters`], [`TrainStats`], [`Control`], and [`Keys`] for key expressions.
//!
//! This crate depends on neither tokio, zenoh nor tch.

// A library logs through `tracing`; printing is for the binaries, and a stray debug print
// fails clippy.
#![cfg_attr(not(test), deny(clippy::print_stdout, clippy::print_stderr))]

pub mod build;
mod codec;
pub mod comm;
pub mod defaults;
mod keys;
pub mod layout;
mod payload;

pub use codec::{
    decode, decode_header, encode, encode_into, DecodeError, Expect, Header, Kind, Payload,
    HEADER_LEN,
};
pub use comm::{CommMode, UnknownComm};
pub use keys::{KeyError, Keys, Role};
pub use payload::*;

/// Wire format version; a payload with another version is rejected.
pub const VERSION: u8 = 4;
/// Two magic bytes that open every payload.
pub const MAGIC: [u8; 2] = *b"CC";
/// The reserved cluster index that means "no message" (silence).
pub const SILENCE: u8 = u8::MAX;
/// Largest codebook size that fits the discrete topic (indices are `u8`, 255 is silence).
pub const MAX_K: usize = 255;
/// Largest accepted payload in bytes (header included).
pub const MAX_PAYLOAD: usize = 8 << 20;
/// Longest observation frame (values per copy).
pub const MAX_OBS_DIM: usize = 4096;
/// Largest number of agents in a run.
pub const MAX_AGENTS: usize = 64;
/// Largest number of parallel env copies in a run.
pub const MAX_COPIES: usize = 4096;
/// Largest number of indices one agent sends per env copy (`--msg-indices`: product
/// quantisation of its message into M parts, one codebook each).
pub const MAX_MSG_INDICES: usize = 8;
/// Largest number of indices in one discrete message (copies × indices per copy).
pub const MAX_INDICES: usize = MAX_COPIES * MAX_MSG_INDICES;
/// Bits of one index into a codebook of `k` centres: ⌈log2 k⌉ (1 for k ≤ 2).
pub const fn bits_for(k: usize) -> u32 {
    if k <= 2 {
        1
    } else {
        usize::BITS - (k - 1).leading_zeros()
    }
}

/// Steps at or beyond this are refused by every decoder unless the receiver sets its own
/// bound ([`Expect::max_step`]): 2^32 lock-steps is far beyond any run (2.7·10^11 env steps
/// at 64 copies), and a forged far-future step must not reach a learner.
pub const MAX_STEP: u64 = 1 << 32;

#[cfg(test)]
mod tests;
