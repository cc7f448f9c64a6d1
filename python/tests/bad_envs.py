"""Environments the PettingZoo host must refuse, or that fail mid-run (test fixtures)."""
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv


class Base(ParallelEnv):
    metadata = {"name": "fixture_v0"}
    possible_agents = ["a", "b"]

    def __init__(self, raise_at=0):
        self.raise_at, self.t = raise_at, 0

    def observation_space(self, agent):
        return spaces.Box(0, 1, (3,), np.float32)

    def action_space(self, agent):
        return spaces.Discrete(2)

    def reset(self, seed=None, options=None):
        self.agents = list(self.possible_agents)
        return {a: np.zeros(3, np.float32) for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions):
        self.t += 1
        if self.raise_at and self.t >= self.raise_at:
            raise RuntimeError(f"fixture failure at step {self.t}")
        obs = {a: np.ones(3, np.float32) for a in self.agents}
        zero = {a: 0.0 for a in self.agents}
        no = {a: False for a in self.agents}
        return obs, zero, no, no, {a: {} for a in self.agents}


class Continuous(Base):
    def action_space(self, agent):
        return spaces.Box(-1, 1, (2,), np.float32)


class DictObs(Base):
    def observation_space(self, agent):
        return spaces.Dict({"x": spaces.Box(0, 1, (3,), np.float32)})


class Stranger(Base):
    """Its step answers for an agent that is not in possible_agents."""

    def step(self, actions):
        obs, r, t, tr, i = super().step(actions)
        obs["c"] = np.zeros(3, np.float32)
        return obs, r, t, tr, i


class WrongLength(Base):
    def reset(self, seed=None, options=None):
        obs, infos = super().reset(seed=seed)
        obs["b"] = np.zeros(5, np.float32)
        return obs, infos


class Grid(Base):
    """A 2 × 3 × 3 Box: served flattened, 18 values."""

    def observation_space(self, agent):
        return spaces.Box(0, 1, (2, 3, 3), np.float32)


def raises(at=3):
    return Base(raise_at=at)
