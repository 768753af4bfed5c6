#!/usr/bin/env python3
"""Plots scripts/bench-scale.sh's results: recall@10 against query time, one panel per map size,
dejavu's map (usearch HNSW over 8-bit codes, re-ranked exactly) beside faiss HNSWFlat (and
hnsw_rs when the run had PEERS=1), p50 as a line and p99 as a dashed line, with the issue's
targets (recall@10 0.99, p99 5 ms) drawn in.

    scripts/plot-scale.py RESULTS.jsonl OUT_PREFIX      (writes OUT_PREFIX.png and .svg)

Needs matplotlib (pip install matplotlib). A line of RESULTS.jsonl that is not JSON (the run's
header) is skipped; a phase of another run of the same size replaces the earlier one.
"""
import json
import sys


def load(path):
    runs = {}
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            try:
                rec = json.loads(line)
            except json.JSONDecodeError as e:
                sys.exit(f"{path}:{n}: not JSON: {e}")
            if not isinstance(rec, dict) or "places" not in rec or "phase" not in rec:
                sys.exit(f"{path}:{n}: a result without 'places' and 'phase'")
            runs.setdefault(rec["places"], {})[rec["phase"]] = rec
    return runs


def curves(phases):
    """(label, [(p50, p99, recall10)]) per index of one size."""
    out = []
    q = phases.get("query")
    if q:
        pts = [(e["p50_ms"], e["p99_ms"], e["recall10"]) for e in q["efforts"]]
        b = phases.get("build", {})
        lead = b.get("graph_dim", b.get("dim"))
        values = f"first {lead} of {b['dim']} values, " if lead != b.get("dim") else ""
        out.append((f"dejavu (usearch HNSW, {values}8-bit codes, re-ranked)", pts))
    f = phases.get("faiss")
    if f:
        pts = [(e["p50_ms"], e["p99_ms"], e["recall10"]) for e in f["hnsw"]["efforts"]]
        out.append(("faiss HNSWFlat", pts))
    p = phases.get("hnsw_rs")
    if p:
        pts = [(e["p50_ms"], e["p99_ms"], e["recall10"]) for e in p["efforts"]]
        out.append(("hnsw_rs", pts))
    return out


def main():
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FormatStrFormatter, NullFormatter

    runs = load(sys.argv[1])
    sizes = sorted(runs)
    if not sizes:
        sys.exit(f"{sys.argv[1]}: no results")
    fig, axes = plt.subplots(1, len(sizes), figsize=(max(5 * len(sizes), 7), 4.2), squeeze=False)
    colours = ["tab:blue", "tab:orange", "tab:green"]
    for ax, n in zip(axes[0], sizes):
        for (label, pts), c in zip(curves(runs[n]), colours):
            pts.sort(key=lambda p: p[0])
            ax.plot([p[0] for p in pts], [p[2] for p in pts], "o-", color=c, label=f"{label}, p50")
            ax.plot([p[1] for p in pts], [p[2] for p in pts], "s--", color=c, alpha=0.6,
                    label=f"{label}, p99")
        ax.axhline(0.99, color="grey", linewidth=0.8, linestyle=":")
        ax.axvline(5.0, color="grey", linewidth=0.8, linestyle=":")
        ax.set_xscale("log")
        ax.xaxis.set_major_formatter(FormatStrFormatter("%g"))
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_title(f"{n:,} places")
        ax.set_xlabel("query time (ms, log), one query at a time")
        ax.set_ylabel("recall@10 of exact search")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][0].legend(fontsize=7, loc="lower right")
    fig.suptitle("Map at scale: recall against query time (dotted: recall 0.99, 5 ms)")
    fig.tight_layout()
    for ext in ("png", "svg"):
        fig.savefig(f"{sys.argv[2]}.{ext}", dpi=110)
    print(f"wrote {sys.argv[2]}.png and .svg")


if __name__ == "__main__":
    main()
