#!/usr/bin/env python3
"""Tables and plots of a team-size grid, from its runs' summary.json files.

    python3 scripts/scaling_tables.py RECORDS [--out DIR]

RECORDS is a `launcher experiment` output folder (or its compact records) holding
runs/<env>[-N]/<comm>/seed-<s>/summary.json for one environment at several team sizes.
Prints the Markdown tables of docs/SCALING.md and writes scaling-<figure>.svg into DIR
(default: RECORDS). Every number is an average over the seeds of fields each run
recorded: eval{mean_reward, success_rate}, env_steps_per_sec, lockstep_us_p50/p99,
env_server{cpu_us_per_lock_step, peak_rss_mb} and, per agent in bandwidth,
msg/latent_bits_per_env_step, act_bytes_per_step, cpu_us_per_lock_step, peak_rss_mb.
Needs only the standard library.
"""

import argparse
import json
import math
import pathlib
import statistics
import sys

COMMS = [("none", "NoComm"), ("latent", "LatentComm"), ("cluster", "ClusterComm")]
# Bytes of one agent's observation per env copy on the obs topic: 5 x 5 x 11 one-hot cells,
# one byte each, plus the copy's reward (f32) and three flags (the `Obs` payload).
OBS_BYTES_PER_COPY = 5 * 5 * 11 + 4 + 3


def mean(xs):
    xs = [x for x in xs if x is not None and not math.isnan(x)]
    return statistics.fmean(xs) if xs else float("nan")


def std(xs):
    xs = [x for x in xs if x is not None]
    return statistics.stdev(xs) if len(xs) > 1 else float("nan")


def load(root):
    """{(agents, comm): [summary, ...]} of every run under root/runs."""
    cells = {}
    for path in sorted((root / "runs").glob("*/*/seed-*/summary.json")):
        s = json.loads(path.read_text())
        cells.setdefault((s["agents"], s["comm"]), []).append(s)
    if not cells:
        sys.exit(f"no runs/*/*/seed-*/summary.json under {root}")
    return cells


def figures(runs):
    """The averaged figures of one cell."""
    def agents(key):
        return [mean(a.get(key) for a in s["bandwidth"]["agents"]) for s in runs]

    n = runs[0]["agents"]
    sent_msg = mean(agents("msg_bits_per_env_step"))
    sent_latent = mean(agents("latent_bits_per_env_step"))
    copies = runs[0]["bandwidth"]["copies"]
    return {
        "seeds": len(runs),
        "reward": mean(s["eval"]["mean_reward"] for s in runs),
        "reward_std": std([s["eval"]["mean_reward"] for s in runs]),
        "success": mean(s["eval"]["success_rate"] for s in runs),
        "steps_per_sec": mean(s["env_steps_per_sec"] for s in runs),
        "p50": mean(s["lockstep_us_p50"] for s in runs),
        "p99": mean(s["lockstep_us_p99"] for s in runs),
        "env_cpu": mean(s["env_server"]["cpu_us_per_lock_step"] for s in runs),
        "agent_cpu": mean(agents("cpu_us_per_lock_step")),
        "env_rss": max(s["env_server"]["peak_rss_mb"] for s in runs),
        "agent_rss": max(max(a["peak_rss_mb"] for a in s["bandwidth"]["agents"]) for s in runs),
        # Bits per agent per env step: sent on each topic, and received from the n - 1
        # others (every agent hears every other); the observation in and the action out.
        "msg_sent": sent_msg,
        "latent_sent": sent_latent,
        "received": (n - 1) * (sent_msg + sent_latent),
        "obs_in": OBS_BYTES_PER_COPY * 8,
        "act_out": mean(mean(a["act_bytes_per_step"] for a in s["bandwidth"]["agents"]) for s in runs)
        * 8
        / copies,
    }


def fmt(x, digits=0):
    return "–" if x is None or math.isnan(x) else f"{x:,.{digits}f}"


def rows(cells):
    """(team size, method name, figures) of every cell, by team size then method."""
    for n in sorted({n for n, _ in cells}):
        for comm, name in COMMS:
            if (n, comm) in cells:
                yield n, name, figures(cells[(n, comm)])


def tables(cells):
    out = ["| agents | method | seeds | eval reward | eval success | training env steps/s "
           "| lock-step p50 / p99 µs | CPU µs per lock-step env server; each agent "
           "| peak RSS MB env server; agent |",
           "|---:|---|---:|---|---:|---:|---|---|---|"]
    for n, name, f in rows(cells):
        out.append(
            f"| {n} | {name} | {f['seeds']} | {f['reward']:.3f} ± {fmt(f['reward_std'], 3)} "
            f"| {f['success']:.3f} | {fmt(f['steps_per_sec'])} | {fmt(f['p50'])} / {fmt(f['p99'])} "
            f"| {fmt(f['env_cpu'])}; {fmt(f['agent_cpu'])} | {f['env_rss']:.0f}; {f['agent_rss']:.0f} |"
        )
    out += ["",
            "| agents | method | sent, discrete topic | sent, latent topic | received from the others "
            "| observation in | action out |",
            "|---:|---|---:|---:|---:|---:|---:|"]
    for n, name, f in rows(cells):
        out.append(
            f"| {n} | {name} | {fmt(f['msg_sent'], 1)} | {fmt(f['latent_sent'], 1)} "
            f"| {fmt(f['received'], 1)} | {fmt(f['obs_in'])} | {fmt(f['act_out'], 1)} |"
        )
    return "\n".join(out)


def svg_plot(path, title, ylabel, series, log_y=False):
    """A line chart of {label: [(x, y), ...]} with x the team size, as SVG."""
    w, h, left, right, top, bottom = 640, 400, 80, 160, 40, 50
    xs = sorted({x for pts in series.values() for x, _ in pts})
    ys = [y for pts in series.values() for _, y in pts if y > 0 or not log_y]
    if not xs or not ys:
        return
    tx = lambda x: left + (math.log2(x) - math.log2(xs[0])) / max(math.log2(xs[-1] / xs[0]), 1e-9) * (w - left - right)
    lo, hi = (min(ys), max(ys))
    if log_y:
        lo, hi = math.log10(lo), math.log10(hi)
        hi = max(hi, lo + 1e-9)
        ty = lambda y: h - bottom - (math.log10(y) - lo) / (hi - lo) * (h - top - bottom)
    else:
        lo = min(lo, 0.0)
        hi = max(hi, lo + 1e-9)
        ty = lambda y: h - bottom - (y - lo) / (hi - lo) * (h - top - bottom)
    colors = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd"]
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="12">',
             f'<rect width="{w}" height="{h}" fill="white"/>',
             f'<text x="{w / 2}" y="20" text-anchor="middle" font-size="14">{title}</text>',
             f'<line x1="{left}" y1="{h - bottom}" x2="{w - right}" y2="{h - bottom}" stroke="black"/>',
             f'<line x1="{left}" y1="{top}" x2="{left}" y2="{h - bottom}" stroke="black"/>',
             f'<text x="{(left + w - right) / 2}" y="{h - 12}" text-anchor="middle">agents (processes)</text>',
             f'<text x="16" y="{h / 2}" text-anchor="middle" transform="rotate(-90 16 {h / 2})">{ylabel}</text>']
    for x in xs:
        parts.append(f'<text x="{tx(x):.1f}" y="{h - bottom + 16}" text-anchor="middle">{x}</text>')
    if log_y:
        ticks = [m * 10 ** k for k in range(math.floor(lo), math.ceil(hi) + 1) for m in (1, 2, 5)]
        ticks = [t for t in ticks if lo - 1e-9 <= math.log10(t) <= hi + 1e-9]
        if len(ticks) < 2:
            ticks = sorted({10 ** lo, 10 ** hi} | set(ticks))
    else:
        ticks = [lo + (hi - lo) * i / 4 for i in range(5)]
    for t in ticks:
        label = f"{t:,.0f}" if abs(t) >= 10 or t == 0 else f"{t:.2g}"
        parts.append(f'<text x="{left - 6}" y="{ty(t) + 4:.1f}" text-anchor="end">{label}</text>')
        parts.append(f'<line x1="{left}" y1="{ty(t):.1f}" x2="{w - right}" y2="{ty(t):.1f}" stroke="#ddd"/>')
    for i, (label, pts) in enumerate(series.items()):
        pts = [(x, y) for x, y in sorted(pts) if y > 0 or not log_y]
        c = colors[i % len(colors)]
        d = " ".join(f"{tx(x):.1f},{ty(y):.1f}" for x, y in pts)
        parts.append(f'<polyline points="{d}" fill="none" stroke="{c}" stroke-width="2"/>')
        for x, y in pts:
            parts.append(f'<circle cx="{tx(x):.1f}" cy="{ty(y):.1f}" r="3" fill="{c}"/>')
        parts.append(f'<text x="{w - right + 10}" y="{top + 18 * i + 10}" fill="{c}">{label}</text>')
    parts.append("</svg>")
    path.write_text("\n".join(parts) + "\n")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("records", type=pathlib.Path)
    ap.add_argument("--out", type=pathlib.Path)
    a = ap.parse_args()
    cells = load(a.records)
    out = a.out or a.records
    out.mkdir(parents=True, exist_ok=True)
    print(tables(cells))
    def by(key, skip=()):
        series = {}
        for n, name, f in rows(cells):
            if name not in skip:
                series.setdefault(name, []).append((n, f[key]))
        return series

    svg_plot(out / "scaling-lockstep.svg", "Lock-step latency p50 (training)", "µs", by("p50"), log_y=True)
    svg_plot(out / "scaling-throughput.svg", "Training throughput", "env steps/s", by("steps_per_sec"), log_y=True)
    svg_plot(out / "scaling-cpu.svg", "CPU per agent per lock-step", "µs", by("agent_cpu"), log_y=True)
    svg_plot(out / "scaling-received.svg", "Message bits received per agent per env step", "bits",
             by("received", skip=("NoComm",)), log_y=True)
    svg_plot(out / "scaling-reward.svg", "Evaluation reward", "mean reward", by("reward"))


if __name__ == "__main__":
    main()
