#!/usr/bin/env python3
"""Score a live run's loop closures against a dataset manifest's ground truth.

Input: what `dejavu watch --json --all` printed during the run (one JSON object per line:
accepted closures, and with --all the rejected candidates with their status and confidence),
or the "closure: frame Q -> frame M (distance D) confidence C ..." lines of
`dejavu up --print-closures`. Seqs are the stream's frame numbers: for a two-run manifest played
as one stream (reference run, then query run) the reference frames are seqs 0..R-1 and query q
is seq R+q; for a single-run manifest seq i is image i.

Output:
- the accepted closures: how many, how many correct, precision, recall (correct query frames /
  frames that have a true loop the mapper could find), and the false ones by how far their match
  is from the query's nearest true match (within 5 frames, 6-20, farther, or a frame with no
  true loop);
- the decisions the confidence decides (accepted closures and, with --all, the candidates
  rejected for low confidence; a frame rejected for another reason is rejected at any
  min_confidence) ranked by confidence (ties broken by the lower log_expected_false; with the
  single-frame matcher by distance, over accepted and above-threshold ones): recall at 100 %
  precision and AP, as `dejavu eval` defines them: the operating curve of min_confidence.

Usage:
  dejavu watch --config C --json --all > run.jsonl &   # then: dejavu up --config C; kill %1
  score-closures.py run.jsonl --manifest configs/datasets/corridor.toml --exclude-window 30

The manifest is read as `dejavu eval` reads it (docs/MANIFEST.md): kinds single-run and two-run,
ground truth in the pairs, lists or same-index format, `tolerance`, `data_dir` resolved against
--data-root, $DEJAVU_DATA_ROOT or the first ../shared/datasets above the current folder.
"""
import argparse
import json
import math
import os
import re
import sys
import tomllib
from pathlib import Path

IMAGE_EXT = {".jpg", ".jpeg", ".png", ".ppm", ".pgm", ".pnm"}


def fail(msg):
    sys.exit(f"score-closures: {msg}")


def data_root(arg):
    if arg:
        return Path(arg)
    if os.environ.get("DEJAVU_DATA_ROOT"):
        return Path(os.environ["DEJAVU_DATA_ROOT"])
    here = Path.cwd().resolve()
    for d in [here, *here.parents]:
        if (d / ".." / "shared" / "datasets").is_dir():
            return (d / ".." / "shared" / "datasets").resolve()
    return None


def count_images(folder):
    if not folder.is_dir():
        fail(f"image folder {folder} not found")
    return sum(1 for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXT)


def read_truth(path, fmt):
    """{later frame: {true earlier frames}} from a pairs ("i j") or lists ("q: r r") file."""
    truth = {}
    for n, line in enumerate(open(path), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        try:
            if fmt == "lists" or (fmt is None and ":" in line):
                q, refs = line.split(":", 1)
                truth.setdefault(int(q), set()).update(int(r) for r in refs.split())
            else:
                i, j = line.split()
                truth.setdefault(int(i), set()).add(int(j))
        except ValueError:
            fail(f"{path} line {n}: cannot read '{line}'")
    return truth


class Truth:
    """Whether stream frame Q revisits stream frame M, and how many frames have a loop."""

    def __init__(self, manifest, root, exclude_window, tolerance):
        m = tomllib.loads(Path(manifest).read_text())
        base = Path(manifest).resolve().parent
        if "data_dir" in m:
            if root is None:
                fail(f"{manifest}: data_dir = '{m['data_dir']}' needs --data-root (or $DEJAVU_DATA_ROOT)")
            base = Path(root) / m["data_dir"]
        self.kind = m.get("kind")
        self.tol = m.get("tolerance", 0) if tolerance is None else tolerance
        gt = m.get("ground_truth")
        fmt = m.get("ground_truth_format")
        if gt is None:
            fail(f"{manifest}: no ground_truth")
        if str(gt).endswith(".mat") or fmt == "mat":
            fail(f"{manifest}: MAT-file ground truth is not read here; convert it to pairs")
        if self.kind == "two-run":
            self.refs = count_images(base / m["reference"])
            self.queries = count_images(base / m["query"])
            if gt == "same-index" or fmt == "same-index":
                self.truth = {q: {q} for q in range(min(self.queries, self.refs))}
            else:
                self.truth = read_truth(base / gt, fmt)
            self.with_loop = sum(1 for q in range(self.queries) if self.truth.get(q))
        elif self.kind == "single-run":
            self.refs = 0
            w = m.get("exclude_recent", 0) if exclude_window is None else exclude_window
            pairs = read_truth(base / gt, fmt)
            self.truth = {}
            for i, js in pairs.items():
                for j in js:
                    a, b = max(i, j), min(i, j)
                    if b + w < a:  # findable: outside the exclusion window
                        self.truth.setdefault(a, set()).add(b)
            self.with_loop = len(self.truth)
        else:
            fail(f"{manifest}: kind must be single-run or two-run, not {self.kind!r}")
        if self.with_loop == 0:
            fail(f"{manifest}: the ground truth gives no frame with a true loop")

    def correct(self, q, m):
        if self.kind == "two-run":
            if q < self.refs or m >= self.refs:
                return False  # only a query frame matching a reference frame is a revisit
            q -= self.refs
        return any(abs(m - t) <= self.tol for t in self.truth.get(q, ()))

    def offset(self, q, m):
        """Frames from m to the nearest true match of q; None where q has no true loop to find
        (two-run: also where q is not a query frame or m not a reference frame)."""
        if self.kind == "two-run":
            if q < self.refs or m >= self.refs:
                return None
            q -= self.refs
        t = self.truth.get(q)
        return min(abs(m - r) for r in t) if t else None


TEXT = re.compile(
    r"closure: frame (\d+) -> frame (\d+) \(distance ([0-9.]+)\)(?: confidence ([0-9.]+))?"
)


def read_run(path):
    """Decisions by query seq (the last one of a seq republished after a restart)."""
    out = {}
    for n, line in enumerate(open(path), 1):
        line = line.strip()
        if line.startswith("{"):
            try:
                d = json.loads(line)
            except json.JSONDecodeError as e:
                fail(f"{path} line {n}: {e}")
            if d.get("kind") not in ("closure", "candidate"):
                continue
            out[d["query_seq"]] = d
        elif (t := TEXT.match(line)):
            conf = float(t.group(4)) if t.group(4) else None
            out[int(t.group(1))] = {
                "kind": "closure",
                "query_seq": int(t.group(1)),
                "match_seq": int(t.group(2)),
                "distance": float(t.group(3)),
                "confidence": conf,
                "matcher": "sequence" if conf is not None else "single",
                "status": "accepted",
            }
    if not out:
        fail(f"{path}: no closures (JSON lines of `dejavu watch --json` or 'closure:' lines)")
    return out


def rank_key(d):
    if d.get("matcher") == "single" or d.get("confidence") is None:
        return (d["distance"],)
    lef = d.get("log_expected_false")
    return (-d["confidence"], math.inf if lef is None else lef)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", help="dejavu watch --json [--all] output, or dejavu up --print-closures output")
    ap.add_argument("--manifest", required=True, help="dataset manifest (configs/datasets/*.toml)")
    ap.add_argument("--data-root", help="folder holding the manifests' data_dir")
    ap.add_argument("--exclude-window", type=int, help="single-run: the mapper's exclude_window (default: the manifest's exclude_recent)")
    ap.add_argument("--tolerance", type=int, help="override the manifest's tolerance")
    a = ap.parse_args()

    truth = Truth(a.manifest, data_root(a.data_root), a.exclude_window, a.tolerance)
    run = read_run(a.run)
    P = truth.with_loop

    accepted = [d for d in run.values() if d["kind"] == "closure"]
    ok = sum(truth.correct(d["query_seq"], d["match_seq"]) for d in accepted)
    prec = ok / len(accepted) if accepted else 1.0
    statuses = {}
    for d in run.values():
        statuses[d.get("status", "?")] = statuses.get(d.get("status", "?"), 0) + 1
    print(f"{len(run)} frames decided ({', '.join(f'{k} {v}' for k, v in sorted(statuses.items()))}); {P} frames with a true loop")
    print(f"accepted closures: {len(accepted)}, correct {ok}: precision {prec:.3f}, recall {ok / P:.3f}")
    # How far off the false closures are: a few frames (a line trailing the true place) or
    # elsewhere on the route (aliasing) are different failures for a pose graph.
    bins = {"near": 0, "off": 0, "far": 0, "none": 0}
    for d in accepted:
        if truth.correct(d["query_seq"], d["match_seq"]):
            continue
        o = truth.offset(d["query_seq"], d["match_seq"])
        bins["none" if o is None else "near" if o <= 5 else "off" if o <= 20 else "far"] += 1
    if len(accepted) > ok:
        print(f"false closures {len(accepted) - ok}: {bins['near']} within 5 frames of a true match, "
              f"{bins['off']} 6-20 frames off, {bins['far']} farther, "
              f"{bins['none']} at frames with no true loop")

    # The decisions the confidence decides: accepted and low_confidence ones (a frame rejected
    # for another reason, too few candidates or no recent support, is rejected at any
    # min_confidence); the single-frame rule's by distance.
    ranked = sorted(
        (d for d in run.values()
         if d.get("match_seq") is not None and d.get("status") in ("accepted", "low_confidence", "above_threshold")),
        key=rank_key)
    tp = fp = 0
    r100 = 0.0
    ap_sum = 0.0
    i = 0
    while i < len(ranked):
        j = i
        while j < len(ranked) and rank_key(ranked[j]) == rank_key(ranked[i]):
            j += 1
        group = ranked[i:j]
        g_ok = sum(truth.correct(d["query_seq"], d["match_seq"]) for d in group)
        prev_recall = tp / P
        tp += g_ok
        fp += len(group) - g_ok
        ap_sum += (tp / P - prev_recall) * (tp / (tp + fp))
        if fp == 0:
            r100 = tp / P
        i = j
    has_candidates = any(d["kind"] == "candidate" for d in run.values())
    what = "closures and rejected candidates" if has_candidates else "closures only (run watch with --all for the full ranking)"
    print(f"ranked by confidence, {len(ranked)} decisions the confidence decides ({what}): "
          f"recall at 100 % precision {r100:.3f} ({round(r100 * P)} of {P}), AP {ap_sum:.3f}")


if __name__ == "__main__":
    main()
