//! Header, encoding and validated decoding.

use bincode::Options;
use serde::{de::DeserializeOwned, Serialize};

use crate::{MAGIC, MAX_PAYLOAD, VERSION};

/// What a payload is; the second half of the header.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Kind {
    /// [`crate::Obs`]: env → agent.
    Obs = 1,
    /// [`crate::Act`]: agent → env.
    Act = 2,
    /// [`crate::Msg`]: agent → agents, the discrete topic.
    Msg = 3,
    /// [`crate::Latent`]: agent → agents, continuous baselines.
    Latent = 4,
    /// [`crate::Status`]: agent → env and launcher.
    Status = 5,
    /// [`crate::EpisodeStats`]: env → launcher.
    Episodes = 6,
    /// [`crate::EnvCounters`]: env → launcher.
    EnvCounters = 7,
    /// [`crate::TrainStats`]: agent → launcher.
    TrainStats = 8,
    /// [`crate::Control`]: env or launcher → everyone.
    Control = 9,
    /// [`crate::RunInfo`]: env → agent, the reply of the info queryable.
    RunInfo = 10,
    /// [`crate::Centroids`]: agent → agents, a frozen codebook (CentroidComm evaluation).
    Centroids = 11,
}

impl Kind {
    fn from_u8(b: u8) -> Option<Self> {
        Some(match b {
            1 => Kind::Obs,
            2 => Kind::Act,
            3 => Kind::Msg,
            4 => Kind::Latent,
            5 => Kind::Status,
            6 => Kind::Episodes,
            7 => Kind::EnvCounters,
            8 => Kind::TrainStats,
            9 => Kind::Control,
            10 => Kind::RunInfo,
            11 => Kind::Centroids,
            _ => return None,
        })
    }
}

/// The 4-byte header in front of every payload.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Header {
    /// Format version ([`VERSION`]).
    pub version: u8,
    /// Payload kind.
    pub kind: Kind,
}

/// Length of the header in bytes.
pub const HEADER_LEN: usize = 4;

/// Every way a payload can be wrong.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    /// Fewer bytes than a header.
    #[error("payload too short ({0} bytes)")]
    TooShort(usize),
    /// The magic bytes are not `CC`.
    #[error("bad magic bytes")]
    BadMagic,
    /// A format version this build does not speak.
    #[error("unknown format version {0} (this build speaks {VERSION})")]
    UnknownVersion(u8),
    /// The kind byte names no known payload.
    #[error("unknown payload kind {0}")]
    UnknownKind(u8),
    /// A valid kind, but not the one expected on this key.
    #[error("wrong payload kind: expected {expected:?}, got {got:?}")]
    WrongKind {
        /// Kind the receiver expected.
        expected: Kind,
        /// Kind in the header.
        got: Kind,
    },
    /// Larger than [`MAX_PAYLOAD`] or than the body limit.
    #[error("payload of {len} bytes exceeds the limit of {max}")]
    Oversized {
        /// Payload length.
        len: usize,
        /// Limit.
        max: usize,
    },
    /// The body does not decode (truncated, trailing bytes, bad encoding).
    #[error("malformed body: {0}")]
    Malformed(String),
    /// An agent id at or above the number of agents.
    #[error("agent id {agent} out of range (agents: {agents})")]
    AgentOutOfRange {
        /// Agent id in the payload.
        agent: usize,
        /// Number of agents in the run.
        agents: usize,
    },
    /// A cluster index at or above K that is not silence.
    #[error("cluster index {index} out of range (K = {k})")]
    IndexOutOfRange {
        /// Index in the payload.
        index: u8,
        /// Codebook size.
        k: usize,
    },
    /// An action at or above the number of actions.
    #[error("action {action} out of range (actions: {actions})")]
    ActionOutOfRange {
        /// Action in the payload.
        action: u8,
        /// Number of actions.
        actions: usize,
    },
    /// A per-copy vector whose length is not what the run's sizes imply.
    #[error("{field}: length {got}, expected {expected}")]
    BatchLength {
        /// Which field.
        field: &'static str,
        /// Length implied by the run's configuration.
        expected: usize,
        /// Length in the payload.
        got: usize,
    },
    /// A step number beyond the run's horizon.
    #[error("step {step} out of range (max {max})")]
    StepOutOfRange {
        /// Step in the payload.
        step: u64,
        /// Largest valid step.
        max: u64,
    },
    /// A success flag on a copy whose episode did not end.
    #[error("successes[{0}] is set but that copy's episode did not end")]
    SuccessWithoutDone(usize),
    /// A truncation flag on a copy whose episode did not end, or ended in success (a
    /// success terminates the episode).
    #[error("truncated[{0}] is set but that copy's episode did not end, or ended in success")]
    TruncatedWithoutDone(usize),
    /// A NaN or infinite float where a finite one is required.
    #[error("{0}: non-finite value")]
    NonFinite(&'static str),
    /// An `Obs` with both cells and vector frames, or with the kind the run does not use.
    #[error("obs: frames of the wrong kind (a run sends either one-hot cells or vectors)")]
    MixedFrames,
    /// A free-form field that is too long or has too many entries.
    #[error("{field}: {got} entries exceed the limit of {max}")]
    TooMany {
        /// Which field.
        field: &'static str,
        /// Entries in the payload.
        got: usize,
        /// Limit.
        max: usize,
    },
}

/// What a receiver knows about its run, used to validate what peers send. A size of
/// `None` is not checked (for example a launcher that does not know the obs size).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Expect {
    /// Number of agents N.
    pub agents: Option<usize>,
    /// Number of env copies B.
    pub copies: Option<usize>,
    /// Codebook size K.
    pub k: Option<usize>,
    /// Indices per copy in a discrete message (`--msg-indices`; absent: 1).
    pub msg_indices: Option<usize>,
    /// Number of actions |A|.
    pub actions: Option<usize>,
    /// Observation length per copy.
    pub obs_dim: Option<usize>,
    /// What frames the run's observations are.
    pub obs_kind: Option<crate::ObsKind>,
    /// Latent vector length per copy.
    pub latent_dim: Option<usize>,
    /// Largest valid step number.
    pub max_step: Option<u64>,
}

/// A payload type: its kind and the checks that only the receiver can make.
pub trait Payload: Serialize + DeserializeOwned {
    /// The header kind of this type.
    const KIND: Kind;
    /// Checks every field against the receiver's run configuration.
    fn validate(&self, expect: &Expect) -> Result<(), DecodeError>;
}

fn options() -> impl Options {
    bincode::DefaultOptions::new()
        .with_limit((MAX_PAYLOAD - HEADER_LEN) as u64)
        .reject_trailing_bytes()
}

/// Encodes `payload` with its header into a new buffer.
pub fn encode<T: Payload>(payload: &T) -> Vec<u8> {
    let mut buf = Vec::new();
    encode_into(payload, &mut buf);
    buf
}

/// Encodes `payload` with its header into `buf` (cleared first), reusing its capacity.
pub fn encode_into<T: Payload>(payload: &T, buf: &mut Vec<u8>) {
    buf.clear();
    buf.extend_from_slice(&MAGIC);
    buf.push(VERSION);
    buf.push(T::KIND as u8);
    options()
        .serialize_into(&mut *buf, payload)
        .expect("serialising plain data into a Vec cannot fail");
}

/// Reads and checks the header only.
pub fn decode_header(bytes: &[u8]) -> Result<Header, DecodeError> {
    if bytes.len() > MAX_PAYLOAD {
        return Err(DecodeError::Oversized {
            len: bytes.len(),
            max: MAX_PAYLOAD,
        });
    }
    if bytes.len() < HEADER_LEN {
        return Err(DecodeError::TooShort(bytes.len()));
    }
    if bytes[0..2] != MAGIC {
        return Err(DecodeError::BadMagic);
    }
    if bytes[2] != VERSION {
        return Err(DecodeError::UnknownVersion(bytes[2]));
    }
    let kind = Kind::from_u8(bytes[3]).ok_or(DecodeError::UnknownKind(bytes[3]))?;
    Ok(Header {
        version: bytes[2],
        kind,
    })
}

/// Decodes and validates a payload of type `T`. Never panics, whatever the bytes.
pub fn decode<T: Payload>(bytes: &[u8], expect: &Expect) -> Result<T, DecodeError> {
    let header = decode_header(bytes)?;
    if header.kind != T::KIND {
        return Err(DecodeError::WrongKind {
            expected: T::KIND,
            got: header.kind,
        });
    }
    let value: T = options()
        .deserialize(&bytes[HEADER_LEN..])
        .map_err(|e| DecodeError::Malformed(e.to_string()))?;
    value.validate(expect)?;
    Ok(value)
}
