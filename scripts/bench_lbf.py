#!/usr/bin/env python3
"""Speed of lbforaging's cooperative 8x8 foraging env under random actions, one core.

Steps `Foraging-2s-8x8-2p-2f-coop-v3` (2 agents, 2 food, sight 2, cooperative) with
uniformly random actions for a few seconds, resetting finished episodes, and prints
one JSON object with `env_steps_per_sec`. The raw environment is stepped (gymnasium's
checker and order-enforcing wrappers are bypassed) and the actions are drawn before the
clock starts, so the figure is lbforaging's own cost. The episode limit is set to 128
steps to match ClusterComm's LBF (the registered default is 50).

Used by scripts/bench-lbf.sh; run it with the Python of a venv holding lbforaging 2.0.0.
"""

import argparse
import importlib.metadata
import json
import os
import time

# One core: keep numpy's thread pools (if any) to one thread.
for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import gymnasium as gym  # noqa: E402
import lbforaging  # noqa: E402,F401  (registers the Foraging-* ids)
import numpy as np  # noqa: E402


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=3.0, help="wall-clock seconds to step")
    p.add_argument("--env-id", default="Foraging-2s-8x8-2p-2f-coop-v3", help="gymnasium id")
    p.add_argument("--max-steps", type=int, default=128, help="episode length limit")
    p.add_argument("--seed", type=int, default=0, help="seed of env and actions")
    args = p.parse_args()

    if hasattr(os, "sched_setaffinity"):
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[0]})

    env = gym.make(args.env_id).unwrapped
    env._max_episode_steps = args.max_steps
    n_agents = env.n_agents
    rng = np.random.default_rng(args.seed)
    actions = [tuple(int(x) for x in row) for row in rng.integers(0, 6, size=(1 << 16, n_agents))]
    env.reset(seed=args.seed)

    steps = episodes = 0
    start = time.perf_counter()
    while True:
        for _ in range(256):
            _, _, done, truncated, _ = env.step(actions[steps & 0xFFFF])
            steps += 1
            if done or truncated:
                env.reset()
                episodes += 1
        elapsed = time.perf_counter() - start
        if elapsed >= args.seconds:
            break

    print(json.dumps({
        "env": args.env_id,
        "lbforaging": importlib.metadata.version("lbforaging"),
        "copies": 1,
        "seconds": round(elapsed, 3),
        "episodes": episodes,
        "env_steps_per_sec": steps / elapsed,
    }))


if __name__ == "__main__":
    main()
