#!/usr/bin/env python3
"""Replay a KITTI object folder through a running farsight sidecar over gRPC (DetectStream).

Frames with image_3/<id>.png are sent as stereo pairs (both PNGs as they are on disk). Frames
without a right view are sent as RGB-D: the left PNG plus a uint16 depth PNG (metres * 256,
0 = unknown) projected here, with numpy, from velodyne/<id>.bin through
P2 · R0_rect · Tr_velo_to_cam, the nearest point per pixel (what `farsight detect --kitti` does).
A frame with neither is skipped, with a note on stderr.

Prints one JSON line per answered frame on stdout, then a summary on stderr:

    {"frame": "000107", "input": "stereo", "mode": "dynamic", "detections": 12, "far": 5,
     "sr_tiles": 3, "total_ms": 702.1, "nearest_m": 8.4}

The gRPC stubs are generated from proto/ by deploy/python-client.sh (set-up) into
$FARSIGHT_CACHE/python-stubs; they are never committed. Run with the set-up venv:

    bash deploy/setup.sh
    ~/.cache/farsight/venv-client/bin/python examples/python/farsight_client.py \
        --server 127.0.0.1:50051 --kitti ../shared/data/kitti/object --mode dynamic
"""

import argparse
import io
import json
import os
import sys
import time
from pathlib import Path


def cache_dir() -> Path:
    """The set-up cache, as deploy/models.sh and the Rust side resolve it."""
    if os.environ.get("FARSIGHT_CACHE"):
        return Path(os.environ["FARSIGHT_CACHE"])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "farsight"


def import_stubs(stubs: Path):
    if not (stubs / "farsight" / "v1" / "perception_pb2_grpc.py").is_file():
        sys.exit(f"error: no gRPC stubs in {stubs} (run deploy/setup.sh, or deploy/python-client.sh)")
    sys.path.insert(0, str(stubs))
    from farsight.v1 import perception_pb2, perception_pb2_grpc  # noqa: E402

    return perception_pb2, perception_pb2_grpc


# ---- KITTI ------------------------------------------------------------------------------
def read_calib(path: Path) -> dict:
    """The matrices of a KITTI object calib file, as numpy arrays."""
    import numpy as np

    keys = {}
    for line in path.read_text().splitlines():
        if ":" not in line:
            continue
        k, v = line.split(":", 1)
        vals = v.split()
        if vals:
            keys[k.strip()] = np.array([float(x) for x in vals], dtype=np.float64)
    for k in ("P2", "P3"):
        if k not in keys or keys[k].size != 12:
            raise ValueError(f"{path}: missing or malformed {k}")
    r0 = keys.get("R0_rect", keys.get("R_rect"))
    tr = keys.get("Tr_velo_to_cam", keys.get("Tr_velo_cam"))
    return {
        "P2": keys["P2"].reshape(3, 4),
        "P3": keys["P3"].reshape(3, 4),
        "R0": r0.reshape(3, 3) if r0 is not None and r0.size == 9 else np.eye(3),
        "Tr": tr.reshape(3, 4) if tr is not None and tr.size == 12 else None,
    }


def calibration(c: dict) -> dict:
    """fx = P2[0,0], fy = P2[1,1], cx = P2[0,2], cy = P2[1,2], baseline = (P2[0,3] - P3[0,3]) / fx."""
    p2, p3 = c["P2"], c["P3"]
    fx = float(p2[0, 0])
    return {
        "fx": fx,
        "fy": float(p2[1, 1]),
        "cx": float(p2[0, 2]),
        "cy": float(p2[1, 2]),
        "baseline_m": float((p2[0, 3] - p3[0, 3]) / fx),
    }


def velodyne_depth_png(bin_path: Path, c: dict, width: int, height: int) -> bytes:
    """Projects a Velodyne scan into a width x height uint16 depth PNG (metres * 256)."""
    import numpy as np
    from PIL import Image

    if c["Tr"] is None:
        raise ValueError("calib has no Tr_velo_to_cam")
    pts = np.fromfile(bin_path, dtype="<f4")
    if pts.size % 4:
        raise ValueError(f"{bin_path}: size is not a multiple of 16 bytes")
    xyz1 = np.c_[pts.reshape(-1, 4)[:, :3].astype(np.float64), np.ones(pts.size // 4)]
    cam = c["R0"] @ (c["Tr"] @ xyz1.T)  # 3 x N, rectified camera frame
    cam = cam[:, cam[2] > 0.5]  # in front of the camera
    uvw = c["P2"] @ np.r_[cam, np.ones((1, cam.shape[1]))]
    w = uvw[2]
    keep = w > 0
    # Round half away from zero, like Rust's f64::round on the server side.
    u = (np.sign(uvw[0, keep]) * np.floor(np.abs(uvw[0, keep] / w[keep]) + 0.5)).astype(np.int64)
    v = (np.sign(uvw[1, keep]) * np.floor(np.abs(uvw[1, keep] / w[keep]) + 0.5)).astype(np.int64)
    d = w[keep].astype(np.float32)
    inside = (u >= 0) & (v >= 0) & (u < width) & (v < height)
    u, v, d = u[inside], v[inside], d[inside]
    depth = np.full(height * width, np.inf, dtype=np.float32)
    np.minimum.at(depth, v * width + u, d)  # nearest point per pixel
    depth[np.isinf(depth)] = 0.0
    png16 = np.clip(np.rint(depth.astype(np.float64) * 256.0), 0, 65535).astype(np.uint16)
    buf = io.BytesIO()
    Image.fromarray(png16.reshape(height, width)).save(buf, format="PNG")
    return buf.getvalue()


def png_size(path: Path) -> tuple:
    from PIL import Image

    with Image.open(path) as im:
        return im.size  # (width, height)


def frame_ids(kitti: Path, wanted) -> list:
    ids = sorted(p.stem for p in (kitti / "image_2").glob("*.png"))
    if wanted:
        missing = [i for i in wanted if i not in ids]
        if missing:
            sys.exit(f"error: frames not in {kitti}/image_2: {', '.join(missing)}")
        ids = [i for i in ids if i in wanted]
    return ids


def requests(pb, kitti: Path, ids: list, args, kinds: dict):
    """DetectRequests, built lazily (the server reads the next one only after answering)."""
    for fid in ids:
        left = kitti / "image_2" / f"{fid}.png"
        right = kitti / "image_3" / f"{fid}.png"
        velo = kitti / "velodyne" / f"{fid}.bin"
        try:
            c = read_calib(kitti / "calib" / f"{fid}.txt")
            req = pb.DetectRequest(
                camera_id=args.camera_id,
                frame_id=fid,
                left=pb.Image(encoded=left.read_bytes()),
                calibration=pb.Calibration(**calibration(c)),
                options=pb.DetectOptions(mode=args.mode, min_score=args.min_score),
            )
            if right.is_file():
                req.right.encoded = right.read_bytes()
                kinds[fid] = "stereo"
            elif velo.is_file():
                w, h = png_size(left)
                req.depth.png_u16 = velodyne_depth_png(velo, c, w, h)
                kinds[fid] = "rgbd"
            else:
                print(f"skipped {fid}: neither image_3 nor velodyne", file=sys.stderr)
                continue
        except (OSError, ValueError) as e:
            print(f"skipped {fid}: {e}", file=sys.stderr)
            continue
        yield req


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--server", default="127.0.0.1:50051", help="the sidecar's gRPC address HOST:PORT")
    ap.add_argument("--kitti", required=True, type=Path, help="KITTI object folder (image_2, image_3, calib, velodyne)")
    ap.add_argument("--frames", default="", help="comma-separated frame ids (default: all in image_2)")
    ap.add_argument("--mode", default="", help='baseline|near|sahi|full-sr|static|dynamic ("" = the server\'s default)')
    ap.add_argument("--camera-id", default="python-client")
    ap.add_argument("--min-score", type=float, default=0.0)
    ap.add_argument("--connect-timeout", type=float, default=30.0, help="seconds to wait for the channel")
    ap.add_argument("--stubs", type=Path, default=Path(os.environ.get("FARSIGHT_PY_STUBS") or cache_dir() / "python-stubs"))
    args = ap.parse_args()

    pb, pb_grpc = import_stubs(args.stubs)
    import grpc

    ids = frame_ids(args.kitti, [f for f in args.frames.split(",") if f])
    if not ids:
        sys.exit(f"error: no frames in {args.kitti}/image_2")
    channel = grpc.insecure_channel(
        args.server,
        options=[("grpc.max_send_message_length", 64 << 20), ("grpc.max_receive_message_length", 64 << 20)],
    )
    try:
        grpc.channel_ready_future(channel).result(timeout=args.connect_timeout)
    except grpc.FutureTimeoutError:
        sys.exit(f"error: no gRPC server at {args.server} within {args.connect_timeout:g} s")
    stub = pb_grpc.PerceptionStub(channel)
    kinds = {}
    far = pb.Branch.Value("BRANCH_FAR")
    answered = 0
    t0 = time.monotonic()
    try:
        for r in stub.DetectStream(requests(pb, args.kitti, ids, args, kinds)):
            dists = [d.distance_m for d in r.detections if d.HasField("distance_m")]
            print(
                json.dumps(
                    {
                        "frame": r.frame_id,
                        "input": kinds.get(r.frame_id, "?"),
                        "mode": r.mode,
                        "detections": len(r.detections),
                        "far": sum(1 for d in r.detections if d.branch == far),
                        "sr_tiles": len(r.tiles),
                        "total_ms": round(r.timings.total_ms, 1),
                        "nearest_m": round(min(dists), 1) if dists else None,
                    }
                ),
                flush=True,
            )
            answered += 1
    except grpc.RpcError as e:
        print(f"error: DetectStream: {e.code().name}: {e.details()}", file=sys.stderr)
        return 1
    finally:
        channel.close()
    n_rgbd = sum(1 for k in kinds.values() if k == "rgbd")
    print(
        f"{answered} frames answered ({len(kinds) - n_rgbd} stereo, {n_rgbd} RGB-D from velodyne, "
        f"{len(ids) - len(kinds)} skipped) in {time.monotonic() - t0:.1f} s",
        file=sys.stderr,
    )
    return 0 if answered == len(kinds) else 1


if __name__ == "__main__":
    sys.exit(main())
