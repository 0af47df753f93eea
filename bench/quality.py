"""Quality benchmark: the demo pipeline on the larger `bench` preset, printing the
paper's Table 1, the label-quality table and, last, whether the paper's findings hold.

    python bench/quality.py [--out bench-quality] [--preset bench] [--rounds 5] [--workers 2]

Resumable like the demo: rerun the same command after a kill to continue.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from modest_bench.demo import DemoConfig, run_demo


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench-quality")
    ap.add_argument("--preset", default="bench", choices=["tiny", "demo", "bench"])
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    cfg = DemoConfig(preset=args.preset, rounds=args.rounds, workers=args.workers, seed=args.seed)
    report = run_demo(args.out, cfg, log=lambda s: print(f"[{time.perf_counter() - t0:7.0f}s] {s}", file=sys.stderr))
    text = report.read_text()
    body = text.split("## Findings of the paper, checked here")[0]
    tables = text.split("## Table 1")[1].split("## PP score")[0]
    print(body + "## Table 1" + tables)
    findings = json.loads((Path(args.out) / "findings.json").read_text())
    print("Findings reached on the embedded world:")
    for f in findings:
        print(f"  [{'ok' if f['holds'] else 'NO'}] {f['claim']}: {f['numbers']}")
    print(f"total {time.perf_counter() - t0:.0f} s")
    return 0 if all(f["holds"] for f in findings) else 1


if __name__ == "__main__":
    sys.exit(main())
