#!/usr/bin/env python3
"""Cut the converted CenterNet (models/centernet.onnx) at its two heads, with symbolic H, W.

The tf2onnx model runs at any input height and width that are multiples of 32 up to its head
outputs; only its built-in top-100 (`tower_0/BatchGather`, a Reshape to 128*128) is fixed to
512x512. This keeps the sub-graph from `tower_0/images:0` to

  tower_0/keypoints  [1, H/4, W/4, 80]  class heatmap, already sigmoid
  tower_0/wh         [1, H/4, W/4, 4]   left, top, right, bottom distances in input pixels
                                         from the cell centre (4x, 4y), already x16

and declares the input as [1, height, width, 3] (NHWC, RGB 0..255). farsight decodes the heads
itself (src/stages/detect.rs, layout `centernet`). The batch stays 1: the squeeze-excite
Reshapes carry a constant batch of 1.

--check verifies the cut model: at 512x512 both heads must equal the full model's heads on
bus.jpg (rtol 1e-4, atol 1e-3: ONNX Runtime optimises the smaller graph differently), and at 384x1248 (a KITTI frame's native size, padded
to the stride) the heads must have shape [1,96,312,80] / [1,96,312,4] with finite values. Exits non-zero on any failure.
Run with $FARSIGHT_CACHE/venv-tools/bin/python.
"""
import argparse
import os
import sys

import numpy as np
import onnx
import onnx.utils

sys.dont_write_bytecode = True  # keep deploy/convert free of __pycache__
from refcommon import load_rgb, resize_bilinear

INPUT = "tower_0/images:0"
HEADS = ["tower_0/keypoints", "tower_0/wh"]


def cut(src, dst):
    onnx.utils.extract_model(src, dst, [INPUT], HEADS, check_model=False)
    m = onnx.load(dst)
    dims = m.graph.input[0].type.tensor_type.shape.dim
    dims[1].ClearField("dim_value")
    dims[1].dim_param = "height"
    dims[2].ClearField("dim_value")
    dims[2].dim_param = "width"
    # Shapes inferred for 512x512 would pin intermediate tensors: drop them, ONNX Runtime infers.
    del m.graph.value_info[:]
    for o in m.graph.output:
        d = o.type.tensor_type.shape.dim
        for i, name in ((1, "height_4"), (2, "width_4")):
            d[i].ClearField("dim_value")
            d[i].dim_param = name
    m.doc_string = "CenterNet-MobileNetV3 (npm @vladmandic/human@3.3.6) cut at its heads by farsight"
    onnx.checker.check_model(m)
    onnx.save(m, dst)


def check(full_path, heads_path, assets):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.log_severity_level = 3
    full = ort.InferenceSession(full_path, opts, providers=["CPUExecutionProvider"])
    heads = ort.InferenceSession(heads_path, opts, providers=["CPUExecutionProvider"])
    ins = [(i.name, i.shape) for i in heads.get_inputs()]
    if ins != [(INPUT, [1, "height", "width", 3])]:
        raise SystemExit(f"check: unexpected inputs {ins}")
    if sorted(o.name for o in heads.get_outputs()) != sorted(HEADS):
        raise SystemExit(f"check: unexpected outputs {[o.name for o in heads.get_outputs()]}")
    img = load_rgb(os.path.join(assets, "bus.jpg"))
    x = resize_bilinear(img, 512, 512).astype(np.float32)[None]
    want = full.run(HEADS, {INPUT: x})
    got = heads.run(HEADS, {INPUT: x})
    for name, a, b in zip(HEADS, want, got):
        # Not bit-exact: ONNX Runtime fuses the smaller graph differently (seen: 4e-7 on the
        # heatmap, 1e-3 on wh values of a few hundred pixels).
        if a.shape != b.shape or not np.allclose(a, b, rtol=1e-4, atol=1e-3):
            raise SystemExit(f"check: {name} differs from the full model at 512x512 "
                             f"(max |diff| {np.abs(a - b).max() if a.shape == b.shape else 'shape'})")
    wide = np.zeros((1, 384, 1248, 3), np.float32)
    wide[0, :img.shape[0] // 3, :img.shape[1], :] = img[::3]
    kp, wh = heads.run(HEADS, {INPUT: wide})
    if kp.shape != (1, 96, 312, 80) or wh.shape != (1, 96, 312, 4):
        raise SystemExit(f"check: 384x1248 gives heads {kp.shape} {wh.shape}")
    if not (np.isfinite(kp).all() and np.isfinite(wh).all() and 0 <= kp.min() and kp.max() <= 1):
        raise SystemExit("check: 384x1248 heads are not finite sigmoid scores")
    print("check: heads equal the full model at 512x512; 384x1248 runs", file=sys.stderr)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("src", help="the converted full model (centernet.onnx)")
    ap.add_argument("dst", help="output (centernet-heads.onnx)")
    ap.add_argument("--check", metavar="ASSETS", help="folder with bus.jpg: check the cut model")
    a = ap.parse_args()
    cut(a.src, a.dst)
    if a.check:
        check(a.src, a.dst, a.check)


if __name__ == "__main__":
    main()
