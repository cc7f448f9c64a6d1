"""A PettingZoo ``ParallelEnv`` over the bus: a ClusterComm environment served by a real
``env-server`` process, every agent's seat taken by this Python process.

Each ``reset(seed=S)`` starts an ``env-server serve`` (one copy, the seed ``S``, a step
deadline long enough for any Python step) and joins it as all of its agents over zenoh;
``reset()`` without a seed goes on with the episode the server's auto-reset began (or
starts a new server mid-episode). ``step`` publishes one ``Act`` per agent and returns when
every agent's next ``Obs`` is in. Observations are the one-hot cells the Rust agents see
(``Box(0, 1, (obs_dim,), uint8)``), actions ``Discrete(|A|)``. An episode ends for all
agents together: ``truncations`` at the time limit (the observation is the real final
one), ``terminations`` otherwise (the server has already reset that copy, so the
observation returned is the next episode's first). Needs ``eclipse-zenoh``, ``numpy``,
``gymnasium`` and ``pettingzoo``.
"""

import json
import os
import queue
import random
import socket
import subprocess
import time

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from . import wire
from .agent import _zenoh, query_info
from .keys import Keys


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ClusterCommParallelEnv(ParallelEnv):
    """``env`` (``closedrooms``, ``bottleneck``, ``redbluedoors``, ``lbf``) with
    ``agents`` agents (the environment's default when ``None``); ``env_server`` is the
    binary (default: ``$CLUSTERCOMM_ENV_SERVER`` or ``env-server`` on the PATH)."""

    metadata = {"name": "clustercomm_v0", "render_modes": []}

    def __init__(self, env="closedrooms", agents=None, env_server=None, timeout=60.0):
        self._zenoh = _zenoh()
        self._env = env
        self._n = agents
        self._bin = env_server or os.environ.get("CLUSTERCOMM_ENV_SERVER", "env-server")
        self._timeout = timeout
        self._proc = None
        self._session = None
        self._runs = 0
        # The spaces need the run's sizes: start a server now (seed 0).
        self._start(0)
        n = self._info["agents"]
        self.possible_agents = [f"agent_{k}" for k in range(n)]
        self.agents = []
        sp = self._info["spaces"]
        self._obs_spaces = {
            a: spaces.Box(0, 1, (s["obs_dim"],), np.uint8)
            for a, s in zip(self.possible_agents, sp)
        }
        self._act_spaces = {
            a: spaces.Discrete(s["actions"]) for a, s in zip(self.possible_agents, sp)
        }

    def observation_space(self, agent):
        return self._obs_spaces[agent]

    def action_space(self, agent):
        return self._act_spaces[agent]

    # --- the server and the bus ------------------------------------------------------

    def _stop(self):
        if self._session is not None:
            for x in self._tokens + self._subs:
                x.undeclare()
            self._session.close()
            self._session = None
        if self._proc is not None:
            self._proc.kill()
            self._proc.wait()
            self._proc = None

    def _start(self, seed):
        self._stop()
        self._runs += 1
        run = f"pz{os.getpid()}-{self._runs}"
        endpoint = f"tcp/127.0.0.1:{_free_port()}"
        args = [self._bin, "serve", "--env", self._env, "--run", run, "--listen", endpoint,
                "--copies", "1", "--train-steps", str(1 << 31), "--eval-episodes", "0",
                "--seed", str(seed), "--step-deadline-ms", str(24 * 3600 * 1000)]
        if self._n is not None:
            args += ["--agents", str(self._n)]
        self._proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        z = self._zenoh
        conf = z.Config()
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        end = time.monotonic() + self._timeout
        while True:
            try:
                self._session = z.open(conf)
                break
            except Exception:
                if self._proc.poll() is not None or time.monotonic() > end:
                    raise RuntimeError(
                        "env-server did not start: " + self._proc.stderr.read().decode()[-2000:]
                    ) from None
                time.sleep(0.1)
        keys = Keys(run)
        self._info = query_info(self._session, keys, self._timeout)
        n = self._info["agents"]
        self._inbox = queue.Queue()
        block = z.CongestionControl.BLOCK
        self._acts = [
            self._session.declare_publisher(keys.act(k), congestion_control=block, express=True)
            for k in range(n)
        ]
        self._subs = [
            self._session.declare_subscriber(keys.obs(k), lambda s, k=k: self._inbox.put((k, s)))
            for k in range(n)
        ]
        self._tokens = [self._session.liveliness().declare_token(keys.alive_agent(k))
                        for k in range(n)]
        self._step = 0
        self._current = self._collect(0)
        self._fresh = True

    def _collect(self, step):
        """Every agent's ``Obs`` of ``step``."""
        n = self._info["agents"]
        got = {}
        end = time.monotonic() + self._timeout
        while len(got) < n:
            try:
                k, s = self._inbox.get(timeout=max(end - time.monotonic(), 0.01))
            except queue.Empty:
                raise TimeoutError(f"no observation of step {step} from the env server") from None
            _, o = wire.decode(s.payload.to_bytes(), expect="obs")
            if o["step"] == step:
                got[k] = o
        return [got[k] for k in range(n)]

    # --- the PettingZoo API ----------------------------------------------------------

    def _obs(self, o, final=False):
        cells = o["final_obs"] if final else o["obs"]
        return np.asarray(cells, dtype=np.uint8)

    def reset(self, seed=None, options=None):
        if seed is not None:
            self._start(seed)
        elif not self._fresh:
            self._start(random.randrange(1 << 31))
        self._fresh = True
        self.agents = list(self.possible_agents)
        obs = {a: self._obs(o) for a, o in zip(self.possible_agents, self._current)}
        return obs, {a: {} for a in self.agents}

    def step(self, actions):
        if not self.agents:
            raise RuntimeError("the episode is over: call reset()")
        for k, a in enumerate(self.possible_agents):
            act = int(actions.get(a, self._info["spaces"][k]["noop_action"]))
            self._acts[k].put(wire.encode("act", {"step": self._step, "actions": [act]}))
        self._step += 1
        self._fresh = False
        nxt = self._collect(self._step)
        self._current = nxt
        done, cut = nxt[0]["dones"][0], nxt[0]["truncated"][0]
        names = self.possible_agents
        obs = {a: self._obs(o, final=cut) for a, o in zip(names, nxt)}
        rewards = {a: float(o["rewards"][0]) for a, o in zip(names, nxt)}
        terminations = {a: bool(done and not cut) for a in names}
        truncations = {a: bool(cut) for a in names}
        infos = {a: {"success": bool(o["successes"][0])} for a, o in zip(names, nxt)}
        if done:
            self.agents = []
            # The server auto-reset the copy: what it sent starts the next episode.
            self._fresh = True
        return obs, rewards, terminations, truncations, infos

    def close(self):
        self._stop()
