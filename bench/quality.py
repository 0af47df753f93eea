"""Quality benchmark: the demo pipeline on the larger `bench` preset, printing the
paper's Table 1, the label-quality table and, last, whether the paper's findings hold.

    python bench/quality.py [--out bench-quality] [--preset bench] [--rounds 5] [--workers 2]

Resumable like the demo: rerun the same command after a kill to continue.

Other modes (cheap on the ``tiny`` / ``demo`` presets):

    python bench/quality.py --mode seeds --preset demo [--fmt nuscenes]
        seed precision / recall (BEV IoU 0.25 and 0.5, 0-80 m): the authors' rules
        (the default) beside modest-bench's earlier ones (``seeds --legacy``)
    python bench/quality.py --mode table8 --preset demo [--seed-scenes 0.05] [--rounds 1]
        paper Table 8: seeds from a fraction of the train scenes, self-training over all
        of them, with and without the PP filter (AP_BEV @ 0.25 / 0.5, 0-80 m, by round)
    python bench/quality.py --mode traversals --preset demo
        paper Fig. 6 (traversals): seed precision / recall with the PP score from the
        first 2, 3, ... traversals
    python bench/quality.py --mode oracles --work bench-quality/work/modest [--round 10]
        where a round's distance to supervised comes from: R0 retrained on oracle label
        sets (modest_bench.oracles: the GT through the rounds' filters with and without the
        PP filter, the round's labels without their false ones, the PP-filtered GT plus
        them), each beside the round itself, on the same frames and detector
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
    ap.add_argument("--mode", default="demo", choices=["demo", "seeds", "table8", "traversals", "oracles"])
    ap.add_argument("--fmt", default="lyft", choices=["lyft", "nuscenes"])
    ap.add_argument("--work", default=None, help="oracles: a self-training workspace (default: OUT/work/modest)")
    ap.add_argument("--round", type=int, default=None, help="oracles: its round (default: the last one done)")
    ap.add_argument("--seed-scenes", type=float, default=0.05, help="table8: fraction of scenes seeded")
    args = ap.parse_args(argv)
    if args.mode != "demo":
        return {"seeds": seeds_mode, "table8": table8_mode, "traversals": traversals_mode,
                "oracles": oracles_mode}[args.mode](args)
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


def _world(args) -> Path:
    """Synth + convert + PP score of a preset under OUT (reused when present)."""
    from modest_bench.converters.lyft import convert_lyft
    from modest_bench.converters.nuscenes import convert_nuscenes
    from modest_bench.reference.pp_score import compute_pp_scores
    from modest_bench.synth import generate

    out = Path(args.out)
    raw, data = out / f"raw_{args.preset}_{args.fmt}", out / f"data_{args.preset}_{args.fmt}"
    if not (raw / "synth.json").is_file():
        generate(raw, preset=args.preset, fmt=args.fmt, seed=args.seed, overwrite=raw.exists())
    (convert_lyft if args.fmt == "lyft" else convert_nuscenes)(raw, data, workers=args.workers)
    compute_pp_scores(data, split="train", workers=args.workers, progress=False)
    return data


def _seed_quality(data, seeds) -> tuple:
    from modest_bench.evaluation import evaluate

    manifest = json.loads((Path(seeds) / "manifest.json").read_text())
    frames = sorted(manifest["frames"])
    q = evaluate({"s": str(seeds)}, data=str(data), split="train", frames=frames)["methods"]["s"]["label_quality_bev"]
    return (len(frames), sum(manifest["frames"].values()),
            *(q[iou]["0-80"][k] for iou in ("0.25", "0.5") for k in ("precision", "recall")))


def seeds_mode(args) -> int:
    from modest_bench.reference.seeds import LEGACY, generate_seeds

    data = _world(args)
    print(f"seeds on the {args.preset} preset ({args.fmt}), BEV, 0-80 m")
    print("| rules | frames | seeds | P@0.25 | R@0.25 | P@0.5 | R@0.5 |\n|---|---|---|---|---|---|---|")
    for name, params in (("authors (default)", {}), ("legacy", LEGACY)):
        out = Path(args.out) / f"seeds_{args.preset}_{args.fmt}_{name.split()[0]}"
        generate_seeds(data, out, workers=args.workers, progress=False, **params)
        n, k, *pr = _seed_quality(data, out)
        print(f"| {name} | {n} | {k} | " + " | ".join(f"{v:.1f}" for v in pr) + " |")
    return 0


def traversals_mode(args) -> int:
    from modest_bench.dataset import Dataset
    from modest_bench.reference.pp_score import compute_pp_scores
    from modest_bench.reference.seeds import generate_seeds

    data = _world(args)
    most = max(len(t) for t in Dataset(data).traversals.values())
    print(f"seeds with the PP score from the first N traversals, {args.preset} preset ({args.fmt})")
    print("| traversals | frames | seeds | P@0.25 | R@0.25 | P@0.5 | R@0.5 |\n|---|---|---|---|---|---|---|")
    try:
        for n_trav in range(2, most + 1):
            compute_pp_scores(data, split="train", workers=args.workers, progress=False,
                              max_traversals=None if n_trav == most else n_trav)
            out = Path(args.out) / f"seeds_{args.preset}_{args.fmt}_trav{n_trav}"
            generate_seeds(data, out, workers=args.workers, progress=False)
            n, k, *pr = _seed_quality(data, out)
            print(f"| {n_trav}{' (all)' if n_trav == most else ''} | {n} | {k} | "
                  + " | ".join(f"{v:.1f}" for v in pr) + " |")
    finally:
        compute_pp_scores(data, split="train", workers=args.workers, progress=False)
    return 0


def table8_mode(args) -> int:
    from modest_bench.dataset import Dataset
    from modest_bench.reference.seeds import generate_seeds
    from modest_bench.selftrain import selftrain
    from modest_bench.subsets import scene_subset

    data = _world(args)
    ds = Dataset(data)
    out = Path(args.out)
    frames = scene_subset(ds, ds.split("train"), args.seed_scenes)
    seeds = generate_seeds(data, out / f"seeds_{args.preset}_{args.fmt}_{args.seed_scenes:g}", frames=frames,
                           workers=args.workers, progress=False)
    print(f"Table 8 on the {args.preset} preset ({args.fmt}): seeds from {100 * args.seed_scenes:g}% of the "
          f"train scenes, self-training over 100%; AP_BEV R40 @ 0.25 / 0.5, 0-80 m")
    print("| PP filter | " + " | ".join(f"R{r}" for r in range(args.rounds + 1)) + " |\n|---|"
          + "---|" * (args.rounds + 1))
    for pp in (True, False):
        work = out / f"table8_{args.preset}_{args.fmt}_{args.seed_scenes:g}_{'pp' if pp else 'nopp'}"
        res = selftrain(data, work, seeds=seeds, rounds=args.rounds, pp_filter=pp, train_scenes=1.0,
                        seed=args.seed, workers=args.workers, progress=False)
        cells = []
        for r in res["rounds"]:
            m = next(iter(r["eval"]["methods"].values()))["ap_bev_r40"]
            cells.append(f"{m['0.25']['0-80']:.1f} / {m['0.5']['0-80']:.1f}")
        print(f"| {'yes' if pp else 'no'} | " + " | ".join(cells) + " |")
    return 0


def oracles_mode(args) -> int:
    from modest_bench.evaluation import evaluate
    from modest_bench.oracles import SETS, write_oracle_sets
    from modest_bench.rounds import RoundDir
    from modest_bench.selftrain import selftrain

    work = Path(args.work or Path(args.out) / "work" / "modest")
    cfg = json.loads((work / "selftrain.json").read_text())
    done = [rd.round for rd in RoundDir.all(work) if rd.done.is_file()]
    r = args.round if args.round is not None else max(done)
    if r not in done:
        print(f"{work}: round {r} is not done (done: {done})", file=sys.stderr)
        return 2
    out = Path(args.out) / f"oracles_{work.name}_R{r:02d}"
    sets = out / "labels"
    if not all((sets / n).is_dir() for n in SETS):
        write_oracle_sets(work, r, sets, workers=args.workers)
    det = cfg["detector"]
    options = dict(det["options"])
    # bev records its grid as one entry; its constructor takes the grid's fields
    options.update(options.pop("grid", {}))
    rows = {n: sets / n for n in SETS}
    evals = {}
    for n, labels in rows.items():
        res = selftrain(cfg["data"], out / n, seeds=labels, rounds=0, detector=det["name"],
                        detector_options=options, seed=cfg["seed"], workers=args.workers, progress=False)
        evals[n] = res["rounds"][0]["eval"]
    rd = RoundDir(work, r)
    rows[f"R{r}"], evals[f"R{r}"] = rd.labels, json.loads(rd.eval_json.read_text())
    frames = sorted(p.stem for p in rd.labels.glob("*.txt"))
    q = evaluate({n: str(d) for n, d in rows.items()}, data=cfg["data"], split="train", frames=frames)["methods"]

    def ap(n, kind, iou):
        return next(iter(evals[n]["methods"].values()))[kind][iou]["0-80"]

    sup = ap("gt", "ap_bev_r40", "0.25")
    print(f"Oracle label sets for {work} R{r} ({len(frames)} train frames; detector {det['name']} retrained on "
          f"each, as R0): labels against GT at BEV IoU 0.25 on the train frames, AP R40 on test, 0-80 m")
    print("| labels | boxes | P / R | AP_BEV / AP_3D @ 0.25 | @ 0.5 | of gt's AP_BEV @ 0.25 | max recall Ped / Cyc |")
    print("|---|---|---|---|---|---|---|")
    for n in rows:
        lq = q[n]["label_quality_bev"]["0.25"]["0-80"]
        mr = next(iter(evals[n]["methods"].values()))["max_recall_bev"]["0.25"]
        print(f"| {n} | {lq['n_pred']:,} | {lq['precision']:.1f} / {lq['recall']:.1f} | "
              + " | ".join(f"{ap(n, 'ap_bev_r40', i):.1f} / {ap(n, 'ap_3d_r40', i):.1f}" for i in ("0.25", "0.5"))
              + f" | {100 * ap(n, 'ap_bev_r40', '0.25') / sup:.0f} % | "
              f"{mr['Pedestrian']['0-80']:.1f} / {mr['Cyclist']['0-80']:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
