"""Any PettingZoo ``ParallelEnv`` served on the ClusterComm bus, in ``env-server``'s place.

The Rust agents cannot tell the two apart: this host answers the run-information query,
waits for every agent's liveliness token, publishes each agent's observations of B copies
of the environment per lock-step and steps them with the actions that came back in time,
switches to evaluation after the training budget, and ends the run with a ``Shutdown``.
It writes ``episodes.csv``, ``env-stats.json`` and TensorBoard scalars into ``--run-dir``
as ``env-server`` does, so ``launcher up --env pettingzoo:MODULE:FACTORY`` reads its runs
like any other.

What it asks of the environment (refused with a clear error otherwise): discrete action
spaces, ``Box`` observation spaces (flattened to vectors of ``float32``), and the same
agents in ``possible_agents``, ``reset`` and ``step``. Agent ``k`` of the run is
``possible_agents[k]``. An episode of a copy ends when every agent is terminated or
truncated, or at ``--max-steps``; it is a truncation (the learners bootstrap from the real
final observation) when no agent terminated and it was no success. Success is the rule the
user states: ``--success-key KEY`` (an agent's final ``info[KEY]`` is true) or
``--success-return X`` (the team's mean return reaches X); without either, no episode is a
success. An agent whose action misses the step deadline gets action 0 (``noop_action`` 0 in
the run information). Copy ``c`` is first reset with seed ``seed · 1000003 + c``.

Command line::

    python -m clustercomm.host describe --env MODULE:FACTORY [--env-kwargs JSON]
    python -m clustercomm.host serve --env MODULE:FACTORY --run RUN --listen tcp/... ...

``describe`` prints the environment's agents and spaces as JSON (the launcher asks it
before it starts the agents). Needs ``eclipse-zenoh``, ``numpy`` and ``pettingzoo``.
"""

import argparse
import csv
import importlib
import json
import math
import os
import queue
import resource
import signal
import socket
import struct
import sys
import time
import traceback

from . import wire
from .keys import Keys

# The longest frame a run carries (the Rust protocol's MAX_OBS_DIM).
_MAX_OBS_DIM = 4096


class HostError(Exception):
    """An environment the host cannot serve, or flags that cannot work together."""


# --- the environment ----------------------------------------------------------------------


def load_factory(target):
    """``MODULE:FACTORY`` as a callable (``FACTORY`` may be dotted: ``mod:Class.make``)."""
    module, sep, attr = target.partition(":")
    if not sep or not module or not attr:
        raise HostError(
            f"--env {target!r}: give MODULE:FACTORY, for example "
            f"mpe2.simple_speaker_listener_v4:parallel_env"
        )
    try:
        obj = importlib.import_module(module)
    except ImportError as e:
        raise HostError(f"--env {target!r}: cannot import {module!r}: {e}") from None
    for part in attr.split("."):
        if not hasattr(obj, part):
            raise HostError(f"--env {target!r}: {module!r} has no {attr!r}")
        obj = getattr(obj, part)
    if not callable(obj):
        raise HostError(f"--env {target!r}: {attr!r} is not callable")
    return obj


def describe(env):
    """The spaces of ``env`` as the run information announces them; raises ``HostError``
    for what the learners cannot take."""
    from gymnasium import spaces

    agents = list(env.possible_agents)
    if not agents:
        raise HostError("the environment has no possible_agents")
    if len(agents) > 64:
        raise HostError(f"the environment has {len(agents)} agents; a run takes at most 64")
    out = []
    for a in agents:
        act, obs = env.action_space(a), env.observation_space(a)
        if not isinstance(act, spaces.Discrete):
            raise HostError(
                f"agent {a!r}: action space {act} is not Discrete; the learners choose one of "
                f"n actions (for MPE, pass continuous_actions=False)"
            )
        if act.n < 1 or act.n > 256 or int(getattr(act, "start", 0)) != 0:
            raise HostError(f"agent {a!r}: Discrete({act.n}) must have 1..256 actions from 0")
        if not isinstance(obs, spaces.Box):
            raise HostError(
                f"agent {a!r}: observation space {obs} is not a Box; the learners take vectors "
                f"(wrap the env to flatten or one-hot its observation)"
            )
        dim = int(math.prod(obs.shape))
        if not 1 <= dim <= _MAX_OBS_DIM:
            raise HostError(f"agent {a!r}: {dim} observation values; 1..{_MAX_OBS_DIM} fit")
        out.append({"name": str(a), "obs_dim": dim, "actions": int(act.n), "noop_action": 0})
    return out


def _max_steps(env, given):
    if given:
        return given
    for attr in ("max_cycles", "max_episode_steps", "_max_episode_steps", "max_steps"):
        v = getattr(env.unwrapped if hasattr(env, "unwrapped") else env, attr, None)
        if isinstance(v, int) and v > 0:
            return v
    return 0


class Copy:
    """One copy of the environment with its episode's bookkeeping."""

    def __init__(self, env, names, dims, seed):
        self.env, self.names, self.dims = env, names, dims
        self.known = frozenset(names)
        self.first_seed = seed
        self.obs = None  # per agent: float32 vector
        self.returns = [0.0] * len(names)
        self.length = 0

    def vector(self, k, o):
        import numpy as np

        v = np.asarray(o, dtype=np.float32).reshape(-1)
        if v.shape[0] != self.dims[k]:
            raise HostError(
                f"agent {self.names[k]!r}: an observation of {v.shape[0]} values, its space "
                f"has {self.dims[k]}"
            )
        # Finiteness is checked once per lock-step over every copy's frames (publish).
        return v

    def reset(self):
        seed, self.first_seed = self.first_seed, None
        obs, _ = self.env.reset(seed=seed)
        self._check_agents(obs, "reset")
        self.obs = [self.vector(k, obs[a]) for k, a in enumerate(self.names)]
        self.returns = [0.0] * len(self.names)
        self.length = 0

    def _check_agents(self, d, where):
        extra = d.keys() - self.known
        if extra:
            raise HostError(
                f"{where} returned agents {sorted(map(str, extra))} that are not in "
                f"possible_agents {self.names}"
            )
        if where == "reset" and d.keys() != self.known:
            raise HostError(
                f"reset returned observations of {sorted(map(str, d))}, possible_agents "
                f"are {self.names}: every agent must be there at the start"
            )

    def step(self, actions, max_steps):
        """Steps with ``actions`` (one per agent); returns (rewards, done, terminated,
        infos) and leaves the next observation in ``self.obs``."""
        live = list(self.env.agents)
        obs, rew, term, trunc, infos = self.env.step(
            {a: int(actions[k]) for k, a in enumerate(self.names) if a in live}
        )
        for d, where in ((obs, "step"), (rew, "step's rewards")):
            self._check_agents(d, where)
        rewards = [float(rew.get(a, 0.0)) for a in self.names]
        if not all(math.isfinite(r) for r in rewards):
            raise HostError(f"a non-finite reward {rewards}")
        for k, a in enumerate(self.names):
            if a in obs:
                self.obs[k] = self.vector(k, obs[a])
            self.returns[k] += rewards[k]
        self.length += 1
        terminated = any(bool(term.get(a, False)) for a in self.names)
        ended = all(bool(term.get(a, False) or trunc.get(a, False)) for a in live)
        done = ended or not self.env.agents or (max_steps and self.length >= max_steps)
        return rewards, bool(done), terminated, infos


# --- files of the run folder ----------------------------------------------------------------


_CRC_TABLE = []
for _i in range(256):
    _c = _i
    for _ in range(8):
        _c = (_c >> 1) ^ 0x82F63B78 if _c & 1 else _c >> 1
    _CRC_TABLE.append(_c)


def _crc32c(data):
    c = 0xFFFFFFFF
    for b in data:
        c = _CRC_TABLE[(c ^ b) & 0xFF] ^ (c >> 8)
    return c ^ 0xFFFFFFFF


def _masked(data):
    c = _crc32c(data)
    return ((((c >> 15) | (c << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF


def _varint(v):
    out = bytearray()
    while True:
        b = v & 0x7F
        v >>= 7
        out.append(b | (0x80 if v else 0))
        if not v:
            return bytes(out)


def _field(num, wire_type, body):
    return _varint(num << 3 | wire_type) + body


def _bytes_field(num, data):
    return _field(num, 2, _varint(len(data)) + data)


class EventWriter:
    """TensorBoard scalars (``tfevents`` records of ``Event`` protos), as env-server's."""

    def __init__(self, folder):
        name = f"events.out.tfevents.{int(time.time())}.{socket.gethostname()}.{os.getpid()}"
        self.f = open(os.path.join(folder, name), "ab")
        self._write(_bytes_field(3, b"brain.Event:2"), 0)

    def _write(self, body, step):
        ev = _field(1, 1, struct.pack("<d", time.time())) + _field(2, 0, _varint(step)) + body
        head = struct.pack("<Q", len(ev))
        self.f.write(head + struct.pack("<I", _masked(head)) + ev + struct.pack("<I", _masked(ev)))

    def scalar(self, tag, value, step):
        val = _bytes_field(1, tag.encode()) + _field(2, 5, struct.pack("<f", value))
        self._write(_bytes_field(5, _bytes_field(1, val)), step)

    def close(self):
        self.f.close()


def _summary(eps):
    n = len(eps)
    if not n:
        return {"episodes": 0, "mean_reward": 0.0, "success_rate": 0.0, "mean_steps": 0.0}
    return {
        "episodes": n,
        "mean_reward": sum(e["mean"] for e in eps) / n,
        "success_rate": sum(e["success"] for e in eps) / n,
        "mean_steps": sum(e["steps"] for e in eps) / n,
    }


def _write_json_atomic(path, value):
    tmp = os.path.join(os.path.dirname(path), f".{os.path.basename(path)}.tmp-{os.getpid()}")
    with open(tmp, "w") as f:
        json.dump(value, f, indent=2)
        f.write("\n")
    os.replace(tmp, path)


def _peak_rss_kb():
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0


def _percentile(sorted_us, p):
    if not sorted_us:
        return 0.0
    return float(sorted_us[round((len(sorted_us) - 1) * p)])


# --- the server -------------------------------------------------------------------------------


class Host:
    """Serves ``copies`` copies of the environment made by ``factory(**kwargs)``."""

    def __init__(self, a, factory, kwargs):
        self.a = a
        self.envs = []
        for _ in range(a.copies):
            self.envs.append(factory(**kwargs))
        self.spaces = describe(self.envs[0])
        self.names = [s["name"] for s in self.spaces]
        self.dims = [s["obs_dim"] for s in self.spaces]
        self.n = len(self.names)
        self.max_steps = _max_steps(self.envs[0], a.max_steps)
        self.copies = [
            Copy(e, self.names, self.dims, a.seed * 1_000_003 + c) for c, e in enumerate(self.envs)
        ]
        self.keys = Keys(a.run)
        self.events = queue.Queue()
        self.present = [False] * self.n
        self.state = ["Acting"] * self.n
        self.since = [0.0] * self.n
        self.counters = {
            "step": 0,
            "env_steps": 0,
            "episodes": 0,
            "missed_actions": [0] * self.n,
            "absent_steps": [0] * self.n,
            "malformed": 0,
            "late_actions": 0,
        }
        self.lock_steps = -(-a.train_steps // a.copies)
        self.interrupted = False
        # Where the training lock-steps' time goes, seconds: waiting for the agents'
        # actions, stepping the environments, encoding and publishing observations.
        self.spent = {"wait": 0.0, "env": 0.0, "publish": 0.0}

    # The bus.
    def info(self):
        return {
            "env": f"pettingzoo:{self.a.env}"[:64],
            "agents": self.n,
            "copies": self.a.copies,
            "obs_kind": "Dense",
            "spaces": [{k: s[k] for k in ("obs_dim", "actions", "noop_action")} for s in self.spaces],
            "max_steps": self.max_steps,
            "train_steps": self.a.train_steps,
            "comm": self.a.comm,
            "k": self.a.k,
        }

    def _agent_of(self, key, topic):
        prefix = f"{self.keys.root}/{topic}/"
        s = str(key)
        if not s.startswith(prefix):
            return None
        tail = s[len(prefix):]
        if not tail.isdigit() or (tail != "0" and tail.startswith("0")) or int(tail) >= self.n:
            return None
        return int(tail)

    def open(self):
        import zenoh

        conf = zenoh.Config()
        if self.a.listen:
            conf.insert_json5("listen/endpoints", json.dumps([self.a.listen]))
        if self.a.connect:
            conf.insert_json5("connect/endpoints", json.dumps(self.a.connect))
        conf.insert_json5("scouting/multicast/enabled", "false")
        self.z = zenoh.open(conf)
        block = zenoh.CongestionControl.BLOCK

        def pub(key):
            return self.z.declare_publisher(key, congestion_control=block, express=True)

        self.obs_pubs = [pub(self.keys.obs(k)) for k in range(self.n)]
        self.episodes_pub = pub(self.keys.episodes())
        self.counters_pub = pub(self.keys.env_counters())
        self.control_pub = pub(self.keys.control())
        q = self.events
        self.subs = [
            self.z.declare_subscriber(self.keys.all("act"), lambda s: q.put(("act", s))),
            self.z.declare_subscriber(self.keys.all("status"), lambda s: q.put(("status", s))),
            self.z.liveliness().declare_subscriber(
                f"{self.keys.root}/alive/agent/*", lambda s: q.put(("alive", s)), history=True
            ),
        ]
        info = wire.encode("run_info", self.info())
        self.queryable = self.z.declare_queryable(
            self.keys.info(), lambda query: query.reply(self.keys.info(), info)
        )
        self.token = self.z.liveliness().declare_token(self.keys.alive_env())

    def close(self):
        time.sleep(0.2)
        self.token.undeclare()
        self.z.close()

    def handle(self, what, s, now):
        """One bus event; returns an action ``(agent, step, actions)`` or None."""
        import zenoh

        if what == "alive":
            k = self._agent_of(s.key_expr, "alive/agent")
            if k is not None:
                self.present[k] = s.kind == zenoh.SampleKind.PUT
                if self.present[k]:
                    self.state[k] = "Acting"
                self.since[k] = now
            return None
        topic = "act" if what == "act" else "status"
        k = self._agent_of(s.key_expr, topic)
        try:
            if k is None:
                raise wire.WireError(f"{s.key_expr} names no agent of the run")
            kind, p = wire.decode(s.payload.to_bytes(), expect=topic)
            if topic == "status":
                if p["agent"] != k:
                    raise wire.WireError(f"status of agent {p['agent']} on {s.key_expr}")
                self.state[k] = p["state"]
                self.since[k] = now
                return None
            acts = p["actions"]
            if len(acts) != self.a.copies or any(x >= self.spaces[k]["actions"] for x in acts):
                raise wire.WireError(f"{len(acts)} actions, some out of range")
            return k, p["step"], acts
        except wire.WireError as e:
            self.counters["malformed"] += 1
            log(f"dropped a bad payload on {s.key_expr}: {e}")
            return None

    def wait_for_agents(self):
        start = time.monotonic()
        said = start
        while not all(self.present):
            try:
                what, s = self.events.get(timeout=0.1)
                self.handle(what, s, time.monotonic())
            except queue.Empty:
                pass
            now = time.monotonic()
            if self.a.join_timeout_s and now - start > self.a.join_timeout_s:
                missing = [k for k in range(self.n) if not self.present[k]]
                raise HostError(f"agents {missing} did not join within {self.a.join_timeout_s} s")
            if now - said > 5:
                missing = [k for k in range(self.n) if not self.present[k]]
                log(f"waiting for agents {missing} to join")
                said = now
            if self.interrupted:
                return

    def collect(self, step, published):
        """The actions of lock-step ``step`` (copy-major rows of N), and who missed."""
        acts = [[0] * self.n for _ in range(self.a.copies)]
        answered = [False] * self.n
        while True:
            now = time.monotonic()
            waiting = []
            for k in range(self.n):
                if answered[k] or not self.present[k] or self.state[k] == "Leaving":
                    continue
                if self.state[k] == "Updating":
                    due = self.since[k] + self.a.update_timeout_s
                else:
                    due = max(published, self.since[k]) + self.a.step_deadline_ms / 1000
                if now < due:
                    waiting.append(due)
            if not waiting or self.interrupted:
                break
            try:
                what, s = self.events.get(timeout=max(0.0, min(waiting) - now))
            except queue.Empty:
                continue
            got = self.handle(what, s, time.monotonic())
            if got is None:
                continue
            k, st, a = got
            if st != step:
                self.counters["late_actions"] += 1
            elif not answered[k]:
                answered[k] = True
                for c in range(self.a.copies):
                    acts[c][k] = a[c]
        missed = [False] * self.n
        for k in range(self.n):
            if answered[k]:
                continue
            if self.present[k] and self.state[k] != "Leaving":
                self.counters["missed_actions"][k] += 1
                missed[k] = True
            else:
                self.counters["absent_steps"][k] += 1
        return acts, missed, all(answered) and all(s == "Acting" for s in self.state)

    def publish(self, step, phase, rewards, dones, truncated, finals, successes, missed):
        import numpy as np

        b = self.a.copies
        for k in range(self.n):
            frames = np.concatenate([c.obs[k] for c in self.copies])
            fin = [finals[c][k] for c in range(b) if truncated[c]]
            if not np.isfinite(frames).all() or (fin and not np.isfinite(np.concatenate(fin)).all()):
                raise HostError(f"agent {self.names[k]!r}: a non-finite observation value")
            p = {
                "step": step,
                "phase": phase,
                "obs": b"",
                "rewards": [rewards[c][k] for c in range(b)],
                "dones": dones,
                "truncated": truncated,
                "final_obs": b"",
                "dense": frames,
                "final_dense": np.concatenate(fin) if fin else [],
                "successes": successes,
                "missed": missed[k],
            }
            self.obs_pubs[k].put(wire.encode("obs", p))

    def serve(self):
        a = self.a
        b, n = a.copies, self.n
        out = a.run_dir
        csv_file = writer = tb = None
        if out:
            os.makedirs(out, exist_ok=True)
            csv_file = open(os.path.join(out, "episodes.csv"), "w", newline="")
            writer = csv.writer(csv_file, lineterminator="\n")
            writer.writerow(
                ["step", "phase", "copy", "success", "steps", "mean_return"]
                + [f"return_{k}" for k in range(n)]
            )
            tb = EventWriter(out)
        self.open()
        log(f"serving {a.env} ({n} agents, {b} copies) on run {a.run}; waiting for the agents")
        self.wait_for_agents()
        for c in self.copies:
            c.reset()
        phase = "Train" if self.lock_steps > 0 else "Eval"
        zeros = [[0.0] * n for _ in range(b)]
        no = [False] * b
        start_eval = phase == "Eval"
        train_eps, eval_eps, outbox = [], [], []
        lat = []
        t0 = time.monotonic()
        train_seconds = eval_seconds = 0.0
        eval_t0 = None
        eval_lock_steps = 0
        step = 0
        last_sent = time.monotonic()
        active = list(range(min(b, a.eval_episodes))) if start_eval else []
        eval_started = len(active)
        window = max(a.train_steps // 500, b)
        win = []
        next_point = window
        self.publish(step, phase, zeros, [start_eval] * b, no, None, no, [False] * n)
        published = time.monotonic()
        acting = set(range(b))
        while not self.interrupted:
            acts, missed, clean = self.collect(step, published)
            closed = time.monotonic()
            training = phase == "Train"
            if training:
                self.spent["wait"] += closed - published
            if clean:
                lat.append(int((closed - published) * 1e6))
            if phase == "Train" and step == self.lock_steps:
                # The closing round: the agents' last rollout is complete; its actions
                # are not applied.
                train_seconds = closed - t0
                step += 1
                if a.eval_episodes == 0:
                    break
                finals = [list(c.obs) for c in self.copies]
                for c in self.copies:
                    c.reset()
                phase = "Eval"
                active = list(range(min(b, a.eval_episodes)))
                eval_started = len(active)
                self._flush(outbox, "Train", step)
                self.publish(step, phase, zeros, [True] * b, [True] * b, finals, no, [False] * n)
                published = time.monotonic()
                continue
            rewards, dones, truncs, succs, finals = [], [], [], [], [None] * b
            for ci, c in enumerate(self.copies):
                r, done, terminated, infos = c.step(acts[ci], self.max_steps)
                rewards.append(r)
                success = False
                if done:
                    mean = sum(c.returns) / n
                    if a.success_key:
                        success = any(bool((infos.get(x) or {}).get(a.success_key)) for x in self.names)
                    elif a.success_return is not None:
                        success = mean >= a.success_return
                    trunc = not terminated and not success
                    if trunc:
                        finals[ci] = list(c.obs)
                    ep = {"copy": ci, "returns": list(c.returns), "success": success,
                          "steps": c.length, "mean": mean}
                    counted = phase == "Train" or ci in active
                    if counted:
                        self.counters["episodes"] += 1
                        (train_eps if phase == "Train" else eval_eps).append((step, ep))
                        outbox.append(ep)
                        if writer:
                            writer.writerow(
                                [step, phase.lower(), ci, int(success), c.length, f"{mean:.5f}"]
                                + [f"{x:.5f}" for x in c.returns]
                            )
                        if phase == "Train":
                            win.append(ep)
                    if phase == "Eval" and ci in active and eval_started >= a.eval_episodes:
                        active.remove(ci)
                    elif phase == "Eval" and ci in active:
                        eval_started += 1
                    c.reset()
                else:
                    trunc = False
                dones.append(done)
                truncs.append(trunc)
                succs.append(success)
            stepped = time.monotonic()
            if training:
                self.spent["env"] += stepped - closed
            if phase == "Train":
                self.counters["env_steps"] += b
            else:
                eval_lock_steps += 1
                if eval_t0 is None:
                    eval_t0 = time.monotonic()
                    eval_lock_steps = 0
            step += 1
            self.counters["step"] = step
            if tb and phase == "Train" and (step * b >= next_point):
                self._points(tb, win, step * b)
                win, next_point = [], next_point + window
            if phase == "Eval" and (
                len(eval_eps) >= a.eval_episodes
                or (a.eval_seconds and eval_t0 and time.monotonic() - eval_t0 >= a.eval_seconds)
            ):
                eval_seconds = time.monotonic() - eval_t0 if eval_t0 else 0.0
                break
            self.publish(step, phase, rewards, dones, truncs, finals, succs, missed)
            published = time.monotonic()
            if training:
                self.spent["publish"] += published - stepped
            if outbox and (published - last_sent >= 0.25 or len(outbox) + b > 4096):
                self._flush(outbox, phase, step - 1)
                last_sent = published
                self.counters_pub.put(wire.encode("env_counters", self.counters))
                if csv_file:
                    csv_file.flush()
            elif published - last_sent >= 0.25:
                last_sent = published
                self.counters_pub.put(wire.encode("env_counters", self.counters))
        if not train_seconds:
            train_seconds = time.monotonic() - t0
        self._flush(outbox, phase, max(step - 1, 0))
        self.counters_pub.put(wire.encode("env_counters", self.counters))
        reason = "interrupted" if self.interrupted else "done"
        self.control_pub.put(wire.encode("control", {"Shutdown": {"reason": reason}}))
        if csv_file:
            csv_file.close()
        train = [e for _, e in train_eps]
        tail_from = self.lock_steps - self.lock_steps // 10
        last = [e for s, e in train_eps if s >= tail_from] or train[-1:]
        if tb:
            if win:
                self._points(tb, win, self.counters["env_steps"])
            if eval_eps and not self.interrupted:
                self._points(tb, [e for _, e in eval_eps], self.counters["env_steps"], "eval")
            tb.close()
        lat.sort()
        usage = resource.getrusage(resource.RUSAGE_SELF)
        report = {
            "env": f"pettingzoo:{a.env}",
            "agents": n,
            "copies": b,
            "steps": self.counters["step"],
            "train_env_steps": self.counters["env_steps"],
            "train_seconds": train_seconds,
            "train": _summary(train),
            "train_last": _summary(last),
            "eval": _summary([e for _, e in eval_eps]) if eval_eps and not self.interrupted else None,
            "counters": self.counters,
            "lockstep": {
                "samples": len(lat),
                "p50_us": _percentile(lat, 0.5),
                "p99_us": _percentile(lat, 0.99),
            },
            "interrupted": self.interrupted,
            "eval_seconds": eval_seconds,
            "eval_lock_steps": eval_lock_steps,
            "peak_rss_kb": _peak_rss_kb(),
            "cpu_seconds": usage.ru_utime + usage.ru_stime,
            "build": {"commit": "unknown", "dirty": False},
            "host_seconds": dict(self.spent),
        }
        if out:
            _write_json_atomic(os.path.join(out, "env-stats.json"), report)
        return report

    def _points(self, tb, eps, x, group="team"):
        if not eps:
            return
        s = _summary(eps)
        tb.scalar(f"{group}/success_rate", s["success_rate"], x)
        tb.scalar(f"{group}/episode_length", s["mean_steps"], x)
        tb.scalar(f"{group}/mean_return", s["mean_reward"], x)
        tb.scalar(f"{group}/episodes", float(s["episodes"]), x)

    def _flush(self, outbox, phase, step):
        if not outbox:
            return
        eps = [{k: e[k] for k in ("copy", "returns", "success", "steps")} for e in outbox]
        self.episodes_pub.put(wire.encode("episodes", {"step": step, "phase": phase, "episodes": eps}))
        outbox.clear()

    def shutdown_on_error(self, why):
        """Ends the run for the agents (they save their checkpoints and leave)."""
        try:
            self.control_pub.put(wire.encode("control", {"Shutdown": {"reason": why[:1000]}}))
        except Exception:  # noqa: BLE001 - the bus may be the thing that failed
            pass


def log(msg):
    print(f"host: {msg}", file=sys.stderr, flush=True)


def _kwargs(text):
    if not text:
        return {}
    try:
        v = json.loads(text)
    except json.JSONDecodeError as e:
        raise HostError(f"--env-kwargs is not JSON: {e}") from None
    if not isinstance(v, dict):
        raise HostError("--env-kwargs must be a JSON object, e.g. '{\"max_cycles\": 25}'")
    return v


def _parser():
    p = argparse.ArgumentParser(prog="python -m clustercomm.host", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("describe", help="print the environment's agents and spaces as JSON")
    s = sub.add_parser("serve", help="serve the environment on the bus")
    for q in (d, s):
        q.add_argument("--env", required=True, metavar="MODULE:FACTORY",
                       help="a callable that returns a PettingZoo ParallelEnv")
        q.add_argument("--env-kwargs", default="", metavar="JSON",
                       help="keyword arguments for the factory, a JSON object")
        q.add_argument("--max-steps", type=int, default=0,
                       help="episode length limit (default: the env's own max_cycles or none)")
        q.add_argument("--success-key", default="", metavar="KEY",
                       help="an episode is a success when an agent's final info[KEY] is true")
        q.add_argument("--success-return", type=float, default=None, metavar="X",
                       help="an episode is a success when the team's mean return reaches X")
    s.add_argument("--run", default="default")
    s.add_argument("--copies", type=int, default=16)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--train-steps", type=int, default=100_000)
    s.add_argument("--eval-episodes", type=int, default=0)
    s.add_argument("--eval-seconds", type=float, default=0.0)
    s.add_argument("--step-deadline-ms", type=float, default=500.0)
    s.add_argument("--update-timeout-s", type=float, default=300.0)
    s.add_argument("--join-timeout-s", type=float, default=0.0, help="0: wait forever")
    s.add_argument("--run-dir", default="")
    s.add_argument("--comm", default=None, choices=wire.COMM_MODES)
    s.add_argument("--k", type=int, default=None)
    s.add_argument("-l", "--listen", default="")
    s.add_argument("-e", "--connect", action="append", default=[])
    s.add_argument("--start-step", type=int, default=0)
    s.add_argument("--take-over", action="store_true")
    return p


def main(argv=None):
    a = _parser().parse_args(argv)
    try:
        kwargs = _kwargs(a.env_kwargs)
        factory = load_factory(a.env)
        if a.cmd == "describe":
            env = factory(**kwargs)
            out = {"env": f"pettingzoo:{a.env}", "agents": describe(env),
                   "max_steps": _max_steps(env, a.max_steps)}
            print(json.dumps(out))
            return 0
        if a.take_over or a.start_step:
            raise HostError(
                "a PettingZoo env cannot be taken over or resumed mid-run (its state is in "
                "this process): start the run again"
            )
        if not 1 <= a.copies <= wire.MAX_COPIES:
            raise HostError(f"--copies must be between 1 and {wire.MAX_COPIES}")
        if a.train_steps == 0 and a.eval_episodes == 0:
            raise HostError("nothing to do: --train-steps and --eval-episodes are both 0")
        if a.success_key and a.success_return is not None:
            raise HostError("give --success-key or --success-return, not both")
        host = Host(a, factory, kwargs)
    except HostError as e:
        log(f"error: {e}")
        return 2

    def stop(_sig, _frame):
        host.interrupted = True

    signal.signal(signal.SIGINT, stop)
    signal.signal(signal.SIGTERM, stop)
    try:
        r = host.serve()
    except Exception as e:  # noqa: BLE001 - the env's own code raised: end the run cleanly
        log("the environment raised; the run stops (the agents keep their checkpoints):\n"
            + traceback.format_exc())
        host.shutdown_on_error(f"the environment raised {type(e).__name__}: {e}")
        host.close()
        return 1
    host.close()
    ev = r["eval"]
    log(f"done: {r['train_env_steps']} training env steps"
        + (f", eval success {ev['success_rate']:.3f}" if ev else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
