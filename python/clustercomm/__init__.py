"""The ClusterComm bus from Python.

`clustercomm.wire` encodes and decodes every payload exactly as the Rust `protocol` crate
does (docs/PROTOCOL.md describes the format; a test checks both sides byte for byte);
`clustercomm.keys` builds the key expressions of a run.
"""

from . import keys, wire

__all__ = ["keys", "wire"]
