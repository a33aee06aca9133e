"""Recordings for tests/recordings.rs, made and read with third-party writers and readers.

Runs in the set-up's venv ($CACHE/venv-mcap, deploy/mcap-tools.sh): PyPI `mcap` +
`mcap-ros2-support` write ROS 2 bags, `foxglove-sdk` writes Foxglove-schema recordings, Debian's
`ffmpeg` (libx265/libx264) encodes video; `mcap` + `foxglove-schemas-protobuf` read outputs back.
Input: a KITTI odometry sequence folder (image_2/, image_3/, calib.txt, times.txt).

  mcap_tool.py ros2 SEQ OUT [--frames N] [--variant V] [--raw]
  mcap_tool.py foxglove SEQ OUT [--frames N]
  mcap_tool.py video SEQ OUT [--frames N] [--codec h265|h264] [--work DIR]
  mcap_tool.py ros2-raw DIR OUT   (DIR/left/*.png, DIR/right/*.png and DIR/cameras.json: raw pairs
                                   and their CameraInfo K, D, R, P on /stereo/*/image_raw/compressed)
  mcap_tool.py read FILE          (prints a JSON summary of an annotated output)

Variants of `ros2`: normal, one-camera, mismatched (right stamps of pairs 2 and 3 are 40 ms
late), unknown-encoding (pair 1's left image declares an encoding no one reads), missing-calibration
(no CameraInfo before pair 2), info-after (each image followed by its CameraInfo of the same stamp, as
camera drivers often publish them), truncated (the file cut at 60 % of its size); rgbd32 / rgbd16: one
colour camera and a depth topic (32FC1 metres / 16UC1 millimetres) instead of a right camera.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

BASE_NS = 1_700_000_000 * 1_000_000_000
# The right camera's stamps lag the left's by 1 ms: inside the default 5 ms sync tolerance.
RIGHT_LAG_NS = 1_000_000

TIME = "int32 sec\nuint32 nanosec\n"
HEADER = "builtin_interfaces/Time stamp\nstring frame_id\n"
SEP = "=" * 80 + "\n"


def msgdef(body, *deps):
    text = body
    for name, dep in (("std_msgs/Header", HEADER), ("builtin_interfaces/Time", TIME)) + deps:
        text += SEP + "MSG: " + name + "\n" + dep
    return text


COMPRESSED_IMAGE = msgdef("std_msgs/Header header\nstring format\nuint8[] data\n")
IMAGE = msgdef(
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n"
)
CAMERA_INFO = msgdef(
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
    "float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n"
    "sensor_msgs/RegionOfInterest roi\n",
    (
        "sensor_msgs/RegionOfInterest",
        "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify\n",
    ),
)


class Sequence:
    """A KITTI odometry sequence: stamps, images and the stereo calibration in ROS convention."""

    def __init__(self, root, frames):
        self.root = root
        with open(os.path.join(root, "times.txt")) as f:
            times = [float(line) for line in f if line.strip()]
        self.ids = sorted(n[:-4] for n in os.listdir(os.path.join(root, "image_2")) if n.endswith(".png"))[:frames]
        self.stamps = [BASE_NS + round(times[i] * 1e9) for i in range(len(self.ids))]
        calib = {}
        with open(os.path.join(root, "calib.txt")) as f:
            for line in f:
                key, _, values = line.partition(":")
                calib[key.strip()] = [float(v) for v in values.split()]
        p2, p3 = calib["P2"], calib["P3"]
        # ROS stereo convention: the left camera's Tx = 0, the right's Tx = -fx * baseline.
        self.p_left = p2[:3] + [0.0] + p2[4:7] + [0.0] + p2[8:11] + [0.0]
        self.p_right = p3[:3] + [p3[3] - p2[3]] + p3[4:7] + [0.0] + p3[8:11] + [0.0]
        self.k = [p2[0], 0.0, p2[2], 0.0, p2[5], p2[6], 0.0, 0.0, 1.0]
        self.width, self.height = 1241, 376

    def png(self, side, i):
        with open(os.path.join(self.root, "image_2" if side == "left" else "image_3", self.ids[i] + ".png"), "rb") as f:
            return f.read()

    def bgr(self, side, i):
        path = os.path.join(self.root, "image_2" if side == "left" else "image_3", self.ids[i] + ".png")
        out = subprocess.run(
            ["ffmpeg", "-loglevel", "error", "-i", path, "-f", "rawvideo", "-pix_fmt", "bgr24", "-"],
            check=True,
            capture_output=True,
        )
        return out.stdout


def ros_time(ns):
    return {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}


def write_ros2(args):
    from mcap_ros2.writer import Writer

    if args.variant.startswith("rgbd"):
        return write_rgbd(args)
    seq = Sequence(args.seq, args.frames)
    v = args.variant
    with open(args.out, "wb") as f:
        w = Writer(f)
        img_schema = w.register_msgdef("sensor_msgs/msg/Image", IMAGE) if args.raw else w.register_msgdef(
            "sensor_msgs/msg/CompressedImage", COMPRESSED_IMAGE
        )
        info_schema = w.register_msgdef("sensor_msgs/msg/CameraInfo", CAMERA_INFO)
        sides = ["left"] if v == "one-camera" else ["left", "right"]
        topic = "/stereo/{}/image_raw" if args.raw else "/stereo/{}/image_raw/compressed"
        for i in range(len(seq.ids)):
            for side in sides:
                stamp = seq.stamps[i] + (RIGHT_LAG_NS if side == "right" else 0)
                if side == "right" and v == "mismatched" and i in (2, 3):
                    stamp += 40_000_000
                header = {"stamp": ros_time(stamp), "frame_id": "stereo_" + side}
                info = None
                if not (v == "missing-calibration" and i < 2):
                    info = {
                        "header": header,
                        "height": seq.height,
                        "width": seq.width,
                        "distortion_model": "plumb_bob",
                        "d": [0.0] * 5,
                        "k": seq.k,
                        "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                        "p": seq.p_left if side == "left" else seq.p_right,
                        "binning_x": 0,
                        "binning_y": 0,
                        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
                    }
                if info is not None and v != "info-after":
                    w.write_message(f"/stereo/{side}/camera_info", info_schema, info, log_time=stamp, publish_time=stamp)
                unknown = v == "unknown-encoding" and i == 1 and side == "left"
                if args.raw:
                    msg = {
                        "header": header,
                        "height": seq.height,
                        "width": seq.width,
                        "encoding": "yuv422" if unknown else "bgr8",
                        "is_bigendian": 0,
                        "step": seq.width * 3,
                        "data": seq.bgr(side, i),
                    }
                else:
                    msg = {"header": header, "format": "webp" if unknown else "png", "data": seq.png(side, i)}
                w.write_message(topic.format(side), img_schema, msg, log_time=stamp, publish_time=stamp)
                if info is not None and v == "info-after":
                    w.write_message(f"/stereo/{side}/camera_info", info_schema, info, log_time=stamp, publish_time=stamp)
        w.finish()
    if v == "truncated":
        size = os.path.getsize(args.out)
        with open(args.out, "r+b") as f:
            f.truncate(int(size * 0.6))


def write_rgbd(args):
    """A colour camera with a depth camera aligned to it (constant 30 m: 32FC1 metres or 16UC1 mm)."""
    from array import array

    from mcap_ros2.writer import Writer

    seq = Sequence(args.seq, args.frames)
    n = seq.width * seq.height
    if args.variant == "rgbd16":
        encoding, step, depth = "16UC1", seq.width * 2, array("H", [30000]) * n
    else:
        encoding, step, depth = "32FC1", seq.width * 4, array("f", [30.0]) * n
    with open(args.out, "wb") as f:
        w = Writer(f)
        img = w.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED_IMAGE)
        raw = w.register_msgdef("sensor_msgs/msg/Image", IMAGE)
        info = w.register_msgdef("sensor_msgs/msg/CameraInfo", CAMERA_INFO)
        for i in range(len(seq.ids)):
            stamp = seq.stamps[i]
            header = {"stamp": ros_time(stamp), "frame_id": "camera_color"}
            w.write_message("/camera/color/camera_info", info, {
                "header": header, "height": seq.height, "width": seq.width, "distortion_model": "plumb_bob",
                "d": [0.0] * 5, "k": seq.k, "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "p": seq.p_left,
                "binning_x": 0, "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}}, log_time=stamp)
            w.write_message("/camera/color/image_raw/compressed", img,
                            {"header": header, "format": "png", "data": seq.png("left", i)}, log_time=stamp)
            w.write_message("/camera/depth/image_raw", raw, {
                "header": {"stamp": ros_time(stamp + RIGHT_LAG_NS), "frame_id": "camera_color"},
                "height": seq.height, "width": seq.width, "encoding": encoding, "is_bigendian": 0, "step": step,
                "data": depth.tobytes()}, log_time=stamp)
        w.finish()


def calibration(seq, side, stamp):
    from foxglove.messages import CameraCalibration, Timestamp

    return CameraCalibration(
        timestamp=Timestamp(stamp // 1_000_000_000, stamp % 1_000_000_000),
        frame_id="cam_" + side,
        width=seq.width,
        height=seq.height,
        distortion_model="plumb_bob",
        D=[0.0] * 5,
        K=seq.k,
        R=[1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
        P=seq.p_left if side == "left" else seq.p_right,
    )


def write_foxglove(args):
    import foxglove
    from foxglove.channels import CameraCalibrationChannel, CompressedImageChannel
    from foxglove.messages import CompressedImage, Timestamp

    seq = Sequence(args.seq, args.frames)
    with foxglove.open_mcap(args.out, allow_overwrite=True):
        images = {s: CompressedImageChannel(f"/cam_{s}/image") for s in ("left", "right")}
        calibs = {s: CameraCalibrationChannel(f"/cam_{s}/calibration") for s in ("left", "right")}
        for i in range(len(seq.ids)):
            for side in ("left", "right"):
                stamp = seq.stamps[i] + (RIGHT_LAG_NS if side == "right" else 0)
                ts = Timestamp(stamp // 1_000_000_000, stamp % 1_000_000_000)
                calibs[side].log(calibration(seq, side, stamp), log_time=stamp)
                images[side].log(
                    CompressedImage(timestamp=ts, frame_id="cam_" + side, data=seq.png(side, i), format="png"),
                    log_time=stamp,
                )


def encode(seq, side, codec, work):
    """Per-frame packets of the side's images, encoded by ffmpeg (default quality, no B-frames:
    Foxglove's CompressedVideo has none; 1240 px wide: 4:2:0 needs an even width)."""
    out = os.path.join(work, f"{side}-{codec}")
    os.makedirs(out, exist_ok=True)
    folder = os.path.join(seq.root, "image_2" if side == "left" else "image_3")
    lib, params = ("libx265", "-x265-params") if codec == "h265" else ("libx264", "-x264-params")
    subprocess.run(
        ["ffmpeg", "-loglevel", "error", "-y", "-framerate", "10", "-start_number", str(int(seq.ids[0])),
         "-i", os.path.join(folder, "%06d.png"), "-vf", "crop=1240:376:0:0",
         "-frames:v", str(len(seq.ids)), "-c:v", lib, "-pix_fmt", "yuv420p", params, "bframes=0:log-level=error",
         "-f", "image2", os.path.join(out, "%06d." + codec)],
        check=True,
    )
    packets = []
    for i in range(len(seq.ids)):
        with open(os.path.join(out, f"{i + 1:06d}.{codec}"), "rb") as f:
            packets.append(f.read())
    return packets


def write_video(args):
    import foxglove
    from foxglove.channels import CameraCalibrationChannel, CompressedVideoChannel
    from foxglove.messages import CompressedVideo, Timestamp

    seq = Sequence(args.seq, args.frames)
    work = args.work or tempfile.mkdtemp(prefix="farsight-video-")
    packets = {s: encode(seq, s, args.codec, work) for s in ("left", "right")}
    sizes = {s: sum(len(p) for p in packets[s]) for s in packets}
    with foxglove.open_mcap(args.out, allow_overwrite=True):
        videos = {s: CompressedVideoChannel(f"/cam_{s}/video") for s in ("left", "right")}
        calibs = {s: CameraCalibrationChannel(f"/cam_{s}/calibration") for s in ("left", "right")}
        for i in range(len(seq.ids)):
            for side in ("left", "right"):
                stamp = seq.stamps[i] + (RIGHT_LAG_NS if side == "right" else 0)
                ts = Timestamp(stamp // 1_000_000_000, stamp % 1_000_000_000)
                calibs[side].log(calibration(seq, side, stamp), log_time=stamp)
                videos[side].log(
                    CompressedVideo(timestamp=ts, frame_id="cam_" + side, data=packets[side][i], format=args.codec),
                    log_time=stamp,
                )
    png = sum(len(seq.png(s, i)) for s in ("left", "right") for i in range(len(seq.ids)))
    print(json.dumps({"video_bytes": sizes, "png_bytes": png}))


def write_ros2_raw(args):
    """Unrectified pairs made by the test (DIR/left/<n>.png, DIR/right/<n>.png, in name order) with
    the cameras of DIR/cameras.json ({"stamps": [ns, ...], "left": {width, height,
    distortion_model, d, k, r, p}, "right": {...}}), as a camera driver records them."""
    from mcap_ros2.writer import Writer

    with open(os.path.join(args.dir, "cameras.json")) as f:
        cams = json.load(f)
    files = {s: sorted(os.listdir(os.path.join(args.dir, s))) for s in ("left", "right")}
    with open(args.out, "wb") as f:
        w = Writer(f)
        img_schema = w.register_msgdef("sensor_msgs/msg/CompressedImage", COMPRESSED_IMAGE)
        info_schema = w.register_msgdef("sensor_msgs/msg/CameraInfo", CAMERA_INFO)
        for i, stamp0 in enumerate(cams["stamps"]):
            for side in ("left", "right"):
                c = cams[side]
                stamp = stamp0 + (RIGHT_LAG_NS if side == "right" else 0)
                header = {"stamp": ros_time(stamp), "frame_id": "stereo_" + side}
                info = {
                    "header": header,
                    "height": c["height"],
                    "width": c["width"],
                    "distortion_model": c["distortion_model"],
                    "d": c["d"],
                    "k": c["k"],
                    "r": c["r"],
                    "p": c["p"],
                    "binning_x": 0,
                    "binning_y": 0,
                    "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
                }
                w.write_message(f"/stereo/{side}/camera_info", info_schema, info, log_time=stamp, publish_time=stamp)
                with open(os.path.join(args.dir, side, files[side][i]), "rb") as img:
                    data = img.read()
                msg = {"header": header, "format": "png", "data": data}
                w.write_message(f"/stereo/{side}/image_raw/compressed", img_schema, msg, log_time=stamp, publish_time=stamp)
        w.finish()


def read(args):
    from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
    from mcap.reader import make_reader

    out = {"channels": {}, "annotations": [], "detections": [], "decisions": [], "images": []}
    with open(args.file, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        for ch in summary.channels.values():
            schema = summary.schemas.get(ch.schema_id)
            out["channels"][ch.topic] = {
                "schema": schema.name if schema else "",
                "encoding": ch.message_encoding,
                "count": summary.statistics.channel_message_counts.get(ch.id, 0),
            }
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if channel.topic == "/farsight/annotations":
                a = ImageAnnotations.FromString(message.data)
                out["annotations"].append(
                    {
                        "log_time": message.log_time,
                        "stamp_ns": a.timestamp.seconds * 1_000_000_000 + a.timestamp.nanos,
                        "points": len(a.points),
                        "meta": {kv.key: kv.value for kv in a.metadata},
                        "texts": [t.text for t in a.texts],
                        "boxes": [[[p.x, p.y] for p in pa.points] for pa in a.points],
                    }
                )
            elif channel.topic == "/farsight/detections":
                out["detections"].append({"log_time": message.log_time, **json.loads(message.data)})
            elif channel.topic == "/farsight/decision":
                out["decisions"].append({"log_time": message.log_time, **json.loads(message.data)})
            elif schema is not None and schema.name.endswith(("CompressedImage", "RawImage", "CompressedVideo", "msg/Image")):
                out["images"].append({"topic": channel.topic, "log_time": message.log_time, "bytes": len(message.data)})
    print(json.dumps(out))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("ros2", "foxglove", "video"):
        p = sub.add_parser(name)
        p.add_argument("seq")
        p.add_argument("out")
        p.add_argument("--frames", type=int, default=20)
        if name == "ros2":
            p.add_argument("--variant", default="normal")
            p.add_argument("--raw", action="store_true")
        if name == "video":
            p.add_argument("--codec", default="h265", choices=["h265", "h264"])
            p.add_argument("--work")
    p = sub.add_parser("ros2-raw")
    p.add_argument("dir")
    p.add_argument("out")
    p = sub.add_parser("read")
    p.add_argument("file")
    args = ap.parse_args()
    {"ros2": write_ros2, "foxglove": write_foxglove, "video": write_video, "ros2-raw": write_ros2_raw, "read": read}[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
