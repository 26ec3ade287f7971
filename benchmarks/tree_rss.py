"""Run a command and sample the resident memory of its whole process tree (it and every child).

    python benchmarks/tree_rss.py --out docs/results/load_synth_paper.json -- tipseg synth /tmp/p --preset paper

Every ``--every`` seconds the RSS of the process and all its descendants is summed (psutil). The JSON
holds the command, its exit code and wall time, the peak tree RSS, the peak of any single process, and the
median tree RSS over each quarter of the run (from the second quarter to the last is the growth after
start-up: a flat run stays near 0), beside the samples; ``/usr/bin/time -v`` gives the single-process peak.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

import psutil


def tree_rss(proc: psutil.Process) -> tuple[int, int]:
    """(sum of RSS over the process and its descendants, the largest single RSS), bytes."""
    total, largest = 0, 0
    for p in [proc, *proc.children(recursive=True)]:
        try:
            r = p.memory_info().rss
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
        total += r
        largest = max(largest, r)
    return total, largest


def summarise(result: dict) -> dict:
    """Peak and per-quarter median tree RSS of ``result["trace"]``; growth from the second quarter to the
    last (after start-up, a flat run stays near 0) and from the first."""
    tree = [s[1] for s in result["trace"]]
    q = max(1, len(tree) // 4)
    quarters = [statistics.median(tree[i * q:(i + 1) * q] or tree[-q:]) for i in range(4)] if tree else []
    result.update({
        "peak_tree_rss_mb": max(tree, default=None),
        "peak_process_rss_mb": max((s[2] for s in result["trace"]), default=None),
        "median_tree_rss_mb_by_quarter": quarters,
    })
    if quarters:
        result["growth_mb_last_minus_first_quarter"] = round(quarters[3] - quarters[0], 1)
        result["growth_mb_last_minus_second_quarter"] = round(quarters[3] - quarters[1], 1)
    return result


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", required=True, help="JSON file to write")
    ap.add_argument("--every", type=float, default=1.0, help="sampling interval, s")
    ap.add_argument("command", nargs=argparse.REMAINDER)
    a = ap.parse_args()
    cmd = a.command[1:] if a.command[:1] == ["--"] else a.command
    if not cmd:
        ap.error("no command given")
    from tipseg.provenance import provenance

    # the tree the command runs from, taken before it starts (and its diff beside the result when dirty)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    prov = provenance({"command": cmd}, 0, diff_dir=Path(a.out).resolve().parent)
    t0 = time.time()
    child = subprocess.Popen(cmd)
    proc = psutil.Process(child.pid)
    samples: list[tuple[float, float, float]] = []
    while child.poll() is None:
        try:
            total, largest = tree_rss(proc)
        except psutil.NoSuchProcess:
            break
        samples.append((round(time.time() - t0, 1), round(total / 2**20, 1), round(largest / 2**20, 1)))
        time.sleep(a.every)
    code = child.wait()
    wall = time.time() - t0
    result = summarise({"command": cmd, "exit_code": code, "wall_s": round(wall, 1), "samples": len(samples),
                        "every_s": a.every, "provenance": prov, "trace": samples})
    result = {k: result[k] for k in [*(k for k in result if k != "trace"), "trace"]}
    Path(a.out).write_text(json.dumps(result, indent=1) + "\n")
    print(json.dumps({k: v for k, v in result.items() if k != "trace"}), file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
