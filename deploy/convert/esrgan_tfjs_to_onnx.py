#!/usr/bin/env python3
"""Convert an UpscalerJS ESRGAN TF.js *layers* model (Keras functional, channels-last) to ONNX.

Uses only onnx + numpy. Supported layers: InputLayer, Conv2D (stride 1 or more, dilation,
'same'/'valid', linear/relu activation), Activation (relu/linear), Add, Concatenate,
UpSampling2D (nearest). Weights are read in weightsManifest order (float32, optionally
float16/uint8-quantised) and kernels transposed HWIO -> OIHW.

--d2s rewrites a nearest upsampling by s followed by a 'same' k x k convolution C -> O (ESRGAN's
tail: x4 upsample, then 3x3 48 -> 3 at 16x the pixels) into the exactly equivalent convolution
C -> O*s*s at the input resolution followed by DepthToSpace(blocksize s, mode CRD). Output pixel
(s*y + py, s*x + px) of the original reads upsampled rows s*y + py + dy, i.e. low-resolution rows
y + floor((py + dy) / s); so the kernel of output channel o*s*s + py*s + px sums the original taps
that land on the same low-resolution neighbour (zero padding maps to zero padding). Same
multiply-adds, but no 16x-sized 48-channel tensor and a conv with 48 outputs instead of 3.

ONNX contract: input `input` float32 [N,3,H,W] RGB 0..255 (any N, H, W), output `output`
float32 [N,3,sH,sW] (s = the model's upsampling factor). The raw output overshoots 0..255:
clamp and round.

    esrgan_tfjs_to_onnx.py model.json out.onnx [--d2s] [--check LR.png SR.png] [--against REF.onnx]

--check runs the converted model with onnxruntime on LR.png and requires that the clamped,
rounded output matches SR.png (the package's own sample) to within rounding. --against (with
--check) also requires that it matches REF.onnx (the model converted without --d2s) on LR.png
to within 1 grey level.
"""
import argparse
import json
import os
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

OPSET = 13


def load_weights(model_json_path, manifest):
    base = os.path.dirname(os.path.abspath(model_json_path))
    weights = {}
    for group in manifest:
        buf = b"".join(open(os.path.join(base, p), "rb").read() for p in group["paths"])
        off = 0
        for w in group["weights"]:
            shape = [int(d) for d in w["shape"]]
            count = int(np.prod(shape)) if shape else 1
            q = w.get("quantization")
            if w["dtype"] != "float32":
                raise SystemExit(f"unsupported weight dtype {w['dtype']} for {w['name']}")
            if q is None:
                arr = np.frombuffer(buf, "<f4", count, off)
                off += 4 * count
            elif q["dtype"] == "float16":
                arr = np.frombuffer(buf, "<f2", count, off).astype(np.float32)
                off += 2 * count
            elif q["dtype"] == "uint8":
                arr = np.frombuffer(buf, np.uint8, count, off).astype(np.float32)
                arr = arr * np.float32(q["scale"]) + np.float32(q["min"])
                off += count
            else:
                raise SystemExit(f"unsupported quantisation {q} for {w['name']}")
            weights[w["name"]] = arr.reshape(shape).astype(np.float32)
        if off != len(buf):
            raise SystemExit(f"weights manifest uses {off} bytes, shards hold {len(buf)}")
    return weights


def nhwc_axis_to_nchw(axis):
    return {0: 0, 1: 2, 2: 3, 3: 1, -1: 1, -2: 3, -3: 2, -4: 0}[axis]


def same_pads(k, stride, dilation):
    # TF 'same' for an unknown input size is only stride-independent when stride == 1;
    # for stride > 1 the padding depends on H/W, which a static ONNX pad cannot express.
    if stride != 1:
        raise SystemExit("'same' padding with stride > 1 is not supported")
    total = dilation * (k - 1)
    return total // 2, total - total // 2  # TF puts the extra pixel at the end


def d2s_kernel(w, s):
    """OIHW kernel w (odd k x k, 'same') applied after a nearest upsampling by s -> the OIHW kernel
    [O*s*s, C, 2r+1, 2r+1] applied at the input resolution before DepthToSpace(s, CRD)."""
    o_n, c_n, kh, kw = w.shape
    if kh != kw or kh % 2 == 0:
        raise SystemExit(f"--d2s needs an odd square kernel, got {kh}x{kw}")
    p = kh // 2
    r = max(-((-p) // s), (s - 1 + p) // s)  # largest |floor((phase + d) / s)|
    out = np.zeros((o_n, s, s, c_n, 2 * r + 1, 2 * r + 1), np.float64)
    for py in range(s):
        for dy in range(-p, p + 1):
            ey = (py + dy) // s
            for px in range(s):
                for dx in range(-p, p + 1):
                    ex = (px + dx) // s
                    out[:, py, px, :, ey + r, ex + r] += w[:, :, dy + p, dx + p]
    return out.reshape(o_n * s * s, c_n, 2 * r + 1, 2 * r + 1).astype(np.float32), r


def convert(model_json_path, d2s=False):
    model = json.load(open(model_json_path))
    if model.get("format") != "layers-model":
        raise SystemExit(f"not a TF.js layers model: format={model.get('format')}")
    cfg = model["modelTopology"]["model_config"]
    if cfg["class_name"] not in ("Functional", "Model"):
        raise SystemExit(f"unsupported model class {cfg['class_name']}")
    cfg = cfg["config"]
    weights = load_weights(model_json_path, model["weightsManifest"])
    used = set()

    nodes, inits = [], []
    tensor = {}  # layer name -> ONNX tensor name of its output
    scale = 1

    def inbound(layer):
        nodes_in = layer["inbound_nodes"]
        if len(nodes_in) != 1:
            raise SystemExit(f"layer {layer['name']}: shared layers are not supported")
        return [tensor[x[0]] for x in nodes_in[0]]

    def activation(name, act, x):
        if act in (None, "linear"):
            return x
        if act == "relu":
            out = f"{name}/relu"
            nodes.append(helper.make_node("Relu", [x], [out], name=out))
            return out
        raise SystemExit(f"unsupported activation {act} in {name}")

    consumers = {}
    for layer in cfg["layers"]:
        for node in layer["inbound_nodes"]:
            for x in node:
                consumers.setdefault(x[0], []).append(layer)
    deferred = {}  # --d2s: UpSampling2D layer name -> (its input tensor, factor)

    (input_layer,) = [l for l in cfg["input_layers"]]
    for layer in cfg["layers"]:
        cls, name, lc = layer["class_name"], layer["name"], layer["config"]
        if cls == "InputLayer":
            if name != input_layer[0]:
                raise SystemExit("more than one input layer")
            if lc["batch_input_shape"][-1] != 3:
                raise SystemExit("expected a 3-channel input")
            tensor[name] = "input"
            continue
        ins = inbound(layer)
        if cls == "Conv2D":
            if lc.get("data_format", "channels_last") != "channels_last":
                raise SystemExit(f"{name}: only channels_last is supported")
            if lc.get("groups", 1) != 1:
                raise SystemExit(f"{name}: grouped convolution not supported")
            kh, kw = lc["kernel_size"]
            sh, sw = lc["strides"]
            dh, dw = lc["dilation_rate"]
            if lc["padding"] == "same":
                (pt, pb), (pl, pr) = same_pads(kh, sh, dh), same_pads(kw, sw, dw)
            elif lc["padding"] == "valid":
                pt = pb = pl = pr = 0
            else:
                raise SystemExit(f"{name}: padding {lc['padding']}")
            k = weights[f"{name}/kernel"]  # HWIO
            used.add(f"{name}/kernel")
            if k.shape[:2] != (kh, kw) or k.shape[3] != lc["filters"]:
                raise SystemExit(f"{name}: kernel shape {k.shape} does not match the config")
            w = np.ascontiguousarray(k.transpose(3, 2, 0, 1))
            b = None
            if lc.get("use_bias", True):
                b = weights[f"{name}/bias"]
                used.add(f"{name}/bias")
            src = layer["inbound_nodes"][0][0][0]
            fold = deferred.get(src)
            if fold is not None:
                if lc["padding"] != "same" or (sh, sw, dh, dw) != (1, 1, 1, 1):
                    raise SystemExit(f"{name}: --d2s needs a stride-1, undilated 'same' conv after the upsampling")
                conv_src, s = fold
                w, r = d2s_kernel(w, s)
                if b is not None:
                    b = np.repeat(b, s * s)
                kh = kw = 2 * r + 1
                pt = pb = pl = pr = r
            else:
                conv_src = ins[0]
            wname = f"{name}/W"
            inits.append(numpy_helper.from_array(w, wname))
            conv_in = [conv_src, wname]
            if b is not None:
                inits.append(numpy_helper.from_array(b, f"{name}/B"))
                conv_in.append(f"{name}/B")
            out = f"{name}/conv"
            nodes.append(helper.make_node(
                "Conv", conv_in, [out], name=name, kernel_shape=[kh, kw], strides=[sh, sw],
                dilations=[dh, dw], pads=[pt, pl, pb, pr]))
            if fold is not None:
                nodes.append(helper.make_node("DepthToSpace", [out], [f"{name}/d2s"], name=f"{name}/d2s",
                                              blocksize=fold[1], mode="CRD"))
                out = f"{name}/d2s"
            tensor[name] = activation(name, lc.get("activation"), out)
        elif cls == "Activation":
            tensor[name] = activation(name, lc["activation"], ins[0])
        elif cls == "Add":
            acc = ins[0]
            for i, other in enumerate(ins[1:]):
                out = f"{name}/add{i}" if i < len(ins) - 2 else name
                nodes.append(helper.make_node("Add", [acc, other], [out], name=out))
                acc = out
            tensor[name] = acc
        elif cls == "Concatenate":
            nodes.append(helper.make_node("Concat", ins, [name], name=name,
                                          axis=nhwc_axis_to_nchw(lc.get("axis", -1))))
            tensor[name] = name
        elif cls == "UpSampling2D":
            if lc.get("interpolation", "nearest") != "nearest":
                raise SystemExit(f"{name}: only nearest upsampling is supported")
            fh, fw = lc["size"]
            scale *= fh
            if fh != fw:
                raise SystemExit(f"{name}: non-square upsampling")
            if d2s:
                users = consumers.get(name, [])
                if len(users) != 1 or users[0]["class_name"] != "Conv2D":
                    raise SystemExit(f"{name}: --d2s needs the upsampling to feed exactly one Conv2D")
                deferred[name] = (ins[0], fh)
                tensor[name] = None  # folded into the next convolution
                continue
            sname = f"{name}/scales"
            inits.append(numpy_helper.from_array(np.array([1, 1, fh, fw], np.float32), sname))
            # asymmetric + floor == Keras' repeat-each-pixel nearest upsampling
            nodes.append(helper.make_node(
                "Resize", [ins[0], "", sname], [name], name=name, mode="nearest",
                coordinate_transformation_mode="asymmetric", nearest_mode="floor"))
            tensor[name] = name
        else:
            raise SystemExit(f"unsupported layer {cls} ({name})")

    unused = set(weights) - used
    if unused:
        raise SystemExit(f"weights not used by any layer: {sorted(unused)}")
    (out_layer,) = cfg["output_layers"]
    nodes.append(helper.make_node("Identity", [tensor[out_layer[0]]], ["output"], name="output"))

    graph = helper.make_graph(
        nodes, "esrgan",
        [helper.make_tensor_value_info("input", TensorProto.FLOAT, ["N", 3, "H", "W"])],
        [helper.make_tensor_value_info("output", TensorProto.FLOAT,
                                       ["N", 3, f"H*{scale}", f"W*{scale}"])],
        inits)
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                          producer_name="farsight esrgan_tfjs_to_onnx.py", producer_version="1")
    m.ir_version = 8
    props = {"scale": str(scale), "input_range": "0..255 RGB NCHW", "source": cfg.get("name", "")}
    if d2s:
        props["tail"] = "conv + DepthToSpace (CRD), rewritten from nearest upsampling + conv"
    helper.set_model_props(m, props)
    onnx.checker.check_model(m, full_check=True)
    return m, scale


def run_png(onnx_path, lr):
    import onnxruntime as ort

    sess = ort.InferenceSession(onnx_path, providers=["CPUExecutionProvider"])
    out = sess.run(None, {"input": lr.transpose(2, 0, 1)[None]})[0][0]
    return out, np.clip(np.round(out), 0, 255).astype(np.int16).transpose(1, 2, 0)


def check(onnx_path, lr_png, sr_png, scale, against=None):
    from PIL import Image

    lr = np.asarray(Image.open(lr_png).convert("RGB"), np.float32)
    want = np.asarray(Image.open(sr_png).convert("RGB"), np.int16)
    raw, got = run_png(onnx_path, lr)
    if got.shape != want.shape or want.shape[:2] != (lr.shape[0] * scale, lr.shape[1] * scale):
        raise SystemExit(f"check: output shape {got.shape}, sample {want.shape}")
    diff = np.abs(got - want)
    print(f"check: {os.path.basename(sr_png)} max |diff| {int(diff.max())}, "
          f"{float((diff > 0).mean()) * 100:.3f}% of values differ by 1", file=sys.stderr)
    if diff.max() > 1:
        raise SystemExit("check: converted model does not reproduce the sample")
    if against:
        ref_raw, ref = run_png(against, lr)
        d = np.abs(got - ref)
        print(f"check: against {os.path.basename(against)} max |diff| {int(d.max())} grey levels "
              f"(raw float max {float(np.abs(raw - ref_raw).max()):.2e}), "
              f"{float((d > 0).mean()) * 100:.4f}% of values differ", file=sys.stderr)
        if d.max() > 1:
            raise SystemExit(f"check: output differs from {against} by more than 1 grey level")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("model_json")
    ap.add_argument("output")
    ap.add_argument("--d2s", action="store_true",
                    help="rewrite upsampling + conv as conv + DepthToSpace (same output)")
    ap.add_argument("--check", nargs=2, metavar=("LR_PNG", "SR_PNG"))
    ap.add_argument("--against", metavar="REF_ONNX", help="with --check: also match REF_ONNX within 1 level")
    a = ap.parse_args()
    if a.against and not a.check:
        ap.error("--against needs --check")
    m, scale = convert(a.model_json, d2s=a.d2s)
    onnx.save(m, a.output)
    if a.check:
        check(a.output, a.check[0], a.check[1], scale, a.against)


if __name__ == "__main__":
    main()
