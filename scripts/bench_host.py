"""The PettingZoo host's env steps/s against the same env stepped in-process, no bus.

For each environment and copy count B it steps B copies in this process with uniform
random actions (``env.step`` and the resets, nothing else), then runs ``launcher up --env
pettingzoo:... --comm random --copies B`` (Rust agents that act at random: the bus and
the host without learning) and reads the host's ``env-stats.json``: env steps/s while
training and where the host's time went (waiting for actions, stepping the envs,
encoding and publishing observations). Prints a Markdown table.

Usage: python scripts/bench_host.py LAUNCHER [--seconds S] [--out DIR]
"""

import argparse
import importlib
import json
import os
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)

ENVS = [
    ("whisper:Whisper", {}),
    ("mpe2.simple_speaker_listener_v4:parallel_env", {"continuous_actions": False}),
]


def in_process(target, kwargs, copies, seconds):
    module, attr = target.split(":")
    factory = getattr(importlib.import_module(module), attr)
    envs = [factory(**kwargs) for _ in range(copies)]
    rng = np.random.default_rng(0)
    for c, e in enumerate(envs):
        e.reset(seed=c)
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        for e in envs:
            acts = {a: int(rng.integers(e.action_space(a).n)) for a in e.agents}
            _, _, term, trunc, _ = e.step(acts)
            if not e.agents or all(term.get(a) or trunc.get(a) for a in acts):
                e.reset()
        steps += copies
    return steps / (time.perf_counter() - t0)


def over_bus(launcher, target, kwargs, copies, steps, out):
    run = os.path.join(out, f"{target.split(':')[0]}-{copies}")
    cmd = [launcher, "up", "--env", f"pettingzoo:{target}", "--comm", "random",
           "--copies", str(copies), "--steps", str(steps), "--eval-episodes", "0",
           "--run-dir", run, "--overwrite", "--quiet"]
    if kwargs:
        cmd += ["--env-kwargs", json.dumps(kwargs)]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    with open(os.path.join(run, "env-stats.json")) as f:
        s = json.load(f)
    return s["train_env_steps"] / s["train_seconds"], s["host_seconds"], s["train_seconds"]


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("launcher")
    p.add_argument("--seconds", type=float, default=5.0, help="in-process time per cell")
    p.add_argument("--out", default="/tmp/bench-host")
    a = p.parse_args()
    sys.path.insert(0, os.path.join(ROOT, "python", "examples"))
    os.environ["PYTHONPATH"] = os.pathsep.join(
        [os.path.join(ROOT, "python", "examples"), os.environ.get("PYTHONPATH", "")]
    )
    print("| env | copies | in-process env steps/s | host env steps/s | host/in-process | "
          "host time: wait / env / publish |")
    print("|---|---:|---:|---:|---:|---|")
    for target, kwargs in ENVS:
        for copies in (1, 64):
            alone = in_process(target, kwargs, copies, a.seconds)
            # About ten seconds over the bus at the in-process rate's tenth.
            steps = max(copies * 200, int(alone * 1.0) // copies * copies)
            rate, spent, total = over_bus(a.launcher, target, kwargs, copies, steps, a.out)
            split = " / ".join(f"{100 * spent[k] / total:.0f} %" for k in ("wait", "env", "publish"))
            name = target.split(":")[0].split(".")[-1]
            print(f"| {name} | {copies} | {alone:,.0f} | {rate:,.0f} | {rate / alone:.2f} | {split} |",
                  flush=True)


if __name__ == "__main__":
    main()
