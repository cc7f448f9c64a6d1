"""Key expressions of a run: everything lives under ``cc/<run>/``."""

import re

_RUN = re.compile(r"[A-Za-z0-9_-]{1,64}")


class Keys:
    """The keys of run ``run`` (letters, digits, ``_`` and ``-``; 1 to 64 characters)."""

    def __init__(self, run: str):
        if not _RUN.fullmatch(run):
            raise ValueError(f"bad run id {run!r}: use 1-64 letters, digits, '_' or '-'")
        self.root = f"cc/{run}"

    def obs(self, k: int) -> str:
        return f"{self.root}/obs/{k}"

    def act(self, k: int) -> str:
        return f"{self.root}/act/{k}"

    def msg(self, k: int) -> str:
        return f"{self.root}/msg/{k}"

    def latent(self, k: int) -> str:
        return f"{self.root}/latent/{k}"

    def centroids(self, k: int) -> str:
        return f"{self.root}/centroids/{k}"

    def status(self, k: int) -> str:
        return f"{self.root}/status/{k}"

    def episodes(self) -> str:
        return f"{self.root}/stats/episodes"

    def env_counters(self) -> str:
        return f"{self.root}/stats/env"

    def train_stats(self, k: int) -> str:
        return f"{self.root}/stats/train/{k}"

    def info(self) -> str:
        return f"{self.root}/info"

    def control(self) -> str:
        return f"{self.root}/control"

    def alive_env(self) -> str:
        return f"{self.root}/alive/env"

    def alive_agent(self, k: int) -> str:
        return f"{self.root}/alive/agent/{k}"

    def alive_launcher(self) -> str:
        return f"{self.root}/alive/launcher"

    def all(self, topic: str) -> str:
        return f"{self.root}/{topic}/*"
