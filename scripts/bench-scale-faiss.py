#!/usr/bin/env python3
"""faiss on the vectors of one `scale build` run (scripts/bench-scale.sh): HNSWFlat (at the map's
M and efConstruction) and IVF-PQ, 2 threads, the same queries, recall@1/@10 against faiss's exact
IndexFlatL2. One JSON line.

    bench-scale-faiss.py DIR DIM THREADS M EF_CONSTRUCTION"""
import json
import resource
import sys
import time

import faiss
import numpy as np


def timed_queries(index, queries, k=10):
    times, found = [], []
    for q in queries:
        t = time.perf_counter()
        _, ids = index.search(q[None, :], k)
        times.append((time.perf_counter() - t) * 1e3)
        found.append(ids[0])
    times.sort()
    pct = lambda p: times[min(len(times) - 1, round((len(times) - 1) * p))]
    return pct(0.5), pct(0.99), np.array(found)


def progress(what):
    """A line on stderr (stdout carries the result)."""
    print(f"faiss: {what}", file=sys.stderr, flush=True)


def recall(found, truth):
    r1 = float(np.mean(found[:, 0] == truth[:, 0]))
    r10 = float(np.mean([len(set(f) & set(t)) / 10 for f, t in zip(found, truth)]))
    return r1, r10


def main():
    if len(sys.argv) != 6:
        sys.exit(__doc__)
    out, dim, threads = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    m_links, ef_construction = int(sys.argv[4]), int(sys.argv[5])
    faiss.omp_set_num_threads(threads)
    base = np.fromfile(f"{out}/base.f32", dtype=np.float32).reshape(-1, dim)
    queries = np.fromfile(f"{out}/queries.f32", dtype=np.float32).reshape(-1, dim)
    n = base.shape[0]
    flat = faiss.IndexFlatL2(dim)
    flat.add(base)
    _, truth = flat.search(queries, 10)
    del flat
    result = {"phase": "faiss", "places": n, "dim": dim, "threads": threads}

    hnsw = faiss.IndexHNSWFlat(dim, m_links)
    hnsw.hnsw.efConstruction = ef_construction
    progress(f"HNSWFlat: adding {n} vectors (M {m_links}, efConstruction {ef_construction})")
    t = time.perf_counter()
    hnsw.add(base)
    add_s = time.perf_counter() - t
    runs = []
    for ef in (32, 64, 128, 256, 512, 1024):
        progress(f"HNSWFlat: querying at ef {ef}")
        hnsw.hnsw.efSearch = ef
        p50, p99, found = timed_queries(hnsw, queries)
        r1, r10 = recall(found, truth)
        runs.append({"ef": ef, "p50_ms": round(p50, 3), "p99_ms": round(p99, 3),
                     "recall1": round(r1, 4), "recall10": round(r10, 4)})
    result["hnsw"] = {"M": m_links, "efConstruction": ef_construction, "add_s": round(add_s, 2),
                      "add_per_s": round(n / add_s), "bytes": int(faiss.serialize_index(hnsw).nbytes),
                      "efforts": runs}
    del hnsw

    nlist = max(16, int(4 * np.sqrt(n)))
    m = dim // 8
    quant = faiss.IndexFlatL2(dim)
    ivf = faiss.IndexIVFPQ(quant, dim, nlist, m, 8)
    train = base[np.random.default_rng(0).choice(n, min(n, max(40 * nlist, 10000)), replace=False)]
    progress(f"IVF-PQ: training {nlist} lists on {train.shape[0]} vectors, adding {n}")
    t = time.perf_counter()
    ivf.train(train)
    train_s = time.perf_counter() - t
    t = time.perf_counter()
    ivf.add(base)
    add_s = time.perf_counter() - t
    runs = []
    for nprobe in (8, 32, 128):
        ivf.nprobe = nprobe
        p50, p99, found = timed_queries(ivf, queries)
        r1, r10 = recall(found, truth)
        runs.append({"nprobe": nprobe, "p50_ms": round(p50, 3), "p99_ms": round(p99, 3),
                     "recall1": round(r1, 4), "recall10": round(r10, 4)})
    result["ivfpq"] = {"nlist": nlist, "m": m, "nbits": 8, "train_s": round(train_s, 2),
                       "add_s": round(add_s, 2), "bytes": int(faiss.serialize_index(ivf).nbytes),
                       "efforts": runs}
    result["peak_rss_mb"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
