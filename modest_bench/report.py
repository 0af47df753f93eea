"""The demo's report: the paper's Table 1, label quality, per-class max recall, and the
figures, from a finished demo folder. Reads results, never recomputes training."""

from __future__ import annotations

import json
from pathlib import Path


from .box_errors import iou_shortfall, iou_shortfall_table, label_box_errors, label_box_table
from .dataset import Dataset
from .evaluation.tables import table_rows
from .io_utils import write_json, write_text


def _markdown(result: dict, kind: str, iou: str, first: str) -> str:
    """One of the evaluator's table kinds, headed by ``first`` instead of a title."""
    _, header, rows = table_rows(result, kind, iou)
    lines = ["| " + " | ".join([first] + header[1:]) + " |", "|---|" + "---|" * (len(header) - 1)]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in rows]) + "\n"


def ap_table(result: dict, iou: str = "0.25") -> str:
    """Paper Table 1: one row a method, AP_BEV / AP_3D (R40) by range."""
    return _markdown(result, "ap", iou, "method")


def label_quality_table(result: dict, iou: str = "0.25") -> str:
    return _markdown(result, "label_quality", iou, "labels")


def false_label_table(result: dict, iou: str = "0.25", rng: str = "0-80") -> str:
    """One row a label set: its false labels by what they lie on, all and small ones."""
    lines = ["| labels | false on a GT object | false on nothing | small labels | small precision "
             "| small false on a GT object | small false on nothing |", "|---|---|---|---|---|---|---|"]
    for name, m in result["methods"].items():
        lq = m["label_quality_bev"][iou][rng]
        sm = lq["small"]
        p = "-" if sm["precision"] is None else f"{sm['precision']:.1f}"
        lines.append(f"| {name} | {lq['false_on_gt']} | {lq['false_on_nothing']} | {sm['n_pred']} | {p} "
                     f"| {sm['false_on_gt']} | {sm['false_on_nothing']} |")
    return "\n".join(lines) + "\n"


def max_recall_table(result: dict, iou: str = "0.25") -> str:
    return _markdown(result, "max_recall", iou, "method")


def ap(result: dict, name: str, metric="ap_bev_r40", iou="0.25", rng="0-80") -> float:
    return float(result["methods"][name][metric][iou][rng])


def findings(test: dict, quality: dict, rounds: int) -> list[tuple[str, bool, str]]:
    """The paper's claims, checked on this run: (claim, holds, numbers)."""
    k = f"MODEST (R{rounds})"
    p_mod = quality["methods"]["MODEST seeds"]["label_quality_bev"]["0.25"]["0-80"]["precision"]
    p_pp = quality["methods"]["MODEST-PP seeds"]["label_quality_bev"]["0.25"]["0-80"]["precision"]
    r0, pp0, sup = ap(test, "MODEST (R0)"), ap(test, "MODEST-PP (R0)"), ap(test, "Supervised")
    out = [("MODEST seeds are more precise than MODEST-PP seeds (BEV IoU 0.25, 0-80 m)",
            p_mod > p_pp, f"{p_mod:.1f} vs {p_pp:.1f}"),
           ("MODEST (R0) above MODEST-PP (R0) (AP_BEV @ 0.25, 0-80 m)", r0 > pp0, f"{r0:.1f} vs {pp0:.1f}")]
    if rounds > 0:
        rk = ap(test, k)
        out += [(f"{k} above MODEST (R0)", rk > r0, f"{rk:.1f} vs {r0:.1f}"),
                (f"{k} reaches >= 80% of supervised", rk >= 0.8 * sup,
                 f"{rk:.1f} vs {sup:.1f} ({100 * rk / sup if sup else float('nan'):.0f}%)")]
    return out


# paper Table 4 (Lyft, seeds at BEV IoU 0.25) and the class floors bench/realism.py holds the world to
SEED_TARGETS = {"MODEST-PP seeds": (27.8, 38.6), "MODEST seeds": (62.7, 35.7)}


def seed_targets(quality: dict) -> list[str]:
    """One line a seed set: precision / recall here vs the paper, pedestrian / cyclist recall."""
    out = []
    for name, (p, r) in SEED_TARGETS.items():
        m = quality["methods"][name]
        lq, rec = m["label_quality_bev"]["0.25"]["0-80"], m["max_recall_bev"]["0.25"]
        ped, cyc = rec["Pedestrian"]["0-80"], rec["Cyclist"]["0-80"]  # None: no GT of the class

        def num(v):
            return "–" if v is None else f"{v:.1f}"

        ok = (None not in (lq["precision"], lq["recall"], ped, cyc) and abs(lq["precision"] - p) <= 10
              and abs(lq["recall"] - r) <= 10 and ped >= 5 and cyc >= 20)
        out.append(f"- {name}: {num(lq['precision'])} / {num(lq['recall'])} (paper, Lyft: {p} / {r}); pedestrians "
                   f"{num(ped)}, cyclists {num(cyc)} — world target {'met' if ok else 'NOT met'}")
    return out


def round_results(work: Path) -> dict:
    """The rounds' own test evaluations (``round_XX/eval.json``) as one evaluator result
    with a method ``R0``, ``R1``, ... per finished round, so the evaluator's table kinds
    show them side by side."""
    merged = None
    for d in sorted(Path(work).glob("round_*")):
        ev = d / "eval.json"
        if not ev.is_file():
            break
        res = json.loads(ev.read_text())
        if merged is None:
            merged = {"protocol": res["protocol"], "methods": {}}
        merged["methods"][f"R{int(d.name.split('_')[-1])}"] = next(iter(res["methods"].values()))
    return merged or {"protocol": None, "methods": {}}


def _trend_cell(v, first, is_first: bool) -> str:
    if v is None:
        return "-"
    return f"{v:.1f}" if is_first or first is None else f"{v:.1f} ({v - first:+.1f})"


def round_trend_table(rounds: dict, rng: str = "0-80") -> str:
    """One row a round: AP_BEV and AP_3D at both IoUs over ``rng``, and the change from R0,
    so a fall over rounds shows at a glance."""
    head = ["AP_BEV @ 0.25", "AP_3D @ 0.25", "AP_BEV @ 0.5", "AP_3D @ 0.5"]
    keys = [("ap_bev_r40", "0.25"), ("ap_3d_r40", "0.25"), ("ap_bev_r40", "0.5"), ("ap_3d_r40", "0.5")]
    lines = ["| round | " + " | ".join(head) + " |", "|---|" + "---|" * len(head)]
    first = None
    for name, m in rounds["methods"].items():
        vals = [m[k][iou][rng] for k, iou in keys]
        first = first or vals
        cells = [_trend_cell(v, f, vals is first) for v, f in zip(vals, first)]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def round_curve(work: Path, metric="ap_bev_r40", iou="0.25", rng="0-80") -> list[float]:
    from .rounds import RoundDir

    ys = []
    for rd in RoundDir.all(work):
        ev = rd.eval_json
        if not ev.is_file():
            break
        res = json.loads(ev.read_text())
        ys.append(float(next(iter(res["methods"].values()))[metric][iou][rng]))
    return ys


def write_report(out, data, seeds: dict, work, rounds: int, scenes: int = 3, timings: dict | None = None) -> Path:
    """Evaluate the demo's label sets and detections and write ``out/report.md`` + PNGs."""
    from . import plots
    from .evaluation import evaluate
    from .rounds import RoundDir
    from .selftrain import handed_on_labels

    out, work = Path(out), Path(work)
    ds = Dataset(data)
    k = rounds
    detections = {"MODEST-PP (R0)": RoundDir(work / "modest-pp", 0).pred_test,
                  "MODEST (R0)": RoundDir(work / "modest", 0).pred_test}
    if k > 0:
        detections[f"MODEST (R{k})"] = RoundDir(work / "modest", k).pred_test
    detections["Supervised"] = RoundDir(work / "supervised", 0).pred_test
    test = evaluate({n: str(p) for n, p in detections.items()}, data=str(data), split="test")
    write_json(out / "eval_test.json", test)

    # Label quality on train: seeds, then the pseudo-labels each model would hand on.
    # selftrain's WORK/data is DATA with the train split cut to the seeded frames.
    view = work / "modest" / "data"
    frames = Dataset(view).split("train")
    labels = {"MODEST-PP seeds": seeds["modest-pp"], "MODEST seeds": seeds["modest"]}
    for r in range(k + 1):  # every round's labels: their trend is why AP rises or falls
        # what selftrain hands on (or, after its last round, would hand on) to the next round
        labels[f"after R{r}"] = handed_on_labels(work / "modest", r, out / "pseudo_labels" / f"after_R{r}")
    quality = evaluate({n: str(p) for n, p in labels.items()}, data=str(data), split="train", frames=frames)
    write_json(out / "eval_labels_train.json", quality)
    boxes = label_box_errors(data, labels, frames)
    write_json(out / "label_boxes_train.json", boxes)
    test_frames = ds.split("test")
    round_preds = {f"R{r}": RoundDir(work / "modest", r).pred_test for r in range(k + 1)}
    shortfall = iou_shortfall(data, {**round_preds, "Supervised": detections["Supervised"]}, test_frames)
    write_json(out / "iou_shortfall_test.json", shortfall)

    figs = out / "figures"
    train = ds.split("train")
    hist = plots.plot_pp_histogram(ds, frames[:: max(1, len(frames) // 60)], figs / "pp_histogram.png")
    curve = round_curve(work / "modest")
    plots.plot_ap_vs_round({"MODEST": curve}, figs / "ap_vs_round.png",
                           reference={"supervised": ap(test, "Supervised"),
                                      "MODEST-PP (R0)": ap(test, "MODEST-PP (R0)")})
    by_gt = sorted(frames, key=lambda f: -len(ds.labels(f)))[:scenes]
    bev = []
    for fid in by_gt:
        png = figs / f"bev_{fid}.png"
        plots.plot_bev(ds, fid, png, label_dirs={"seeds": seeds["modest"],
                                                  "detections": RoundDir(work / "modest", k).pred_train})
        bev.append(png)

    claims = findings(test, quality, k)
    rounds = round_results(work / "modest")
    md = ["# modest-bench demo report", "",
          f"Dataset: `{data}` ({len(train)} train / {len(ds.split('test'))} test frames), "
          f"{k} self-training rounds. All numbers are percentages; AP is KITTI R40, single class Dynamic, "
          "camera-z ranges in hard mode (PROTOCOL.md).", "",
          "## Findings of the paper, checked here", ""]
    md += [f"- {'holds' if ok else 'does NOT hold'}: {claim} — {nums}" for claim, ok, nums in claims]
    md += ["", "## Table 1: detection on test, AP_BEV / AP_3D, IoU 0.25", "", ap_table(test, "0.25"),
           "## The same at IoU 0.5", "", ap_table(test, "0.5"),
           "## Label quality on train: precision / recall at BEV IoU 0.25", "", label_quality_table(quality, "0.25"),
           "What the false labels (unmatched at BEV IoU 0.25, 0-80 m) lie on: a GT object (a piece of "
           "one, a box placed off it, a duplicate) or nothing (clutter the PP score kept). Small: "
           "footprint under 1.5 m², the labels that teach a detector people.", "",
           false_label_table(quality),
           "## Label boxes on train: mean error vs GT, m (matched boxes)", "",
           "Bottom / height: a positive bottom floats above the ground, a negative height is too short; "
           "errors that grow from round to round pull AP_3D down while AP_BEV rises.", "",
           label_box_table(boxes, ("bottom", "height")),
           "Length / width: boxes that shrink from round to round lose IoU 0.5 matches while IoU 0.25 holds.", "",
           label_box_table(boxes, ("length", "width")),
           "Seeds against the paper (targets of the world: within 10 points, pedestrians >= 5, cyclists >= 20; "
           "`bench/realism.py`):", "", *seed_targets(quality), "",
           "## Max recall per class on test (BEV IoU 0.25, 0-80 m)", "", max_recall_table(test), "",
           "## MODEST round by round on test (0-80 m; change from R0 in brackets)", "",
           round_trend_table(rounds), "",
           "### AP_BEV / AP_3D at IoU 0.5 by range, per round", "", ap_table(rounds, "0.5"), "",
           "### Max recall per class, per round (BEV IoU 0.25, 0-80 m)", "", max_recall_table(rounds), "",
           "### Why IoU 0.5 is missed (test, per round)", "",
           "Of the GT objects whose best box reaches BEV IoU 0.25: the percentage whose box reaches 0.5, as "
           "predicted / with the GT's length and width / with its yaw / with its centre (the other errors kept).", "",
           iou_shortfall_table(shortfall), "",
           "## PP score of mobile-object points vs background (paper Fig. 4)", "",
           f"Mean PP score: objects {hist['object_mean']:.2f}, background {hist['background_mean']:.2f}.", "",
           "![PP histogram](figures/pp_histogram.png)", "",
           "## AP vs round (paper Fig. 6)", "", "![AP vs round](figures/ap_vs_round.png)", "",
           "## Scenes: points coloured by PP score, GT (green), seeds (orange), detections (red)", ""]
    md += [f"![{p.stem}](figures/{p.name})" for p in bev]
    if timings:
        md += ["", "## Time per stage (s)", "", "| stage | s |", "|---|---|"]
        md += [f"| {s} | {v:.0f} |" for s, v in timings.items()]
    report = out / "report.md"
    write_text(report, "\n".join(md) + "\n")
    write_json(out / "findings.json", [{"claim": c, "holds": bool(ok), "numbers": n} for c, ok, n in claims])
    return report
