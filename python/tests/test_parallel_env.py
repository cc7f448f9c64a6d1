"""PettingZoo's own ``parallel_api_test`` on ``ClusterCommParallelEnv`` over a real
``env-server`` (``$CLUSTERCOMM_ENV_SERVER``), then a seeded episode played twice gives the
same observations. Needs eclipse-zenoh and pettingzoo; tests/tests/mixed_team.rs runs it.
"""

import os
import sys

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from pettingzoo.test import parallel_api_test  # noqa: E402

from clustercomm.parallel_env import ClusterCommParallelEnv  # noqa: E402


def play(env, seed, actions):
    obs, _ = env.reset(seed=seed)
    seen = [np.concatenate([obs[a] for a in env.possible_agents])]
    for act in actions:
        if not env.agents:
            break
        obs, *_ = env.step({a: act for a in env.agents})
        seen.append(np.concatenate([obs[a] for a in env.possible_agents]))
    return np.stack(seen)


def main():
    for name in ["closedrooms", "lbf"]:
        env = ClusterCommParallelEnv(name)
        parallel_api_test(env, num_cycles=300)
        moves = [1, 2, 3, 4, 2, 1, 3, 0] * 4
        a, b = play(env, 7, moves), play(env, 7, moves)
        assert (a == b).all(), f"{name}: a seeded episode played twice differs"
        if name == "lbf":
            c = play(env, 8, moves)
            assert a.shape != c.shape or (a != c).any(), "another seed, the same episode"
        env.close()
        print(f"{name}: parallel_api_test passed, seeded replay equal ({len(a)} observations)")


if __name__ == "__main__":
    main()
