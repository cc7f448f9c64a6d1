"""A Python agent that takes a seat in a running ClusterComm team.

It joins run ``run`` as agent ``agent_id`` like a Rust agent does: it asks the env server
for the run's description, subscribes to its own observations and the control topic,
declares its liveliness token last, and at every lock-step publishes its actions (from
``policy``) and, in a discrete-message run, one cluster index per copy (from ``speak``). It
leaves with a ``Leaving`` status when the env server ends the run. Needs ``eclipse-zenoh``
1.10.2 (``pip install './python[bus]'``).

Command line::

    python -m clustercomm.agent --run RUN --id K --connect tcp/127.0.0.1:7447 [--seed S]

acts uniformly at random and sends index 0. From code, pass your own callbacks, for
example a PyTorch policy::

    run_agent("my-run", 1, "tcp/127.0.0.1:7447",
              policy=lambda obs, info: my_policy(obs["obs"], info["copies"]))
"""

import argparse
import json
import queue
import random
import sys
import time

from . import wire
from .keys import Keys


def _zenoh():
    try:
        import zenoh
    except ImportError:
        sys.exit("the Python agent needs eclipse-zenoh 1.10.2: pip install './python[bus]'")
    return zenoh


def query_info(session, keys, timeout=60.0):
    """The run's ``RunInfo`` from its env server, asking every half second."""
    end = time.monotonic() + timeout
    while True:
        for reply in session.get(keys.info(), timeout=0.5):
            if reply.ok is not None:
                return wire.decode(reply.ok.payload.to_bytes(), expect="run_info")[1]
        if time.monotonic() > end:
            raise TimeoutError(
                f"no env server answered on {keys.info()} within {timeout} s: is "
                f"`env-server serve --run ...` running and reachable?"
            )
        time.sleep(0.2)


def random_policy(seed, agent_id=0):
    """Uniform random actions of agent ``agent_id``, one per copy."""
    rng = random.Random(seed)
    return lambda obs, info: [
        rng.randrange(info["spaces"][agent_id]["actions"]) for _ in obs["dones"]
    ]


def run_agent(run, agent_id, connect, policy=None, speak=None, seed=0, join_timeout=60.0):
    """Plays agent ``agent_id`` of ``run`` until the env server ends the run.

    ``policy(obs, info)`` returns one action per copy (``obs`` a decoded ``Obs``, ``info``
    the ``RunInfo``); ``speak(obs, info)`` one cluster index per copy below K (default:
    all 0). Returns ``{"steps": lock-steps acted, "eval_steps": ..., "info": RunInfo}``.
    """
    zenoh = _zenoh()
    keys = Keys(run)
    conf = zenoh.Config()
    conf.insert_json5("connect/endpoints", json.dumps([connect]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    policy = policy or random_policy(seed, agent_id)
    inbox = queue.Queue()
    with zenoh.open(conf) as z:
        info = query_info(z, keys, join_timeout)
        if agent_id >= info["agents"]:
            raise ValueError(f"agent {agent_id} is out of range: the run has {info['agents']}")
        copies, discrete = info["copies"], info["comm"] in ("cluster", "cluster-spherical")
        speak = speak or (lambda obs, info: [0] * copies)
        block = zenoh.CongestionControl.BLOCK
        act = z.declare_publisher(keys.act(agent_id), congestion_control=block, express=True)
        msg = z.declare_publisher(keys.msg(agent_id), congestion_control=block, express=True)
        status = z.declare_publisher(keys.status(agent_id))
        subs = [
            z.declare_subscriber(keys.obs(agent_id), lambda s: inbox.put(("obs", s))),
            z.declare_subscriber(keys.control(), lambda s: inbox.put(("control", s))),
        ]
        token = z.liveliness().declare_token(keys.alive_agent(agent_id))
        steps = eval_steps = 0
        while True:
            what, sample = inbox.get()
            data = sample.payload.to_bytes()
            try:
                kind, p = wire.decode(data, expect="obs" if what == "obs" else "control")
            except wire.WireError as e:
                print(f"agent {agent_id}: dropped a bad payload on {sample.key_expr}: {e}",
                      file=sys.stderr)
                continue
            if kind == "control":
                break
            actions = policy(p, info)
            act.put(wire.encode("act", {"step": p["step"], "actions": list(actions)}))
            if discrete:
                msg.put(wire.encode("msg", {"step": p["step"], "indices": list(speak(p, info))}))
            steps += 1
            eval_steps += p["phase"] == "Eval"
        status.put(wire.encode("status", {"agent": agent_id, "state": "Leaving", "step": 0}))
        token.undeclare()
        for s in subs:
            s.undeclare()
    return {"steps": steps, "eval_steps": eval_steps, "info": info}


def main(argv=None):
    ap = argparse.ArgumentParser(description="A random Python agent in a ClusterComm team")
    ap.add_argument("--run", required=True, help="the run id (every key under cc/<run>/)")
    ap.add_argument("--id", type=int, required=True, help="this agent's id")
    ap.add_argument("--connect", required=True, help="a zenoh endpoint of the run")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--join-timeout-s", type=float, default=60.0)
    a = ap.parse_args(argv)
    out = run_agent(a.run, a.id, a.connect, seed=a.seed, join_timeout=a.join_timeout_s)
    print(json.dumps({"steps": out["steps"], "eval_steps": out["eval_steps"]}))


if __name__ == "__main__":
    main()
