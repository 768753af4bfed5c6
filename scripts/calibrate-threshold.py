#!/usr/bin/env python3
"""Derive mapper.threshold from data, with the running system's own loop rule.

Input: the closures `dejavu up --print-closures` printed for a run with a permissive threshold
(e.g. 1.5: every frame outside the exclusion window reports its nearest neighbour), one line
"closure: frame Q -> frame M (distance D)" each, and the dataset's ground truth. The stream is
what ingest sends: for a two-run dataset the reference run (seqs 0..R-1) then the query run
(seqs R..), so a closure Q -> M is correct only when Q is a query, M a reference and M is one
of Q's true places; for a single-run dataset when (Q, M) is a true pair.

Output: precision / recall per threshold and the threshold at the best recall with 100 %
precision (half-way between the last distance kept and the first false closure).

Usage:
  calibrate-threshold.py CLOSURES --two-run-list GT.txt --refs R        (corridor "q: r r r")
  calibrate-threshold.py CLOSURES --same-index --refs R --tolerance 2  (gardens point)
  calibrate-threshold.py CLOSURES --pairs GT_PAIRS.txt                  (lip6 "i j" lines)
"""
import argparse
import re
import sys


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("closures")
    ap.add_argument("--two-run-list")
    ap.add_argument("--same-index", action="store_true")
    ap.add_argument("--pairs")
    ap.add_argument("--refs", type=int, default=0)
    ap.add_argument("--tolerance", type=int, default=2)
    ap.add_argument("--show", type=float, nargs="*", default=[])
    a = ap.parse_args()

    closures = []
    for line in open(a.closures):
        m = re.match(r"closure: frame (\d+) -> frame (\d+) \(distance ([0-9.]+)\)", line)
        if m:
            closures.append((float(m.group(3)), int(m.group(1)), int(m.group(2))))
    if not closures:
        sys.exit(f"{a.closures}: no 'closure:' lines")

    if a.two_run_list:
        gt = {}
        for line in open(a.two_run_list):
            if line.startswith("#") or ":" not in line:
                continue
            q, refs = line.split(":", 1)
            gt[int(q) + a.refs] = {int(r) for r in refs.split()}
        correct = lambda q, m: m < a.refs and m in gt.get(q, set())
        with_loop = sum(1 for v in gt.values() if v)
    elif a.same_index:
        correct = lambda q, m: q >= a.refs and m < a.refs and abs(m - (q - a.refs)) <= a.tolerance
        with_loop = a.refs
    elif a.pairs:
        pairs = set()
        for line in open(a.pairs):
            if line.startswith("#") or not line.strip():
                continue
            i, j = line.split()
            pairs.add((int(i), int(j)))
        correct = lambda q, m: (q, m) in pairs
        with_loop = len({i for i, _ in pairs})
    else:
        sys.exit("give --two-run-list, --same-index or --pairs")

    closures.sort()
    if with_loop == 0:
        sys.exit("the ground truth gives no frame with a true loop: check --refs and the ground-truth file")
    labelled = [(d, q, m, correct(q, m)) for d, q, m in closures]
    first_false = next((i for i, c in enumerate(labelled) if not c[3]), len(labelled))
    kept = labelled[:first_false]
    print(f"{len(labelled)} nearest neighbours outside the window, {sum(c[3] for c in labelled)} correct; {with_loop} frames with a true loop")
    if first_false == len(labelled):
        thr = labelled[-1][0] + 0.001
    elif first_false == 0:
        thr = labelled[0][0] * 0.999
    else:
        thr = (kept[-1][0] + labelled[first_false][0]) / 2
    print(f"100 % precision up to distance {kept[-1][0] if kept else 0:.4f}; first false closure at "
          f"{labelled[first_false][0] if first_false < len(labelled) else float('nan'):.4f} "
          f"(frame {labelled[first_false][1] if first_false < len(labelled) else '-'} -> {labelled[first_false][2] if first_false < len(labelled) else '-'})")
    print(f"threshold at 100 % precision: {thr:.4f}: {len(kept)} closures, recall {len(kept) / with_loop:.3f}")
    for t in sorted(set(a.show) | {round(thr, 3)}):
        sel = [c for c in labelled if c[0] <= t]
        tp = sum(c[3] for c in sel)
        p = tp / len(sel) if sel else 1.0
        print(f"  threshold {t:.3f}: {len(sel)} closures, {tp} correct, precision {p:.3f}, recall {tp / with_loop:.3f}")


if __name__ == "__main__":
    main()
