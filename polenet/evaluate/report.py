"""``report.json`` (every figure) and ``report.md`` (the models side by side) of ``polenet evaluate``."""
from __future__ import annotations

import json
import math
from typing import Any, Sequence

from polenet.evaluate.reference import reference_rows

REPORT_FORMAT = 1


def _clean(value: Any) -> Any:
    """JSON-safe copy: NaN and infinities become ``None`` (element by element, arrays too); tuples become
    lists; NumPy scalars plain."""
    from polenet.runtime.result import jsonable

    return jsonable(value, whole_vectors=False)


def build_report(dataset: dict, summaries: Sequence[dict], per_image: dict[str, list[dict]], figures: dict,
                 hsv_pixels: dict | None, command: str, bins: Sequence[Sequence[float]]) -> dict:
    """The ``report.json`` document."""
    return _clean({
        "format": REPORT_FORMAT,
        "command": command,
        "dataset": dataset,
        "distance_bins_m": [list(b) for b in bins],
        "headline_ap": "ap50_coco: COCO 101-point interpolated AP at box IoU 0.5; ap50_voc (VOC all-points) beside it",
        "matching": "box IoU >= 0.5, greedy by score, one-to-one; stereo scenes with 3D truth also by the projected "
                    "3D axis (docs/evaluation.md)",
        "models": list(summaries),
        "reference": reference_rows(),
        "figures": figures,
        "hsv_pixels": None if hsv_pixels is None else {"pole": int(len(hsv_pixels["pole"])),
                                                        "other": int(len(hsv_pixels["other"])),
                                                        "box_only_labels": int(hsv_pixels["box_only"])},
        "images": per_image,
    })


def _f(v: Any, digits: int = 3, pct: bool = False) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if pct:
        return f"{100 * v:.1f} %"
    return f"{v:.{digits}f}"


def _stat(s: dict | None, scale: float = 1.0, digits: int = 1) -> str:
    if not s or not s.get("n"):
        return "–"
    return f"{_f(s['median'] * scale if s['median'] is not None else None, digits)} / " \
           f"{_f(s['p90'] * scale if s['p90'] is not None else None, digits)} ({s['n']})"


def _table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> list[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return out


def render_markdown(report: dict) -> str:
    """``report.md``: the tables a reader compares models by, then the figures and the rules."""
    ds = report["dataset"]
    models = report["models"]
    bins = [f"{lo:g}-{hi:g} m" for lo, hi in report["distance_bins_m"]]
    L: list[str] = [f"# polenet evaluation: {ds['name']}", ""]
    L += [f"- Dataset: `{ds['path']}` ({ds['layout']}), {ds['images']} images evaluated"
          f"{' (stereo pairs, ' + str(ds['with_truth']) + ' with 3D truth)' if ds.get('pairs') else ' (single photos)'}.",
          f"- Command: `{report['command']}`",
          "- Headline AP: **AP50 (COCO 101-point interpolated, box IoU 0.5)**; VOC all-points AP50 beside it.",
          "- Precision, recall, F1 and the confusion matrix are at each model's own decision threshold; the PR "
          "curve and AP use every classified segment, also those below it."]
    specs = sorted({(s.get("model_info") or {}).get("pole_spec") for s in models} - {None})
    if specs:
        L += [f"- Pole spec (diameter gate, cross-arm, nut offsets): `{'`, `'.join(specs)}` (the dataset's "
              "`pole-spec.yaml` where it has one, else the default; `--pole-spec` sets another)."]
    L += ["", "## Models side by side", ""]
    rows = []
    for s in models:
        d = s["detection"]
        info = s.get("model_info") or {}
        rows.append([f"`{s['model']}`", _f(info.get("threshold"), 2), _f(d["precision"]), _f(d["recall"]),
                     _f(d["f1"]), f"**{_f(s['ap50_coco'])}**", _f(s["ap50_voc"]), _f(s["confusion"]["accuracy"], pct=True),
                     f"{d['tp']}/{d['fp']}/{d['fn']}", str(s["labelled_poles"]), str(s["images_failed"]),
                     _f(1e3 * s["seconds_per_image"] if s["seconds_per_image"] is not None else None, 0)])
    L += _table(["model", "threshold", "precision", "recall", "F1", "AP50 (COCO)", "AP50 (VOC)", "accuracy (segments)",
                 "TP/FP/FN", "labelled poles", "failed images", "ms/image (read + run)"], rows)
    L += ["", "Published figures, for context only (other data, other splits):", ""]
    L += _table(["source", "figure", "measured on"],
                [[r["source"], r["display"], r["data"]] for r in report["reference"]])
    L += ["", "## Confusion matrix (the seeds' Table 3 layout)", "",
          "Rows: what a segment is; columns: what the model said. A labelled pole that no segment matched counts as "
          "*pole, rejected*; % of all segments plus unmatched labelled poles.", ""]
    for s in models:
        c = s["confusion"]
        L += [f"**`{s['model']}`** (accuracy {_f(c['accuracy'], pct=True)}, {c['total']} in all)", ""]
        L += _table(["", "detected as pole", "rejected"],
                    [["pole", f"{c['counts']['pole']['detected']} ({_f(c['percent']['pole']['detected'], 1)} %)",
                      f"{c['counts']['pole']['rejected']} ({_f(c['percent']['pole']['rejected'], 1)} %)"],
                     ["not pole", f"{c['counts']['not_pole']['detected']} ({_f(c['percent']['not_pole']['detected'], 1)} %)",
                      f"{c['counts']['not_pole']['rejected']} ({_f(c['percent']['not_pole']['rejected'], 1)} %)"]])
        L += [""]
    conds = sorted({c for s in models for c in (s.get("by_light") or {})},
                   key=lambda c: (["dim", "overcast", "normal", "harsh"].index(c) if c in ("dim", "overcast", "normal", "harsh") else 9, c))
    if conds:
        L += ["## Detection by illumination (recall / precision, images)", ""]
        L += _table(["model"] + conds, [[f"`{s['model']}`"] + [
            f"{_f(s['by_light'][c]['recall'], 2)} / {_f(s['by_light'][c]['precision'], 2)} ({s['by_light'][c]['images']})"
            if c in s["by_light"] else "–" for c in conds] for s in models])
        L += [""]
    if any(s["by_distance"][b]["labelled"] for s in models for b in bins):
        L += ["## Detection by true distance (recall, detected/labelled; false positives by measured distance)", ""]
        L += _table(["model"] + bins + ["outside the bins or no 3D truth"], [[f"`{s['model']}`"] + [
            f"{_f(s['by_distance'][b]['recall'], 2)} ({s['by_distance'][b]['detected']}/{s['by_distance'][b]['labelled']}), "
            f"FP {s['by_distance'][b]['false_positives']}" for b in bins] +
            [f"{_f(s['by_distance']['unknown']['recall'], 2)} ({s['by_distance']['unknown']['detected']}/"
             f"{s['by_distance']['unknown']['labelled']})"] for s in models])
        L += [""]
    if any(s.get("errors_3d") for s in models):
        L += ["## 3D errors of matched poles, by true distance", "",
              "Each cell: median / 90th percentile (count). Position: 3D distance from the reported point to the true "
              "axis point nearest the ray through the detected centroid; depth: |ΔZ| at that point; depth ratio: "
              "|ΔZ| / (Z² · 0.25 px / (f B)); diameter: |reported − true| at that height.", ""]
        spec = (("position", "position (cm)", 100, 1), ("depth", "depth (cm)", 100, 1),
                ("depth_ratio", "depth / stereo bound", 1, 2), ("diameter", "diameter (cm)", 100, 1),
                ("inclination", "inclination (deg)", 1, 2), ("axis", "axis direction (deg)", 1, 2))
        for s in models:
            e = s.get("errors_3d")
            if not e:
                continue
            L += [f"**`{s['model']}`**", ""]
            L += _table(["quantity"] + bins + ["all"], [[name] + [_stat(e[key].get(b), sc, dg) for b in bins + ["all"]]
                                                         for key, name, sc, dg in spec])
            L += [""]
    if any(s.get("crossarm") for s in models):
        L += ["## Cross-arm, holes, nuts, screw direction (scenes where the cross-arm is in both views)", ""]
        rows = []
        for s in models:
            a = s.get("crossarm")
            if not a:
                continue
            rows.append([f"`{s['model']}`", f"{a['found']}/{a['visible']} ({_f(a['found_rate'], pct=True)})",
                         _f(a["hole_recall"], 2), _f(a.get("hole_recall_in_view", float("nan")), 2), _f(a["nut_recall"], 2),
                         _stat(a["hole_error"].get(bins[0]) if bins else None, 100, 2), _stat(a["hole_error"]["all"], 100, 2),
                         _stat(a["nut_error"].get(bins[0]) if bins else None, 100, 2), _stat(a["nut_error"]["all"], 100, 2),
                         _stat(a["screw_direction_deg"]["all"], 1, 2)])
        L += _table(["model", "cross-arm found", "hole recall", "hole recall (in view)", "nut recall", f"hole error cm ({bins[0] if bins else ''})",
                     "hole error cm (all)", f"nut error cm ({bins[0] if bins else ''})", "nut error cm (all)",
                     "screw direction deg (all)"], rows)
        L += ["", "Hole and nut recall: a true hole (nut) counts as found when a reported one lies within 5 cm "
              "(greedy, nearest first, one-to-one). *In view*: only the true holes whose centres project "
              "inside both images (an arm cut by the image border shows some of its holes only)."]
        L += [""]
    L += ["## Colour boxes", "", "H in radians (0..2π, kornia's scale; OpenCV's 8-bit H is H·90/π), S and V in 0..1.", ""]
    brow = []
    for s in models:
        b = (s.get("model_info") or {}).get("bounds")
        if b:
            brow.append([f"`{s['model']}`", f"{b['hue_low']:.3f} .. {b['hue_high']:.3f} "
                         f"({math.degrees(b['hue_low']) % 360:.0f}°..{math.degrees(b['hue_high']) % 360:.0f}°)",
                         f"{b['sat_low']:.3f} .. {b['sat_high']:.3f}", f"{b['val_low']:.3f} .. {b['val_high']:.3f}"])
        else:
            brow.append([f"`{s['model']}`", "not in the model's metadata", "", ""])
    L += _table(["model", "H", "S", "V"], brow)
    L += ["", "## Figures", ""]
    figs = report.get("figures") or {}
    captions = {
        "pr_curves": "Precision against recall of every model (thick: interpolated, as AP integrates it; thin: raw); "
                     "the dot is the model's operating point at its threshold.",
        "hsv_bounds": "Labelled pole pixels (left) and all other pixels (right) on the H-S and H-V planes, log "
                      "density, with each model's colour box. A box that covers the green mass and little of the "
                      "grey one separates pole from background by colour alone.",
        "error_vs_distance": "3D error of every matched pole against its true distance, with the stereo bound "
                             "(dashed) and twice it (dotted).",
    }
    for key in ("pr_curves", "hsv_bounds", "error_vs_distance"):
        if figs.get(key):
            L += [f"![{key}]({figs[key]})", "", captions[key], ""]
    for model, f in (figs.get("worst_cases") or {}).items():
        if f:
            L += [f"![worst cases {model}]({f})", "",
                  f"`{model}`: the images with the most errors. Yellow: labelled pole found; magenta: labelled pole "
                  "missed; green: correct detection (score shown); red: false positive.", ""]
    L += ["## What the numbers say", ""]
    L += summary_sentences(models, ds)
    L += ["", "## Rules", "",
          "- A detected pole matches a labelled pole when their boxes overlap with IoU >= 0.5; predictions are taken "
          "highest score first and each labelled pole is matched once (COCO's rule). In stereo scenes with 3D truth a "
          "prediction whose centroid lies on the projected true axis (within the pole's half-width + 3 px, between its "
          "ends, axis angle within 10°) also matches; "
          f"{', '.join(str(s.get('matched_by_axis_rule', 0)) for s in models)} detections matched that way.",
          "- Labelled poles are the `pole` instances of the left image; every other segment counts as not-pole. In "
          "real photos some poles are unlabelled, so a correct detection of one counts as a false positive.",
          "- Full definitions: docs/evaluation.md.", ""]
    return "\n".join(L)


def summary_sentences(models: Sequence[dict], ds: dict) -> list[str]:
    """Plain statements drawn from the figures (no judgement beyond the numbers)."""
    out: list[str] = []
    scored = [s for s in models if s["ap50_coco"] is not None and math.isfinite(s["ap50_coco"])]
    if scored:
        best = max(scored, key=lambda s: (s["ap50_coco"], s["model"]))
        out.append(f"- Highest AP50: `{best['model']}` ({best['ap50_coco']:.3f})"
                   + (", against " + ", ".join(f"`{s['model']}` {s['ap50_coco']:.3f}" for s in scored if s is not best)
                      if len(scored) > 1 else "") + ".")
    f1s = [s for s in models if s["detection"]["f1"] is not None and math.isfinite(s["detection"]["f1"])]
    if f1s:
        best = max(f1s, key=lambda s: (s["detection"]["f1"], s["model"]))
        out.append(f"- Highest F1 at the operating threshold: `{best['model']}` ({best['detection']['f1']:.3f}; "
                   f"precision {best['detection']['precision']:.3f}, recall {best['detection']['recall']:.3f}).")
    for s in models:
        d = s["detection"]
        if ds.get("with_truth") and d["precision"] is not None and d["recall"] is not None:
            ok = d["precision"] >= 0.95 and d["recall"] >= 0.95
            out.append(f"- `{s['model']}` {'meets' if ok else 'does not meet'} the runtime target of precision and "
                       f"recall >= 0.95 on these scenes ({d['precision']:.3f} / {d['recall']:.3f}).")
        if s.get("by_light"):
            worst = min(s["by_light"].items(), key=lambda kv: (kv[1]["recall"] if kv[1]["recall"] is not None
                                                                 and math.isfinite(kv[1]["recall"]) else 2.0, kv[0]))
            out.append(f"- `{s['model']}` has its lowest recall in {worst[0]} light ({_f(worst[1]['recall'], 3)}).")
        e = s.get("errors_3d")
        if e and e["depth_ratio"]["all"]["n"]:
            out.append(f"- `{s['model']}`: median depth error {_f(e['depth_ratio']['all']['median'], 2)} x the stereo "
                       f"bound (target <= 2), over {e['depth_ratio']['all']['n']} matched poles.")
        if s["images_failed"]:
            out.append(f"- `{s['model']}`: {s['images_failed']} images could not be evaluated; first: "
                       + "; ".join(f"`{e}`" for e in s.get("failures", [])[:3]))
    if not out:
        out.append("- No figures: the dataset has no labelled poles or every image failed.")
    return out


def dumps(report: dict) -> str:
    """``report.json`` text: sorted keys are not used so that the document reads top-down; stable floats."""
    return json.dumps(report, indent=1, allow_nan=False)
