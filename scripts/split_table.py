#!/usr/bin/env python3
"""The table of docs/SCALING.md's "Split over hosts behind a router", from its records.

    python3 scripts/split_table.py [RECORDS]

RECORDS (default docs/results/split) holds one-host-N/ (a `launcher up` run's
summary.json) and two-hosts-N/ (a `deploy/netns.sh split` run's env-stats.json,
router-cpu.json and agent-*/counters.json) for each team size N. Prints training env
steps per second, lock-step p50/p99 and the CPU per lock-step of the env server, each
agent (mean) and the router, as recorded. Needs only the standard library.
"""

import json
import pathlib
import sys


def main():
    root = pathlib.Path(sys.argv[1] if len(sys.argv) > 1 else "docs/results/split")
    sizes = sorted(int(p.name.rsplit("-", 1)[1]) for p in root.glob("one-host-*"))
    if not sizes:
        sys.exit(f"no one-host-N folders under {root}")
    print("| agents | topology | training env steps/s | lock-step p50 / p99 µs "
          "| CPU µs per lock-step: env server; each agent; router | binaries |")
    print("|---:|---|---:|---|---|---|")
    for n in sizes:
        s = json.loads((root / f"one-host-{n}" / "summary.json").read_text())
        agents = s["bandwidth"]["agents"]
        agent_cpu = sum(a["cpu_us_per_lock_step"] for a in agents) / len(agents)
        print(f"| {n} | one host, peers | {s['env_steps_per_sec']:,.0f} "
              f"| {s['lockstep_us_p50']:,.0f} / {s['lockstep_us_p99']:,.0f} "
              f"| {s['env_server']['cpu_us_per_lock_step']:,.0f}; {agent_cpu:,.0f}; – "
              f"| {s['build']['commit'][:7]} |")
        split = root / f"two-hosts-{n}"
        r = json.loads((split / "env-stats.json").read_text())
        steps = r["steps"]
        counters = [json.loads(p.read_text()) for p in sorted(split.glob("agent-*/counters.json"))]
        agent_cpu = sum(c["cpu_seconds"] for c in counters) / len(counters) * 1e6 / steps
        router = json.loads((split / "router-cpu.json").read_text())["router_cpu_seconds"]
        print(f"| {n} | 2 hosts behind a router | {r['train_env_steps'] / r['train_seconds']:,.0f} "
              f"| {r['lockstep']['p50_us']:,.0f} / {r['lockstep']['p99_us']:,.0f} "
              f"| {r['cpu_seconds'] * 1e6 / steps:,.0f}; {agent_cpu:,.0f}; {router * 1e6 / steps:,.0f} "
              f"| {r['build']['commit'][:7]} |")


if __name__ == "__main__":
    main()
