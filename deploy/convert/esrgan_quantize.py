#!/usr/bin/env python3
"""Static int8 QDQ quantisation of an ESRGAN-slim ONNX model with ONNX Runtime's own quantiser,
and its functional check against the fp32 model.

    esrgan_quantize.py FP32.onnx OUT.onnx --crops sr_calibration.txt --cache CACHE
                       --format U8S8|U8S8-reduce-range|U8U8|S8S8 [--kitti DIR] [--min-psnr DB]

onnxruntime.quantization.quantize_static: QDQ format, per-channel weights, MinMax calibration, and
the activation x weight types of --format (deploy/convert/cpu_int8.py picks it from the CPU: U8S8
needs VNNI, U8S8-reduce-range quantises the weights to 7 bits so that the pairwise int16 sums of
x86 without VNNI cannot saturate, U8U8 has unsigned weights). The calibration crops are the `calib` lines of the crop
list: its `kitti` crops when --kitti names an existing KITTI object folder, else its `fallback`
crops (the ESRGAN package's own image and the cached photos, relative to --cache). The check runs
both models on the `heldout` crops of the same source and requires the PSNR of the int8 output
against the fp32 output (both clamped to 0..255 and rounded, over all held-out pixels) to be at
least --min-psnr. The output bytes depend on the calibration data, so the set-up checks this
model functionally instead of pinning it.
"""
import argparse
import os
import sys
import tempfile

import numpy as np
from PIL import Image


def read_crops(list_path, source, root):
    calib, heldout = [], []
    for line in open(list_path):
        line = line.split("#", 1)[0].split()
        if not line:
            continue
        kind, src, image, x, y, w, h = line
        if src != source:
            continue
        x, y, w, h = int(x), int(y), int(w), int(h)
        img = np.asarray(Image.open(os.path.join(root, image)).convert("RGB"), np.float32)
        if y + h > img.shape[0] or x + w > img.shape[1]:
            raise SystemExit(f"{list_path}: crop {x},{y} {w}x{h} lies outside {image} {img.shape[1]}x{img.shape[0]}")
        crop = np.ascontiguousarray(img[y:y + h, x:x + w].transpose(2, 0, 1)[None])
        {"calib": calib, "heldout": heldout}[kind].append(crop)
    if not calib or not heldout:
        raise SystemExit(f"{list_path}: no calib or no heldout crops for source {source}")
    return calib, heldout


FORMATS = {  # --format: (activation type, weight type, reduce_range)
    "U8S8": ("QUInt8", "QInt8", False),
    "U8S8-reduce-range": ("QUInt8", "QInt8", True),
    "U8U8": ("QUInt8", "QUInt8", False),
    "S8S8": ("QInt8", "QInt8", False),
}


def quantize(fp32, out, calib, fmt):
    from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat,
                                          QuantType, quantize_static)

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter(calib)

        def get_next(self):
            x = next(self.it, None)
            return None if x is None else {"input": x}

    act, weight, reduce_range = FORMATS[fmt]
    quantize_static(fp32, out, Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                    reduce_range=reduce_range,
                    activation_type=getattr(QuantType, act), weight_type=getattr(QuantType, weight),
                    calibrate_method=CalibrationMethod.MinMax)


def psnr(fp32, int8, crops):
    import onnxruntime as ort

    a = ort.InferenceSession(fp32, providers=["CPUExecutionProvider"])
    b = ort.InferenceSession(int8, providers=["CPUExecutionProvider"])
    se, n, worst = 0.0, 0, np.inf
    for x in crops:
        ya = np.clip(np.round(a.run(None, {"input": x})[0]), 0, 255)
        yb = np.clip(np.round(b.run(None, {"input": x})[0]), 0, 255)
        e = float(((ya - yb) ** 2).sum())
        worst = min(worst, 10 * np.log10(255.0 ** 2 / max(e / ya.size, 1e-12)))
        se, n = se + e, n + ya.size
    return 10 * np.log10(255.0 ** 2 / max(se / n, 1e-12)), worst


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("fp32")
    ap.add_argument("output")
    ap.add_argument("--crops", required=True, help="the crop list (deploy/convert/sr_calibration.txt)")
    ap.add_argument("--cache", required=True, help="the set-up cache (root of the fallback images)")
    ap.add_argument("--kitti", help="KITTI object folder (../shared/data/kitti/object), if present")
    ap.add_argument("--min-psnr", type=float, default=40.0)
    ap.add_argument("--format", required=True, choices=sorted(FORMATS),
                    help="activation x weight types (deploy/convert/cpu_int8.py chooses it)")
    a = ap.parse_args()
    if a.kitti and os.path.isdir(a.kitti):
        source, root = "kitti", a.kitti
    else:
        source, root = "fallback", a.cache
    calib, heldout = read_crops(a.crops, source, root)
    print(f"quantise: {a.format}, {len(calib)} {source} calibration crops, {len(heldout)} held out", file=sys.stderr)
    with tempfile.TemporaryDirectory() as tmp:
        # quantize_static writes its augmented model beside the working directory's files.
        cwd = os.getcwd()
        os.chdir(tmp)
        try:
            quantize(os.path.abspath(os.path.join(cwd, a.fp32)), os.path.join(tmp, "int8.onnx"), calib, a.format)
        finally:
            os.chdir(cwd)
        overall, worst = psnr(a.fp32, os.path.join(tmp, "int8.onnx"), heldout)
        print(f"quantise: PSNR int8 ({a.format}) vs fp32 on held-out {source} crops {overall:.2f} dB "
              f"(worst crop {worst:.2f} dB), bound {a.min_psnr} dB", file=sys.stderr)
        if overall < a.min_psnr:
            raise SystemExit(f"int8 ({a.format}) too far from fp32: PSNR {overall:.2f} dB < {a.min_psnr} dB")
        os.replace(os.path.join(tmp, "int8.onnx"), a.output)


if __name__ == "__main__":
    main()
