//! The communication modes: the six methods of the paper's tables, one type for every
//! process that names them (agents, env server, launcher).

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// How an agent communicates (the six methods of the paper's tables). On the wire and in
/// run folders a mode is its name ([`CommMode::as_str`]), so the bytes are those of the
/// string.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum CommMode {
    /// NoComm: no channel, no message encoder.
    None,
    /// LatentComm: the observation encoder's output itself (32 floats, latent topic).
    Latent,
    /// ClusterComm: the index of the nearest Mini-Batch K-Means centroid (discrete topic).
    Cluster,
    /// ClusterComm (spherical): the same after ScaleNorm r·x/‖x‖ with learned r.
    ClusterSpherical,
    /// CentroidComm: the nearest centroid vector (latent topic).
    Centroid,
    /// Random: uniform random actions, no learning.
    Random,
}

impl CommMode {
    /// Every mode, in the paper's row order.
    pub const ALL: [CommMode; 6] = [
        CommMode::None,
        CommMode::Latent,
        CommMode::Cluster,
        CommMode::ClusterSpherical,
        CommMode::Centroid,
        CommMode::Random,
    ];

    /// The name used on the command line, on the wire and in run folders.
    pub const fn as_str(self) -> &'static str {
        match self {
            CommMode::None => "none",
            CommMode::Latent => "latent",
            CommMode::Cluster => "cluster",
            CommMode::ClusterSpherical => "cluster-spherical",
            CommMode::Centroid => "centroid",
            CommMode::Random => "random",
        }
    }

    /// The method's name in the paper's tables.
    pub const fn paper_name(self) -> &'static str {
        match self {
            CommMode::None => "NoComm",
            CommMode::Latent => "LatentComm",
            CommMode::Cluster => "ClusterComm",
            CommMode::ClusterSpherical => "ClusterComm (Spher.)",
            CommMode::Centroid => "CentroidComm",
            CommMode::Random => "Random",
        }
    }

    /// Position in the paper's row order.
    pub fn rank(self) -> usize {
        self as usize
    }

    /// Whether agents receive messages (and so have a message encoder).
    pub fn communicates(self) -> bool {
        !matches!(self, CommMode::None | CommMode::Random)
    }

    /// Whether messages are cluster indices on the discrete topic.
    pub fn discrete(self) -> bool {
        matches!(self, CommMode::Cluster | CommMode::ClusterSpherical)
    }

    /// Whether the agent keeps a K-Means codebook.
    pub fn uses_codebook(self) -> bool {
        matches!(
            self,
            CommMode::Cluster | CommMode::ClusterSpherical | CommMode::Centroid
        )
    }

    /// Whether the agent learns at all.
    pub fn learns(self) -> bool {
        self != CommMode::Random
    }
}

impl fmt::Display for CommMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// A name that is no communication mode.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("unknown communication mode {0:?}: expected one of none, latent, cluster, cluster-spherical, centroid, random")]
pub struct UnknownComm(pub String);

impl FromStr for CommMode {
    type Err = UnknownComm;
    fn from_str(s: &str) -> Result<Self, UnknownComm> {
        CommMode::ALL
            .into_iter()
            .find(|m| m.as_str() == s)
            .ok_or_else(|| UnknownComm(s.chars().take(64).collect()))
    }
}

impl Serialize for CommMode {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.as_str())
    }
}

impl<'de> Deserialize<'de> for CommMode {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let name = String::deserialize(d)?;
        name.parse().map_err(serde::de::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::CommMode;

    #[test]
    fn every_mode_reads_back_from_its_name_and_nothing_else_does() {
        for m in CommMode::ALL {
            assert_eq!(m.as_str().parse::<CommMode>(), Ok(m));
            assert_eq!(m.to_string(), m.as_str());
            assert_eq!(CommMode::ALL[m.rank()], m);
        }
        let err = "telepathy".parse::<CommMode>().unwrap_err().to_string();
        assert!(
            err.contains("\"telepathy\"") && err.contains("cluster-spherical"),
            "{err}"
        );
        assert!("Cluster".parse::<CommMode>().is_err());
    }

    #[test]
    fn a_mode_is_encoded_as_its_name() {
        let opts = bincode::DefaultOptions::new();
        use bincode::Options;
        let as_mode = opts.serialize(&CommMode::ClusterSpherical).unwrap();
        let as_name = opts.serialize("cluster-spherical").unwrap();
        assert_eq!(as_mode, as_name);
        let back: CommMode = opts.deserialize(&as_name).unwrap();
        assert_eq!(back, CommMode::ClusterSpherical);
        let unknown = opts.serialize("telepathy").unwrap();
        assert!(opts.deserialize::<CommMode>(&unknown).is_err());
    }
}
