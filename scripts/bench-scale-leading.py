#!/usr/bin/env python3
"""What a graph over each place's first N values can find at best (scripts/bench-scale.sh with
LEADING=N): exact search on the leading N values of one `scale build` run's vectors, and the
share of each query's true 10 nearest (on all DIM values) among its C nearest on those N, for
C = 64 ... 1024. A graph over the leading values that returns C candidates, re-ranked on all
values, reaches that share at most. One JSON line.

    bench-scale-leading.py DIR DIM N THREADS"""
import json
import sys

import faiss
import numpy as np


def main():
    if len(sys.argv) != 5:
        sys.exit(__doc__)
    out, dim, lead, threads = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), int(sys.argv[4])
    faiss.omp_set_num_threads(threads)
    base = np.fromfile(f"{out}/base.f32", dtype=np.float32).reshape(-1, dim)
    queries = np.fromfile(f"{out}/queries.f32", dtype=np.float32).reshape(-1, dim)
    full = faiss.IndexFlatL2(dim)
    full.add(base)
    _, truth = full.search(queries, 10)
    print(f"leading: exact top-10 on {dim} values", file=sys.stderr, flush=True)
    part = faiss.IndexFlatL2(lead)
    part.add(np.ascontiguousarray(base[:, :lead]))
    counts = [64, 128, 256, 512, 1024]
    _, near = part.search(np.ascontiguousarray(queries[:, :lead]), max(counts))
    var = base.var(axis=0, dtype=np.float64)
    within = {
        str(c): round(float(np.mean([len(set(t) & set(n[:c])) / 10 for t, n in zip(truth, near)])), 4)
        for c in counts
    }
    print(json.dumps({
        "phase": "leading",
        "places": len(base),
        "dim": dim,
        "leading_values": lead,
        "variance_share": round(float(var[:lead].sum() / var.sum()), 4),
        "recall10_within": within,
    }))


if __name__ == "__main__":
    main()
