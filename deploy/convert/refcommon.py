"""Shared helpers for the reference scripts (numpy + Pillow only, no OpenCV)."""
import os

import numpy as np
from PIL import Image


def cache_dir():
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.environ.get("FARSIGHT_CACHE") or os.path.join(base, "farsight")


def load_rgb(path):
    """HxWx3 uint8 RGB (what cv2.imread + BGR->RGB gives for these baseline JPEGs)."""
    return np.asarray(Image.open(path).convert("RGB"))


def _taps(dst, src):
    # cv2.resize INTER_LINEAR: half-pixel centres in float32, source index clamped at the
    # borders, weights as 11-bit fixed point (cvRound(w * 2048)).
    f = ((np.arange(dst) + 0.5) * (src / dst) - 0.5).astype(np.float32)
    i0 = np.floor(f).astype(np.int64)
    f = (f - i0).astype(np.float32)
    low = i0 < 0
    f[low], i0[low] = 0, 0
    high = i0 >= src - 1
    f[high], i0[high] = 0, src - 1
    w1 = np.round(f * np.float32(2048)).astype(np.int64)
    w0 = np.round((np.float32(1) - f) * np.float32(2048)).astype(np.int64)
    return i0, np.minimum(i0 + 1, src - 1), w0, w1


def resize_bilinear(img, out_w, out_h):
    """uint8 HxWxC -> uint8 out_h x out_w x C, bit-exact with cv2.resize(..., INTER_LINEAR).

    Plain 2-tap bilinear (no antialiasing when shrinking, as in OpenCV), in OpenCV's fixed
    point: horizontal pass with 11-bit weights into int, vertical pass as in OpenCV's SIMD
    VResizeLinear for 8U: ((r0>>4)*b0 >> 16) + ((r1>>4)*b1 >> 16), then (+2) >> 2.
    Checked equal to opencv-python-headless 4.10 when shrinking (bus.jpg, zidane.jpg to
    several sizes); when enlarging, single values may differ by 1.
    """
    h, w = img.shape[:2]
    if (w, h) == (out_w, out_h):
        return img.copy()
    y0, y1, b0, b1 = _taps(out_h, h)
    x0, x1, a0, a1 = _taps(out_w, w)
    src = img.astype(np.int64)
    rows = src[:, x0] * a0[None, :, None] + src[:, x1] * a1[None, :, None]
    r0, r1 = rows[y0] >> 4, rows[y1] >> 4
    v = ((r0 * b0[:, None, None]) >> 16) + ((r1 * b1[:, None, None]) >> 16)
    return np.clip((v + 2) >> 2, 0, 255).astype(np.uint8)


def iou_one_to_many(box, boxes):
    x1 = np.maximum(box[0], boxes[:, 0])
    y1 = np.maximum(box[1], boxes[:, 1])
    x2 = np.minimum(box[2], boxes[:, 2])
    y2 = np.minimum(box[3], boxes[:, 3])
    inter = np.clip(x2 - x1, 0, None) * np.clip(y2 - y1, 0, None)
    area = lambda b: (b[..., 2] - b[..., 0]) * (b[..., 3] - b[..., 1])
    union = area(box) + area(boxes) - inter
    return np.where(union > 0, inter / np.maximum(union, 1e-12), 0.0)


def nms(boxes, scores, iou_thres):
    """Greedy NMS (torchvision.ops.nms semantics: drop boxes with IoU > iou_thres)."""
    order = np.argsort(-scores, kind="stable")
    keep = []
    while order.size:
        i = order[0]
        keep.append(i)
        rest = order[1:]
        order = rest[iou_one_to_many(boxes[i], boxes[rest]) <= iou_thres]
    return np.array(keep, dtype=np.int64)


def batched_nms(boxes, scores, classes, iou_thres):
    """Per-class NMS; returns kept indices sorted by descending score."""
    keep = []
    for c in np.unique(classes):
        idx = np.nonzero(classes == c)[0]
        keep.extend(idx[nms(boxes[idx], scores[idx], iou_thres)])
    keep = np.array(keep, dtype=np.int64)
    return keep[np.argsort(-scores[keep], kind="stable")]


def det(box, score, class_id, **extra):
    d = {"box": [round(float(v), 2) for v in box], "score": round(float(score), 4),
         "class_id": int(class_id)}
    d.update(extra)
    return d


def dumps(result):
    """JSON with one detection per line (valid JSON, diff-friendly)."""
    import json

    parts = []
    for name, dets in result.items():
        body = ",\n".join("    " + json.dumps(d) for d in dets)
        parts.append(f"  {json.dumps(name)}: [\n{body}\n  ]" if dets else f"  {json.dumps(name)}: []")
    return "{\n" + ",\n".join(parts) + "\n}"


def check_bus(dets, model, persons=3, person_score=0.5, bus_score=0.4):
    """Exit unless `dets` (bus.jpg) hold `persons` persons >= person_score and a bus >= bus_score."""
    import sys

    p = [d for d in dets if d["class_id"] == 0 and d["score"] >= person_score]
    b = [d for d in dets if d["class_id"] == 5 and d["score"] >= bus_score]
    print(f"check: bus.jpg {len(p)} persons >= {person_score}, {len(b)} buses >= {bus_score}", file=sys.stderr)
    if len(p) < persons or not b:
        raise SystemExit(f"check: converted {model} does not find the people and the bus in bus.jpg")
