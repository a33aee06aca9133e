#!/usr/bin/env python3
"""Reference detections of the YOLOv8 fall model (raw Ultralytics head) on bus.jpg and zidane.jpg.

Ultralytics predict-style pipeline, written out in numpy (onnxruntime + Pillow, no OpenCV):
  * LetterBox(new_shape=640, auto=False, scaleup=True, center=True): scale r = min(640/h, 640/w),
    resize to (round(w*r), round(h*r)) with bilinear (cv2 INTER_LINEAR convention), pad with 114,
    top = round(dh/2 - 0.1), left = round(dw/2 - 0.1);
  * RGB, /255, NCHW float32;
  * output [1, 4+nc, 8400] -> per anchor: cx, cy, w, h, class scores (no objectness);
    best class per anchor (Ultralytics multi_label=False), keep score > conf (0.25);
  * per-class greedy NMS, IoU 0.45 (torchvision semantics), at most 300 boxes;
  * boxes: minus the padding, divided by r, clipped to the image.

Prints {"bus.jpg": [{"box": [x1, y1, x2, y2], "score": s, "class_id": c}, ...], "zidane.jpg": [...]}
with boxes in original-image pixels. Run with $FARSIGHT_CACHE/venv-tools/bin/python.
"""
import argparse
import os
import sys

import numpy as np
import onnxruntime as ort

sys.dont_write_bytecode = True  # keep deploy/convert free of __pycache__
from refcommon import batched_nms, cache_dir, det, dumps, load_rgb, resize_bilinear

IMAGES = ["bus.jpg", "zidane.jpg"]


def letterbox(img, size=640, pad_value=114):
    h, w = img.shape[:2]
    r = min(size / h, size / w)
    new_w, new_h = int(round(w * r)), int(round(h * r))
    dw, dh = (size - new_w) / 2, (size - new_h) / 2
    top, bottom = int(round(dh - 0.1)), int(round(dh + 0.1))
    left, right = int(round(dw - 0.1)), int(round(dw + 0.1))
    out = np.full((new_h + top + bottom, new_w + left + right, 3), pad_value, np.uint8)
    out[top:top + new_h, left:left + new_w] = resize_bilinear(img, new_w, new_h)
    assert out.shape[:2] == (size, size), out.shape
    return out, r


def scale_boxes_back(boxes, r, img_shape, size=640):
    h, w = img_shape[:2]
    # ultralytics.utils.ops.scale_boxes (padding=True)
    pad_x = round((size - w * r) / 2 - 0.1)
    pad_y = round((size - h * r) / 2 - 0.1)
    b = boxes.copy()
    b[:, [0, 2]] -= pad_x
    b[:, [1, 3]] -= pad_y
    b /= r
    b[:, [0, 2]] = b[:, [0, 2]].clip(0, w)
    b[:, [1, 3]] = b[:, [1, 3]].clip(0, h)
    return b


def detect(sess, img, conf=0.25, iou=0.45, max_det=300):
    lb, r = letterbox(img)
    x = (lb.astype(np.float32) / 255.0).transpose(2, 0, 1)[None]
    inp = sess.get_inputs()[0].name
    out = sess.run(None, {inp: np.ascontiguousarray(x)})[0][0].T  # [8400, 4+nc]
    scores = out[:, 4:]
    cls = scores.argmax(1)
    best = scores.max(1)
    m = best > conf
    xywh, best, cls = out[m, :4], best[m], cls[m]
    boxes = np.stack([xywh[:, 0] - xywh[:, 2] / 2, xywh[:, 1] - xywh[:, 3] / 2,
                      xywh[:, 0] + xywh[:, 2] / 2, xywh[:, 1] + xywh[:, 3] / 2], 1)
    keep = batched_nms(boxes, best, cls, iou)[:max_det]
    boxes = scale_boxes_back(boxes[keep], r, img.shape)
    return [det(b, s, c) for b, s, c in zip(boxes, best[keep], cls[keep])]


def main():
    c = cache_dir()
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=os.path.join(
        os.environ.get("FARSIGHT_MODELS_DIR") or os.path.join(c, "models"), "yolov8-fall.onnx"))
    ap.add_argument("--assets", default=os.path.join(c, "assets"))
    a = ap.parse_args()
    sess = ort.InferenceSession(a.model, providers=["CPUExecutionProvider"])
    res = {name: detect(sess, load_rgb(os.path.join(a.assets, name))) for name in IMAGES}
    print(dumps(res))


if __name__ == "__main__":
    main()
