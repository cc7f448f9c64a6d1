#!/usr/bin/env python3
"""Tables and a plot of open-team runs (agents joining and leaving), from their records.

    python3 scripts/open_team_tables.py LABEL=RECORDS [LABEL=RECORDS ...] [--control RECORDS] [--out DIR]

Each RECORDS is a `launcher experiment` output folder (or its compact records) whose
runs/*/*/seed-*/summary.json come from `launcher up --max-agents ... --join ... --leave ...`.
With --control RECORDS (runs of a fixed team, same env and budget), also prints that
team's training success in the same windows: what the curve does without the change.

Prints the Markdown tables of docs/SCALING.md's open-team section: per variant and change,
the env step the env server saw it at, its stalled lock-steps and slowest lock-step (from
summary.json "membership"), and the training success before, during and after it
(summary.json "faults"."cost"); means over the seeds. Writes open-team-success.svg into
DIR (default: the first RECORDS): the training success curve (curve.csv) of each variant,
averaged over its seeds, with the changes marked. Needs only the standard library.
"""

import argparse
import csv
import json
import math
import pathlib
import statistics
import sys


def mean(xs):
    xs = [x for x in xs if x is not None and not (isinstance(x, float) and math.isnan(x))]
    return statistics.fmean(xs) if xs else float("nan")


def load(root, open_team=True):
    """[(summary, curve rows)] of every (open-team) run under root/runs."""
    runs = []
    for path in sorted((root / "runs").glob("*/*/seed-*/summary.json")):
        s = json.loads(path.read_text())
        if open_team and not s.get("membership"):
            continue
        runs.append((s, curve(path.parent)))
    if not runs:
        sys.exit(f"no {'open-team ' if open_team else ''}runs (summary.json) under {root}")
    return runs


def control_table(variants, control):
    """The fixed team's training success, mean over its runs, in each change's windows:
    the mean of the curve's bins that overlap the window (a bin of width w centred on
    its env step x covers [x − w/2, x + w/2))."""
    def rate(a, b):
        per_run = []
        for _, c in control:
            w = (c[-1][0] - c[0][0]) / max(len(c) - 1, 1)
            per_run.append(mean([y for x, y in c if x + w / 2 > a and x - w / 2 < b]))
        return mean(per_run)

    out = ["| variant | change | fixed team's success in the same windows: before | during | after |",
           "|---|---|---:|---:|---:|"]
    for label, runs in variants.items():
        if runs[0][0]["comm"] != control[0][0]["comm"]:
            continue  # a control of another method says nothing about this one
        for i, c in enumerate(changes(runs)):
            ks = [s["faults"]["cost"][i] for s, _ in runs]
            f, t = mean([k["from"] for k in ks]), mean([k["to"] for k in ks])
            n = max(t - f, mean([s["env_steps"] for s, _ in runs]) / 20)
            out.append(f"| {label} | {c['what']} | {fmt(rate(f - n, f))} | {fmt(rate(f, t))} "
                       f"| {fmt(rate(t, t + n))} |")
    return "\n".join(out)


def curve(run):
    """[(env steps, success rate)] of a run's training: its compact curve.csv, or binned
    from episodes.csv (one row per episode, `step` in lock-steps) into 100 bins."""
    cpath = run / "curve.csv"
    if cpath.exists():
        with cpath.open() as f:
            return [(int(r["env_steps"]), float(r["success_rate"])) for r in csv.DictReader(f)]
    epath = run / "episodes.csv"
    if not epath.exists():
        return []
    copies = json.loads((run / "config.json").read_text())["copies"]
    with epath.open() as f:
        eps = [(int(r["step"]) * copies, int(r["success"])) for r in csv.DictReader(f) if r["phase"] == "train"]
    if not eps:
        return []
    width = max(e[0] for e in eps) / 100 or 1
    bins = {}
    for x, ok in eps:
        bins.setdefault(min(int(x / width), 99), []).append(ok)
    return [(int((b + 1) * width), mean(v)) for b, v in sorted(bins.items())]


def fmt(x, digits=2):
    return "–" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def changes(runs):
    """Per change index: the averaged figures over the runs."""
    n = min(len(s["membership"]["changes"]) for s, _ in runs)
    out = []
    for i in range(n):
        cs = [s["membership"]["changes"][i] for s, _ in runs]
        costs = [s["faults"]["cost"][i] for s, _ in runs]
        out.append({
            "what": f"{'join' if cs[0]['joined'] else 'leave'} agent {cs[0]['agent']}",
            "seen": mean([c["env_steps"] for c in cs]),
            "stalled": mean([c["stalled_lock_steps"] for c in cs]),
            "slowest": mean([c["slowest_lock_step_ms"] for c in cs]),
            "before": mean([c["before"][1] for c in costs]),
            "during": mean([c["during"][1] for c in costs]),
            "after": mean([c["after"][1] for c in costs]),
            "window": mean([c["to"] - c["from"] for c in costs]),
        })
    return out


def tables(variants):
    out = ["| variant | seeds | change | seen at env step | stalled lock-steps | slowest lock-step ms "
           "| success before | during | after | eval success (final team) |",
           "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    for label, runs in variants.items():
        ev = mean([s["eval"]["success_rate"] for s, _ in runs if s.get("eval")])
        for c in changes(runs):
            out.append(f"| {label} | {len(runs)} | {c['what']} | {c['seen']:,.0f} | {fmt(c['stalled'], 1)} "
                       f"| {fmt(c['slowest'], 0)} | {fmt(c['before'])} | {fmt(c['during'])} "
                       f"| {fmt(c['after'])} | {fmt(ev, 3)} |")
    out.append("")
    out.append("| variant | seed | join seen at | stalled | success before / during / after the join "
               "| leave seen at | stalled | before / during / after the leave |")
    out.append("|---|---:|---:|---:|---|---:|---:|---|")
    for label, runs in variants.items():
        for s, _ in runs:
            cs, cost = s["membership"]["changes"], s["faults"]["cost"]
            cells = []
            for c, k in zip(cs, cost):
                bda = " / ".join(fmt(k[w][1]) for w in ("before", "during", "after"))
                cells += [f"{c['env_steps']:,}", str(c["stalled_lock_steps"]), bda]
            out.append(f"| {label} | {s['seed']} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def svg_curves(path, variants, control=None):
    """Training success against env steps, one line per variant (and the fixed team's,
    dashed, given `control`), changes as dashed lines."""
    w, h, left, right, top, bottom = 780, 400, 70, 230, 40, 50
    series = {}
    marks = []
    for label, runs in variants.items():
        bins = {}
        for _, curve in runs:
            for x, y in curve:
                bins.setdefault(x, []).append(y)
        series[label] = sorted((x, mean(ys)) for x, ys in bins.items())
        for c in changes(runs):
            marks.append((c["seen"], c["what"]))
    if control:
        bins = {}
        for _, curve in control:
            for x, y in curve:
                bins.setdefault(x, []).append(y)
        series[f"{control[0][0]['comm']}, fixed team of 2 (control)"] = sorted((x, mean(ys)) for x, ys in bins.items())
    xmax = max(x for pts in series.values() for x, _ in pts)
    tx = lambda x: left + x / xmax * (w - left - right)
    ty = lambda y: h - bottom - y * (h - top - bottom)
    colors = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd"]
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="12">',
             f'<rect width="{w}" height="{h}" fill="white"/>',
             f'<text x="{w / 2}" y="20" text-anchor="middle" font-size="14">Training success of an open team (mean over seeds)</text>',
             f'<line x1="{left}" y1="{h - bottom}" x2="{w - right}" y2="{h - bottom}" stroke="black"/>',
             f'<line x1="{left}" y1="{top}" x2="{left}" y2="{h - bottom}" stroke="black"/>',
             f'<text x="{(left + w - right) / 2}" y="{h - 12}" text-anchor="middle">training env steps</text>',
             f'<text x="16" y="{h / 2}" text-anchor="middle" transform="rotate(-90 16 {h / 2})">success rate</text>']
    for i in range(5):
        t = i / 4
        parts.append(f'<text x="{left - 6}" y="{ty(t) + 4:.1f}" text-anchor="end">{t:.2f}</text>')
        parts.append(f'<line x1="{left}" y1="{ty(t):.1f}" x2="{w - right}" y2="{ty(t):.1f}" stroke="#ddd"/>')
        x = xmax * i / 4
        parts.append(f'<text x="{tx(x):.1f}" y="{h - bottom + 16}" text-anchor="middle">{x / 1000:,.0f}k</text>')
    seen = {}
    for x, what in marks:
        seen.setdefault(what, []).append(x)
    for what, xs in seen.items():
        x = mean(xs)
        parts.append(f'<line x1="{tx(x):.1f}" y1="{top}" x2="{tx(x):.1f}" y2="{h - bottom}" stroke="#666" stroke-dasharray="4 3"/>')
        parts.append(f'<text x="{tx(x) + 4:.1f}" y="{top + 12}" fill="#444">{what}</text>')
    for i, (label, pts) in enumerate(series.items()):
        c = colors[i % len(colors)]
        d = " ".join(f"{tx(x):.1f},{ty(y):.1f}" for x, y in pts)
        dash = ' stroke-dasharray="6 3"' if "control" in label else ""
        parts.append(f'<polyline points="{d}" fill="none" stroke="{c}" stroke-width="2"{dash}/>')
        parts.append(f'<text x="{w - right + 10}" y="{top + 18 * i + 10}" fill="{c}">{label}</text>')
    parts.append("</svg>")
    path.write_text("\n".join(parts) + "\n")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("variants", nargs="+", help="LABEL=RECORDS")
    ap.add_argument("--out", type=pathlib.Path)
    ap.add_argument("--control", type=pathlib.Path, help="records of a fixed team")
    a = ap.parse_args()
    variants = {}
    for v in a.variants:
        label, sep, root = v.partition("=")
        if not sep:
            sys.exit(f"{v!r}: expected LABEL=RECORDS, e.g. fresh=docs/results/open-team/fresh")
        variants[label] = load(pathlib.Path(root))
    print(tables(variants))
    control = load(a.control, open_team=False) if a.control else None
    if control:
        print()
        print(control_table(variants, control))
    out = a.out or pathlib.Path(a.variants[0].partition("=")[2])
    out.mkdir(parents=True, exist_ok=True)
    svg_curves(out / "open-team-success.svg", variants, control)


if __name__ == "__main__":
    main()
