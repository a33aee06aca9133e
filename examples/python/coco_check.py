#!/usr/bin/env python3
"""Checks a farsight report against pycocotools, independently of farsight's own evaluator.

    python coco_check.py OUT_DIR        # OUT_DIR as written by `farsight replay/eval --out`

For every results_<mode>.json it runs COCOeval (bbox, IoU 0.5, all areas, 100 detections per image)
against gt_coco.json, counts the true / false / ignored detections from COCOeval's own matching
and compares them with report.json's `eval.iou.all` figures (tp, fp, ignored), which follow the
same rules: greedy by score per category, the best unmatched label at IoU >= 0.5, detections
mostly inside a DontCare region (COCO `iscrowd`) ignored. Per category (vehicle, person) it
prints COCO's AP at IoU 0.5 (101 recall points from 0) beside farsight's AP40 (40 points from
1/40), which sample the same interpolated precision curve. Exits 1 on a count mismatch. Needs `pip install pycocotools` and a report
written with --iou 0.5; under --protocol reference, detections on DontCare count as false in
both.
"""
import contextlib
import io
import json
import sys
from pathlib import Path

from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval


def counts(gt, results):
    """True, false and ignored detections at IoU 0.5 by COCOeval's matching."""
    if not results:
        return 0, 0, 0, [float("nan")] * len(gt.getCatIds())
    with contextlib.redirect_stdout(io.StringIO()):
        dt = gt.loadRes(results)
    ev = COCOeval(gt, dt, "bbox")
    ev.params.iouThrs = [0.5]
    ev.params.areaRng = [[0, 1e10]]
    ev.params.areaRngLbl = ["all"]
    ev.params.maxDets = [100]
    with contextlib.redirect_stdout(io.StringIO()):
        ev.evaluate()
        ev.accumulate()
    tp = fp = ignored = 0
    for e in ev.evalImgs:
        if e is None:
            continue
        for matched, ig in zip(e["dtMatches"][0], e["dtIgnore"][0]):
            if ig:
                ignored += 1
            elif matched > 0:
                tp += 1
            else:
                fp += 1
    precision = ev.eval["precision"][0, :, :, 0, 0]  # [recall threshold, category]
    ap50 = [float(p.mean()) if (p > -1).all() else float("nan") for p in precision.T]
    return tp, fp, ignored, ap50


def main():
    out = Path(sys.argv[1] if len(sys.argv) > 1 else ".")
    report = json.loads((out / "report.json").read_text())
    if report["iou"] != 0.5:
        sys.exit("coco_check: the report must be written with --iou 0.5")
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO(str(out / "gt_coco.json"))
    ok = True
    names = [c["name"] for c in gt.loadCats(gt.getCatIds())]
    head = "  ".join(f"{n + ' COCO AP50 / AP40':>28}" for n in names)
    print(f"{'mode':<9} {'tp':>5} {'fp':>5} {'ign':>5}  {head}  counts match")
    for m in report["modes"]:
        results = json.loads((out / f"results_{m['mode']}.json").read_text())
        tp, fp, ign, ap50 = counts(gt, results)
        ev = m["eval"]["iou"]
        ours = ev["all"]
        same = (tp, fp, ign) == (ours["tp"], ours["fp"], ours["ignored"])
        ok &= same
        groups = {g["name"]: g["ap40"] for g in ev["groups"]}
        aps = "  ".join(
            f"{ap:>19.3f} / {(groups.get(n) if groups.get(n) is not None else float('nan')):.3f}"
            for n, ap in zip(names, ap50)
        )
        verdict = "yes" if same else f"NO (farsight {ours['tp']}/{ours['fp']}/{ours['ignored']})"
        print(f"{m['mode']:<9} {tp:>5} {fp:>5} {ign:>5}  {aps}  {verdict}")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
