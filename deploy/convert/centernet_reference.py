#!/usr/bin/env python3
"""Reference detections of the converted CenterNet (COCO, 80 classes) on bus.jpg and zidane.jpg.

Preprocessing: plain bilinear resize (stretch, no letterbox) to 512x512 with the
cv2.resize INTER_LINEAR convention (half-pixel centres), kept as uint8 and then fed as
NHWC RGB float32 0..255 to `tower_0/images:0`. Output `tower_0/detections` [1,100,6] is
x1, y1, x2, y2 in 512-space, score, class id; the model does no NMS and none is applied
here. Detections with score >= 0.3 are kept and their boxes scaled back to image pixels
(x * w/512, y * h/512).

Prints {"bus.jpg": [{"box": [...], "score": s, "class_id": c, "label": name}, ...], ...}.
--nms IOU applies this project's reference NMS (refcommon.batched_nms: per class, greedy by
score, dropping boxes with IoU > IOU) to those boxes, as a detector that keeps the model's
duplicates out would; tests/fixtures/centernet_reference_nms.json is `--nms 0.5`.
--check (used by deploy/models.sh after conversion) also verifies the I/O contract and that
bus.jpg yields at least three persons >= 0.5 and a bus >= 0.4; with --expect FILE (a JSON
written by this script, e.g. tests/fixtures/centernet_reference.json) every detection with
score >= 0.35 on either side must have a counterpart on the other (same class, IoU >= 0.9,
score within 0.02). It exits non-zero on any failure.
Run with $FARSIGHT_CACHE/venv-tools/bin/python.
"""
import argparse
import json
import os
import sys

import numpy as np
import onnxruntime as ort

sys.dont_write_bytecode = True  # keep deploy/convert free of __pycache__
from refcommon import batched_nms, cache_dir, check_bus, det, dumps, load_rgb, resize_bilinear

IMAGES = ["bus.jpg", "zidane.jpg"]
SIZE = 512
COCO = ["person", "bicycle", "car", "motorcycle", "airplane", "bus", "train", "truck", "boat",
        "traffic light", "fire hydrant", "stop sign", "parking meter", "bench", "bird", "cat", "dog",
        "horse", "sheep", "cow", "elephant", "bear", "zebra", "giraffe", "backpack", "umbrella",
        "handbag", "tie", "suitcase", "frisbee", "skis", "snowboard", "sports ball", "kite",
        "baseball bat", "baseball glove", "skateboard", "surfboard", "tennis racket", "bottle",
        "wine glass", "cup", "fork", "knife", "spoon", "bowl", "banana", "apple", "sandwich",
        "orange", "broccoli", "carrot", "hot dog", "pizza", "donut", "cake", "chair", "couch",
        "potted plant", "bed", "dining table", "toilet", "tv", "laptop", "mouse", "remote",
        "keyboard", "cell phone", "microwave", "oven", "toaster", "sink", "refrigerator", "book",
        "clock", "vase", "scissors", "teddy bear", "hair drier", "toothbrush"]


def detect(sess, img, min_score=0.3, nms=None):
    h, w = img.shape[:2]
    x = resize_bilinear(img, SIZE, SIZE).astype(np.float32)[None]
    (d,) = sess.run(["tower_0/detections"], {"tower_0/images:0": x})
    d = d[0]
    d = d[d[:, 4] >= min_score]
    d = d[np.argsort(-d[:, 4], kind="stable")]
    sx, sy = w / SIZE, h / SIZE
    boxes = np.array([[min(max(x1 * sx, 0), w), min(max(y1 * sy, 0), h),
                       min(max(x2 * sx, 0), w), min(max(y2 * sy, 0), h)] for x1, y1, x2, y2 in d[:, :4]],
                     dtype=np.float64).reshape(-1, 4)
    keep = np.arange(len(d)) if nms is None else batched_nms(boxes, d[:, 4], d[:, 5], nms)
    return [det(boxes[i], d[i, 4], d[i, 5], label=COCO[int(d[i, 5])]) for i in keep]


def iou(a, b):
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def compare(got, want, min_score=0.35):
    problems = []
    for image in sorted(set(got) | set(want)):
        for side, xs, ys in (("expected", want, got), ("got", got, want)):
            for d in xs.get(image, []):
                if d["score"] < min_score:
                    continue
                if not any(e["class_id"] == d["class_id"] and abs(e["score"] - d["score"]) <= 0.02
                           and iou(e["box"], d["box"]) >= 0.9 for e in ys.get(image, [])):
                    problems.append(f"{image}: {side} {d} has no counterpart")
    return problems


def check_contract(sess):
    ins = {i.name: i.shape for i in sess.get_inputs()}
    outs = {o.name: o.shape for o in sess.get_outputs()}
    if ins != {"tower_0/images:0": [1, SIZE, SIZE, 3]}:
        raise SystemExit(f"check: unexpected inputs {ins}")
    if outs.get("tower_0/detections") != [1, 100, 6]:
        raise SystemExit(f"check: unexpected outputs {outs}")


def main():
    c = cache_dir()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=os.path.join(
        os.environ.get("FARSIGHT_MODELS_DIR") or os.path.join(c, "models"), "centernet.onnx"))
    ap.add_argument("--assets", default=os.path.join(c, "assets"))
    ap.add_argument("--check", action="store_true")
    ap.add_argument("--expect", help="with --check: compare with this reference JSON")
    ap.add_argument("--nms", type=float, metavar="IOU", help="keep the boxes per-class NMS at IOU leaves")
    a = ap.parse_args()
    if a.nms is not None and a.check:
        ap.error("--nms: the --check reference has no NMS")
    sess = ort.InferenceSession(a.model, providers=["CPUExecutionProvider"])
    if a.check:
        check_contract(sess)
    res = {name: detect(sess, load_rgb(os.path.join(a.assets, name)), nms=a.nms) for name in IMAGES}
    if a.check:
        check_bus(res["bus.jpg"], "CenterNet")
        if a.expect:
            problems = compare(res, json.load(open(a.expect)))
            for p in problems:
                print(f"check: {p}", file=sys.stderr)
            if problems:
                raise SystemExit(f"check: detections differ from {a.expect}")
            print(f"check: detections match {a.expect}", file=sys.stderr)
    print(dumps(res))


if __name__ == "__main__":
    main()
