"""Paper-style tables of an evaluation result: one row a method, one column a range.

Each table kind declares which result fields fill a cell, so Markdown and LaTeX share
one layout: ``ap`` cells are ``AP_BEV / AP_3D``, ``label_quality`` cells
``precision / recall`` (BEV), ``max_recall`` cells one class's max recall (BEV), and
``class_recall`` one row a method and class, one column a range (the supplementary's
per-class, per-range recall tables).
"""

from __future__ import annotations

#: table kind -> (title template, result fields shown in a cell)
SUMMARY_FIELDS = {
    "ap": ("AP_BEV / AP_3D @ IoU = {iou} ({interp})", ("ap_bev_{interp}", "ap_3d_{interp}")),
    "label_quality": ("Precision / Recall @ BEV IoU = {iou}", ("precision", "recall")),
    "max_recall": ("Max recall @ BEV IoU = {iou}, 0-80 m by class", ()),
    "class_recall": ("Max recall @ BEV IoU = {iou} by GT class and range", ()),
}


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.1f}"


def table_rows(result: dict, kind: str, iou: str, interp: str = "r40"):
    """(title, header cells, rows of cells) of one table."""
    proto = result["protocol"]
    ranges = [f"{_n(lo)}-{_n(hi)}" for lo, hi in proto["ranges"]]
    title = SUMMARY_FIELDS[kind][0].format(iou=iou, interp=interp.upper())
    rows = []
    if kind == "ap":
        f_bev, f_3d = (f.format(interp=interp) for f in SUMMARY_FIELDS["ap"][1])
        for name, m in result["methods"].items():
            rows.append([name] + [f"{_fmt(m[f_bev][iou][r])} / {_fmt(m[f_3d][iou][r])}" for r in ranges])
        return title, ["Method"] + ranges, rows
    if kind == "label_quality":
        for name, m in result["methods"].items():
            lq = m["label_quality_bev"][iou]
            rows.append([name] + [f"{_fmt(lq[r]['precision'])} / {_fmt(lq[r]['recall'])}" for r in ranges])
        return title, ["Method"] + ranges, rows
    if kind == "max_recall":
        classes = list(proto["classes"]) + ["all"]
        widest = max(ranges, key=lambda r: float(r.split("-")[1]) - float(r.split("-")[0]))
        title = f"Max recall @ BEV IoU = {iou}, {widest} m, by GT class"
        for name, m in result["methods"].items():
            rec = m["max_recall_bev"][iou]
            rows.append([name] + [_fmt(rec[c][widest]) for c in classes])
        return title, ["Method"] + classes, rows
    if kind == "class_recall":
        for name, m in result["methods"].items():
            rec = m["max_recall_bev"][iou]
            rows.extend([f"{name} {c}"] + [_fmt(rec[c][r]) for r in ranges] for c in proto["classes"])
        return title, ["Method, class"] + ranges, rows
    raise ValueError(f"unknown table kind {kind!r}")


def _n(x):
    return int(x) if float(x).is_integer() else x


def _select(result, iou, interp):
    ious = [repr(float(t)) for t in result["protocol"]["iou"]] if iou is None else [repr(float(iou))]
    interps = list(result["protocol"]["interp"]) if interp is None else [interp]
    return ious, interps


def markdown_table(result: dict, iou=None, interp: str | None = "r40",
                   kinds=("ap",)) -> str:
    """Markdown tables (one per kind x IoU x interpolation) of an ``evaluate`` result.

    Parameters
    ----------
    iou : float, optional
        One IoU threshold; default every threshold of the protocol.
    interp : {"r40", "r11"} or None
        None: every interpolation of the protocol.
    kinds : iterable of {"ap", "label_quality", "max_recall", "class_recall"}
    """
    ious, interps = _select(result, iou, interp)
    out = []
    for kind in kinds:
        for key in ious:
            for ip in (interps if kind == "ap" else interps[:1]):
                title, header, rows = table_rows(result, kind, key, ip)
                out.append(f"**{title}**\n")
                out.append("| " + " | ".join(header) + " |")
                out.append("|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|")
                out.extend("| " + " | ".join(r) + " |" for r in rows)
                out.append("")
    return "\n".join(out)


def _tex(s: str) -> str:
    return s.replace("\\", r"\textbackslash{}").replace("_", r"\_").replace("&", r"\&").replace(
        "%", r"\%").replace("#", r"\#")


def latex_table(result: dict, iou=None, interp: str | None = "r40", kinds=("ap",)) -> str:
    """The same tables as :func:`markdown_table`, as LaTeX ``tabular`` environments."""
    ious, interps = _select(result, iou, interp)
    out = []
    for kind in kinds:
        for key in ious:
            for ip in (interps if kind == "ap" else interps[:1]):
                title, header, rows = table_rows(result, kind, key, ip)
                out.append(f"% {title}")
                out.append(r"\begin{tabular}{l|" + "c" * (len(header) - 1) + "}")
                out.append(" & ".join(_tex(h) for h in header) + r" \\ \hline")
                for r in rows:
                    out.append(" & ".join([_tex(r[0])] + [c.replace(" / ", r"\,/\,") for c in r[1:]])
                               + r" \\")
                out.append(r"\end{tabular}")
                out.append("")
    return "\n".join(out)
