import numpy as np
from gymnasium.spaces import Box, Discrete
from pettingzoo import ParallelEnv


class Whisper(ParallelEnv):  # the speaker sees a secret, the listener must name it
    metadata, possible_agents = {"name": "whisper_v0"}, ["speaker", "listener"]

    def __init__(self, secrets=2):
        self.n, self.rng = secrets, np.random.default_rng()
        self.spaces = {"speaker": (Box(0, 1, (secrets,)), Discrete(1)),
                       "listener": (Box(0, 1, (1,)), Discrete(secrets))}
        self.seen = lambda: {"speaker": np.eye(secrets)[self.secret],
                             "listener": np.full(1, self.t)}

    def observation_space(self, agent):
        return self.spaces[agent][0]

    def action_space(self, agent):
        return self.spaces[agent][1]

    def reset(self, seed=None, options=None):
        self.rng = self.rng if seed is None else np.random.default_rng(seed)
        self.agents, self.secret, self.t = list(self.possible_agents), self.rng.integers(self.n), 0
        return self.seen(), {a: {} for a in self.agents}

    def step(self, actions):  # messages arrive a step later: the listener answers at step 1
        self.t, right = self.t + 1, bool(self.t == 1 and actions["listener"] == self.secret)
        self.agents, of = self.agents * (self.t < 2), lambda v: dict.fromkeys(self.spaces, v)
        return self.seen(), of(float(right)), of(self.t == 2), of(False), of({"success": right})
