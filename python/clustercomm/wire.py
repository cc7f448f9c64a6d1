"""Every payload of the ClusterComm bus, encoded and decoded as the Rust ``protocol``
crate does (docs/PROTOCOL.md).

A payload is a 4-byte header (``b"CC"``, the format version, the kind) and a body in
bincode 1.3's default options: integers wider than a byte as varints (below 251 one byte;
else 251, 252 or 253 followed by 2, 4 or 8 little-endian bytes), ``u8`` and ``bool`` as one
byte, floats as little-endian IEEE 754, sequences, strings and byte strings as a varint
length and their items, ``Option`` as a 0/1 byte and the value, an enum as the varint index
of its variant and its fields, a struct as its fields in order. Payloads are plain dicts
with the Rust field names; enums (``phase``, ``state``) are their variant names.

``encode(kind, payload) -> bytes`` and ``decode(data) -> (kind, payload)``; decoding checks
the header, the structure and that nothing trails (the receiver's run-specific checks,
such as index < K, are the caller's).
"""

import struct

MAGIC = b"CC"
VERSION = 4
SILENCE = 255
MAX_PAYLOAD = 8 << 20
MAX_COPIES = 4096
MAX_MSG_INDICES = 8
MAX_INDICES = MAX_COPIES * MAX_MSG_INDICES

KINDS = {
    "obs": 1,
    "act": 2,
    "msg": 3,
    "latent": 4,
    "status": 5,
    "episodes": 6,
    "env_counters": 7,
    "train_stats": 8,
    "control": 9,
    "run_info": 10,
    "centroids": 11,
}
_KIND_NAMES = {v: k for k, v in KINDS.items()}

PHASES = ["Train", "Eval"]
OBS_KINDS = ["Cells", "Dense"]
AGENT_STATES = ["Acting", "Updating", "Leaving"]
COMM_MODES = ["none", "latent", "cluster", "cluster-spherical", "centroid", "random"]


class WireError(ValueError):
    """Bytes that are not a valid payload."""


class _W:
    def __init__(self):
        self.b = bytearray()

    def u8(self, v):
        if not 0 <= v <= 0xFF:
            raise WireError(f"{v} does not fit a u8")
        self.b.append(v)

    def uint(self, v):
        if v < 0:
            raise WireError(f"{v} is negative")
        if v < 251:
            self.b.append(v)
        elif v < 1 << 16:
            self.b.append(251)
            self.b += struct.pack("<H", v)
        elif v < 1 << 32:
            self.b.append(252)
            self.b += struct.pack("<I", v)
        elif v < 1 << 64:
            self.b.append(253)
            self.b += struct.pack("<Q", v)
        else:
            raise WireError(f"{v} does not fit a u64")

    def boolean(self, v):
        self.b.append(1 if v else 0)

    def f32(self, v):
        self.b += struct.pack("<f", v)

    def f64(self, v):
        self.b += struct.pack("<d", v)

    def f32s(self, xs):
        """A sequence of f32 in one call (a list, or anything with ``tobytes`` and
        ``__len__`` such as a float32 numpy array)."""
        self.uint(len(xs))
        if hasattr(xs, "tobytes"):
            self.b += xs.astype("<f4", copy=False).tobytes()
        else:
            self.b += struct.pack(f"<{len(xs)}f", *xs)

    def raw(self, data):
        self.uint(len(data))
        self.b += bytes(data)

    def string(self, s):
        self.raw(s.encode("utf-8"))

    def seq(self, items, item):
        self.uint(len(items))
        for x in items:
            item(x)


class _R:
    def __init__(self, data):
        self.b = memoryview(data)
        self.i = 0

    def take(self, n):
        if self.i + n > len(self.b):
            raise WireError("truncated body")
        out = self.b[self.i : self.i + n]
        self.i += n
        return bytes(out)

    def u8(self):
        return self.take(1)[0]

    def uint(self, bits=64):
        tag = self.u8()
        if tag < 251:
            v = tag
        elif tag == 251:
            v = struct.unpack("<H", self.take(2))[0]
        elif tag == 252:
            v = struct.unpack("<I", self.take(4))[0]
        elif tag == 253:
            v = struct.unpack("<Q", self.take(8))[0]
        else:
            raise WireError(f"bad varint tag {tag}")
        if v >= 1 << bits:
            raise WireError(f"{v} does not fit a u{bits}")
        return v

    def boolean(self):
        v = self.u8()
        if v > 1:
            raise WireError(f"bad bool {v}")
        return v == 1

    def f32(self):
        return struct.unpack("<f", self.take(4))[0]

    def f64(self):
        return struct.unpack("<d", self.take(8))[0]

    def f32s(self):
        n = self.uint()
        if n > MAX_PAYLOAD:
            raise WireError(f"{n} items cannot fit a payload")
        return list(struct.unpack(f"<{n}f", self.take(4 * n)))

    def raw(self):
        return self.take(self.uint())

    def string(self):
        try:
            return self.raw().decode("utf-8")
        except UnicodeDecodeError as e:
            raise WireError(f"bad UTF-8: {e}") from None

    def seq(self, item):
        n = self.uint()
        if n > MAX_PAYLOAD:
            raise WireError(f"{n} items cannot fit a payload")
        return [item() for _ in range(n)]

    def variant(self, names):
        i = self.uint(32)
        if i >= len(names):
            raise WireError(f"unknown variant {i}")
        return names[i]


# --- Msg indices: (code, count, bytes), LSB first at w bits each -------------------------


def index_width(indices):
    """The width w (1..8 bits) and the silence flag the encoder picks for ``indices``."""
    silence = SILENCE in indices
    top = max((i for i in indices if i != SILENCE), default=0)
    w = (top + 1 if silence else top).bit_length()
    return min(max(w, 1), 8), silence


def pack_indices(indices):
    w, silence = index_width(indices)
    ones = (1 << w) - 1
    acc = n = 0
    out = bytearray()
    for i in indices:
        acc |= (ones if silence and i == SILENCE else i) << n
        n += w
        while n >= 8:
            out.append(acc & 0xFF)
            acc >>= 8
            n -= 8
    if n > 0:
        out.append(acc & 0xFF)
    return (w | (0x10 if silence else 0)), bytes(out)


def unpack_indices(code, count, data):
    if code & ~0x1F:
        raise WireError(f"bad index code {code:#x}")
    if count > MAX_INDICES:
        raise WireError(f"{count} indices (at most {MAX_INDICES})")
    w, silence = code & 0x0F, bool(code & 0x10)
    if not 1 <= w <= 8 or len(data) != (count * w + 7) // 8:
        raise WireError(f"{len(data)} bytes do not hold {count} indices of {w} bits")
    ones = (1 << w) - 1
    acc = n = 0
    it = iter(data)
    out = []
    for _ in range(count):
        while n < w:
            acc |= next(it) << n
            n += 8
        v = acc & ones
        acc >>= w
        n -= w
        out.append(SILENCE if silence and v == ones else v)
    if acc:
        raise WireError("padding bits are not zero")
    return out


# --- the payloads ---------------------------------------------------------------------------


def _bools(w, xs):
    w.seq(xs, w.boolean)


def _f32s(w, xs):
    w.seq(xs, w.f32)


def _enc_obs(w, p):
    w.uint(p["step"])
    w.uint(PHASES.index(p["phase"]))
    w.raw(p.get("obs", b""))
    w.f32s(p["rewards"])
    _bools(w, p["dones"])
    _bools(w, p["truncated"])
    w.raw(p.get("final_obs", b""))
    w.f32s(p.get("dense", []))
    w.f32s(p.get("final_dense", []))
    _bools(w, p["successes"])
    w.boolean(p["missed"])


def _dec_obs(r):
    return {
        "step": r.uint(),
        "phase": r.variant(PHASES),
        "obs": list(r.raw()),
        "rewards": r.seq(r.f32),
        "dones": r.seq(r.boolean),
        "truncated": r.seq(r.boolean),
        "final_obs": list(r.raw()),
        "dense": r.f32s(),
        "final_dense": r.f32s(),
        "successes": r.seq(r.boolean),
        "missed": r.boolean(),
    }


def _enc_act(w, p):
    w.uint(p["step"])
    w.raw(p["actions"])


def _dec_act(r):
    return {"step": r.uint(), "actions": list(r.raw())}


def _enc_msg(w, p):
    w.uint(p["step"])
    code, data = pack_indices(p["indices"])
    w.u8(code)
    w.uint(len(p["indices"]))
    w.raw(data)


def _dec_msg(r):
    step = r.uint()
    code = r.u8()
    count = r.uint(32)
    return {"step": step, "indices": unpack_indices(code, count, r.raw())}


def _enc_latent(w, p):
    w.uint(p["step"])
    w.uint(p["dim"])
    _f32s(w, p["values"])


def _dec_latent(r):
    return {"step": r.uint(), "dim": r.uint(16), "values": r.seq(r.f32)}


def _enc_centroids(w, p):
    w.uint(p["k"])
    w.uint(p["dim"])
    _f32s(w, p["centres"])


def _dec_centroids(r):
    return {"k": r.uint(16), "dim": r.uint(16), "centres": r.seq(r.f32)}


def _enc_status(w, p):
    w.uint(p["agent"])
    w.uint(AGENT_STATES.index(p["state"]))
    w.uint(p["step"])


def _dec_status(r):
    return {"agent": r.uint(16), "state": r.variant(AGENT_STATES), "step": r.uint()}


def _enc_episode(w, e):
    w.uint(e["copy"])
    _f32s(w, e["returns"])
    w.boolean(e["success"])
    w.uint(e["steps"])


def _dec_episode(r):
    return {
        "copy": r.uint(32),
        "returns": r.seq(r.f32),
        "success": r.boolean(),
        "steps": r.uint(32),
    }


def _enc_episodes(w, p):
    w.uint(p["step"])
    w.uint(PHASES.index(p["phase"]))
    w.seq(p["episodes"], lambda e: _enc_episode(w, e))


def _dec_episodes(r):
    return {
        "step": r.uint(),
        "phase": r.variant(PHASES),
        "episodes": r.seq(lambda: _dec_episode(r)),
    }


def _enc_env_counters(w, p):
    w.uint(p["step"])
    w.uint(p["env_steps"])
    w.uint(p["episodes"])
    w.seq(p["missed_actions"], w.uint)
    w.seq(p["absent_steps"], w.uint)
    w.uint(p["malformed"])
    w.uint(p["late_actions"])


def _dec_env_counters(r):
    return {
        "step": r.uint(),
        "env_steps": r.uint(),
        "episodes": r.uint(),
        "missed_actions": r.seq(r.uint),
        "absent_steps": r.seq(r.uint),
        "malformed": r.uint(),
        "late_actions": r.uint(),
    }


def _enc_train_stats(w, p):
    w.uint(p["agent"])
    w.uint(p["update"])
    w.uint(p["global_step"])

    def pair(kv):
        w.string(kv[0])
        w.f64(kv[1])

    w.seq(p["values"], pair)


def _dec_train_stats(r):
    return {
        "agent": r.uint(16),
        "update": r.uint(),
        "global_step": r.uint(),
        "values": r.seq(lambda: [r.string(), r.f64()]),
    }


def _enc_control(w, p):
    # The one variant, Shutdown { reason }.
    w.uint(0)
    w.string(p["Shutdown"]["reason"])


def _dec_control(r):
    r.variant(["Shutdown"])
    return {"Shutdown": {"reason": r.string()}}


def _enc_option(w, v, some):
    if v is None:
        w.u8(0)
    else:
        w.u8(1)
        some(v)


def _dec_option(r, some):
    tag = r.u8()
    if tag > 1:
        raise WireError(f"bad option tag {tag}")
    return some() if tag else None


def _enc_space(w, s):
    w.uint(s["obs_dim"])
    w.uint(s["actions"])
    w.u8(s["noop_action"])


def _dec_space(r):
    return {"obs_dim": r.uint(32), "actions": r.uint(16), "noop_action": r.u8()}


def _enc_run_info(w, p):
    w.string(p["env"])
    w.uint(p["agents"])
    w.uint(p["copies"])
    w.uint(OBS_KINDS.index(p["obs_kind"]))
    w.seq(p["spaces"], lambda s: _enc_space(w, s))
    w.uint(p["max_steps"])
    w.uint(p["train_steps"])
    _enc_option(w, p["comm"], w.string)
    _enc_option(w, p["k"], w.uint)


def _dec_run_info(r):
    p = {
        "env": r.string(),
        "agents": r.uint(16),
        "copies": r.uint(32),
        "obs_kind": r.variant(OBS_KINDS),
        "spaces": r.seq(lambda: _dec_space(r)),
        "max_steps": r.uint(32),
        "train_steps": r.uint(),
        "comm": _dec_option(r, r.string),
        "k": _dec_option(r, lambda: r.uint(16)),
    }
    if p["comm"] is not None and p["comm"] not in COMM_MODES:
        raise WireError(f"unknown communication mode {p['comm']!r}")
    return p


_CODECS = {
    "obs": (_enc_obs, _dec_obs),
    "act": (_enc_act, _dec_act),
    "msg": (_enc_msg, _dec_msg),
    "latent": (_enc_latent, _dec_latent),
    "status": (_enc_status, _dec_status),
    "episodes": (_enc_episodes, _dec_episodes),
    "env_counters": (_enc_env_counters, _dec_env_counters),
    "train_stats": (_enc_train_stats, _dec_train_stats),
    "control": (_enc_control, _dec_control),
    "run_info": (_enc_run_info, _dec_run_info),
    "centroids": (_enc_centroids, _dec_centroids),
}


def encode(kind, payload):
    """The bytes of ``payload`` (a dict) of kind ``kind`` (a key of ``KINDS``)."""
    w = _W()
    w.b += MAGIC + bytes([VERSION, KINDS[kind]])
    _CODECS[kind][0](w, payload)
    return bytes(w.b)


def decode(data, expect=None):
    """``(kind, payload)`` of ``data``; ``expect`` (a kind name) refuses any other kind."""
    if len(data) > MAX_PAYLOAD:
        raise WireError(f"payload of {len(data)} bytes exceeds {MAX_PAYLOAD}")
    if len(data) < 4:
        raise WireError(f"payload too short ({len(data)} bytes)")
    if bytes(data[:2]) != MAGIC:
        raise WireError("bad magic bytes")
    if data[2] != VERSION:
        raise WireError(f"unknown format version {data[2]} (this client speaks {VERSION})")
    kind = _KIND_NAMES.get(data[3])
    if kind is None:
        raise WireError(f"unknown payload kind {data[3]}")
    if expect is not None and kind != expect:
        raise WireError(f"wrong payload kind: expected {expect}, got {kind}")
    r = _R(bytes(data[4:]))
    payload = _CODECS[kind][1](r)
    if r.i != len(r.b):
        raise WireError(f"{len(r.b) - r.i} trailing bytes")
    return kind, payload
