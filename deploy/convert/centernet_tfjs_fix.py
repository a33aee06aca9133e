#!/usr/bin/env python3
"""Make the CenterNet TF.js graph model of @vladmandic/human loadable by TF 2.15 / tf2onnx.

The graph JSON was written by an old TF.js converter; newer TensorFlow op definitions
require attributes that its nodes lack. This rewrites the JSON so that
  * every `_FusedConv2D` node has `TArgs` = [DT_FLOAT] * num_args, and
  * every node gets the default value of each attribute that its op definition declares
    with a default but the node omits (e.g. `TopKV2.index_type`), taken from TensorFlow's
    op-definition registry.
Ops unknown to TensorFlow (TF.js-only fused ops such as FusedDepthwiseConv2dNative, which
tf2onnx handles itself) are left as they are.

    centernet_tfjs_fix.py in/centernet.json out/centernet.json

Run it in the TensorFlow venv. The weights file (centernet.bin) must sit next to the output.
"""
import collections
import json
import sys

import tensorflow as tf  # noqa: F401  (registers the op definitions)
from google.protobuf import json_format
from tensorflow.python.framework import op_def_registry


def fix_nodes(nodes, added, unknown):
    for node in nodes:
        op = node["op"]
        attrs = node.setdefault("attr", {})
        if op == "_FusedConv2D" and "TArgs" not in attrs:
            n = int(attrs.get("num_args", {}).get("i", 0))
            attrs["TArgs"] = {"list": {"type": ["DT_FLOAT"] * n}}
            added[f"{op}.TArgs"] += 1
        op_def = op_def_registry.get(op)
        if op_def is None:
            unknown[op] += 1
            continue
        for a in op_def.attr:
            if a.name not in attrs and a.HasField("default_value"):
                attrs[a.name] = json_format.MessageToDict(a.default_value)
                added[f"{op}.{a.name}"] += 1


def main():
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    src, dst = sys.argv[1:]
    model = json.load(open(src))
    topo = model["modelTopology"]
    added, unknown = collections.Counter(), collections.Counter()
    fix_nodes(topo.get("node", []), added, unknown)
    for fn in topo.get("library", {}).get("function", []):
        fix_nodes(fn.get("nodeDef", []), added, unknown)
    with open(dst, "w") as f:
        json.dump(model, f)
    for k, v in sorted(added.items()):
        print(f"added {k} to {v} node(s)")
    for k, v in sorted(unknown.items()):
        print(f"left {v} node(s) of op {k} (not a TensorFlow op) unchanged")


if __name__ == "__main__":
    main()
