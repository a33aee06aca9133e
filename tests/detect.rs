//! The detector decoders on real models and real photos, checked against boxes obtained
//! independently: with the Python onnxruntime API (`deploy/convert/*_reference.py`, stored in
//! `tests/fixtures/`), and for the CenterNet heads against the model's own built-in top-100.
//! Input sizes (native, wide, stretch) map boxes back onto the labelled objects of a KITTI frame;
//! settings a model cannot take are refused by name.

mod common;

use farsight::frame::BBox;
use farsight::frame::Scored;
use farsight::image_io;
use farsight::stages::detect::{Detector, DetectorConfig, OutputLayout, Resize};
use opencv::prelude::*;
use serde_json::Value;

fn reference(file: &str) -> Value {
    let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(file);
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

fn ref_boxes(v: &Value, image: &str) -> Vec<(BBox, f32, u32)> {
    v[image]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| {
            let b: Vec<f32> = d["box"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap() as f32).collect();
            (
                BBox::new(b[0], b[1], b[2], b[3]),
                d["score"].as_f64().unwrap() as f32,
                d["class_id"].as_u64().unwrap() as u32,
            )
        })
        .collect()
}

/// Every reference box has a detection of the same class at IoU ≥ 0.9 and a close score, and
/// there are no extra detections.
fn assert_matches(got: &[Scored], want: &[(BBox, f32, u32)], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: got {got:?}, want {want:?}");
    for (b, s, c) in want {
        let best = got
            .iter()
            .filter(|g| g.class_id == *c)
            .map(|g| (g.bbox.iou(b), g.score))
            .max_by(|a, b| a.0.total_cmp(&b.0));
        let (iou, score) = best.unwrap_or((0.0, 0.0));
        assert!(iou >= 0.9, "{what}: reference {b:?} best IoU {iou}; got {got:?}");
        assert!((score - s).abs() < 0.03, "{what}: reference score {s}, got {score}");
    }
}

#[test]
fn ultralytics_yolov8_export_finds_the_people_in_real_photos() {
    if !common::require_models("ultralytics_yolov8_export_finds_the_people_in_real_photos", &["yolov8-fall.onnx"]) {
        return;
    }
    let cfg = DetectorConfig {
        model: common::cached("models/yolov8-fall.onnx").display().to_string(),
        conf_threshold: 0.25,
        iou_threshold: 0.45,
        classes: Vec::new(),
        ..Default::default()
    };
    let det = Detector::new("detect.far", &cfg, &common::config().runtime, "").unwrap();
    assert_eq!(
        det.layout(),
        &OutputLayout::YoloRaw {
            output: "output0".into(),
            num_classes: 2
        }
    );
    // Names and input size come from the ONNX metadata.
    assert_eq!(det.class_names(), ["Normal", "Fall"]);
    assert_eq!((det.preprocess().width, det.preprocess().height), (640, 640));
    assert!(det.preprocess().center && det.preprocess().pad_value == 114.0);
    let refs = reference("yolo_reference.json");
    for image in ["bus.jpg", "zidane.jpg"] {
        let img = image_io::read_image("left", &common::cached(&format!("assets/{image}")), 4096).unwrap();
        let got = det.detect(&img).unwrap();
        assert_matches(&got, &ref_boxes(&refs, image), image);
        if image == "bus.jpg" {
            // Both classes are people: each box on one of the photo's, the three whole ones found.
            let found = assert_on_ground_truth(&got.iter().collect::<Vec<_>>(), &BUS_PEOPLE, "bus.jpg (YOLOv8)");
            assert!(
                found.iter().take(3).all(|&f| f),
                "bus.jpg: a whole person missed: {found:?}; {got:?}"
            );
        }
    }
}

#[test]
fn yolo_class_filter_must_name_model_classes() {
    if !common::require_models("yolo_class_filter_must_name_model_classes", &["yolov8-fall.onnx"]) {
        return;
    }
    let cfg = DetectorConfig {
        model: common::cached("models/yolov8-fall.onnx").display().to_string(),
        ..Default::default()
    };
    // The default filter names COCO classes; this model has Normal/Fall.
    let err = Detector::new("detect.far", &cfg, &common::config().runtime, "")
        .unwrap_err()
        .to_string();
    assert!(err.contains("detect.far.classes") && err.contains("Normal"), "{err}");
}

#[test]
fn centernet_end_to_end_layout_matches_reference() {
    if !common::require_models("centernet_end_to_end_layout_matches_reference", &["centernet.onnx"]) {
        return;
    }
    let cfg = DetectorConfig {
        resize: "stretch".into(),
        classes: Vec::new(),
        ..Default::default()
    };
    let det = Detector::new("detect.far", &cfg, &common::config().runtime, "").unwrap();
    assert_eq!(det.layout().kind(), "end2end");
    assert_eq!(det.class_names().len(), 80);
    // The model keeps duplicates; the reference's own NMS (deploy/convert/refcommon.py,
    // `centernet_reference.py --nms 0.5`, the detector's iou_threshold) removes them.
    let refs = reference("centernet_reference_nms.json");
    let img = image_io::read_image("left", &common::cached("assets/bus.jpg"), 4096).unwrap();
    let got = det.detect(&img).unwrap();
    assert_matches(&got, &ref_boxes(&refs, "bus.jpg"), "bus.jpg");
    // Against the photo itself: every person box is on one of its people, and the three whole
    // people are found (CenterNet calls the fourth, cut by the left edge, a dog).
    let people: Vec<&Scored> = got.iter().filter(|g| det.class_name(g.class_id) == "person").collect();
    let found = assert_on_ground_truth(&people, &BUS_PEOPLE, "bus.jpg persons");
    assert!(
        found.iter().take(3).all(|&f| f),
        "bus.jpg: a whole person missed: {found:?}; {people:?}"
    );
    let buses: Vec<&Scored> = got.iter().filter(|g| det.class_name(g.class_id) == "bus").collect();
    assert_eq!(assert_on_ground_truth(&buses, &[BUS_BUS], "bus.jpg bus"), [true]);
}

/// The people of `assets/bus.jpg` (810×1080, Ultralytics' sample photo), boxed by hand on a 50-px
/// grid drawn over it (x1, y1, x2, y2; about ±10 px): the man in the light coat, the man in the
/// dark coat, the person walking out at the right edge, and the person cut by the left edge
/// (about 75 px of them in view).
const BUS_PEOPLE: [[f32; 4]; 4] = [
    [50.0, 398.0, 245.0, 905.0],
    [222.0, 405.0, 345.0, 860.0],
    [668.0, 395.0, 810.0, 880.0],
    [0.0, 550.0, 78.0, 875.0],
];
/// The bus of `assets/bus.jpg`, boxed the same way.
const BUS_BUS: [f32; 4] = [10.0, 228.0, 805.0, 760.0];

/// Each of `got` lies on a different ground-truth box (IoU ≥ 0.5, greedy by score); which of
/// `truth` were found.
fn assert_on_ground_truth(got: &[&Scored], truth: &[[f32; 4]], what: &str) -> Vec<bool> {
    let mut found = vec![false; truth.len()];
    let mut got = got.to_vec();
    got.sort_by(|a, b| b.score.total_cmp(&a.score));
    for g in got {
        let best = (0..truth.len())
            .filter(|&i| !found[i])
            .map(|i| (i, g.bbox.iou(&BBox::new(truth[i][0], truth[i][1], truth[i][2], truth[i][3]))))
            .max_by(|a, b| a.1.total_cmp(&b.1));
        match best {
            Some((i, iou)) if iou >= 0.5 => found[i] = true,
            _ => panic!("{what}: {g:?} is on none of the ground truth {truth:?} (best {best:?}; found {found:?})"),
        }
    }
    found
}

#[test]
fn missing_and_corrupt_models_are_clear_errors() {
    let rt = common::config().runtime;
    let cfg = DetectorConfig {
        model: "/nonexistent/model.onnx".into(),
        ..Default::default()
    };
    let err = Detector::new("detect.far", &cfg, &rt, "").unwrap_err().to_string();
    assert!(err.contains("/nonexistent/model.onnx") && err.contains("not found"), "{err}");
    let bad = std::env::temp_dir().join(format!("farsight-corrupt-{}.onnx", std::process::id()));
    std::fs::write(&bad, b"this is not an onnx model").unwrap();
    let cfg = DetectorConfig {
        model: bad.display().to_string(),
        ..Default::default()
    };
    let err = Detector::new("detect.far", &cfg, &rt, "").unwrap_err().to_string();
    assert!(err.contains("cannot be loaded"), "{err}");
    std::fs::remove_file(bad).ok();
}

// ---- CenterNet heads, NanoDet, input sizes ----------------------------------------------------

fn load(cfg: &DetectorConfig) -> Detector {
    Detector::new("detect.far", cfg, &common::config().runtime, "").unwrap_or_else(|e| panic!("{}: {e}", cfg.model))
}

fn config_error(cfg: &DetectorConfig) -> String {
    Detector::new("detect.far", cfg, &common::config().runtime, "")
        .map(|_| ())
        .unwrap_err()
        .to_string()
}

/// The bundled NanoDet preset, every class.
fn nanodet(resize: &str, width: i32, height: i32) -> DetectorConfig {
    DetectorConfig {
        resize: resize.into(),
        input_width: width,
        input_height: height,
        classes: Vec::new(),
        ..DetectorConfig::nanodet()
    }
}

fn kitti_image(dir: &std::path::Path, id: &str) -> opencv::core::Mat {
    image_io::read_image("left", &dir.join("kitti/object/image_2").join(format!("{id}.png")), 4096).unwrap()
}

/// Same detections one-to-one: same class, box corners within `px`, scores within `ds`.
fn assert_same(got: &[Scored], want: &[(BBox, f32, u32)], px: f32, ds: f32, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: got {got:?}, want {want:?}");
    let mut used = vec![false; got.len()];
    for (b, s, c) in want {
        let close = |g: &Scored| {
            let d = [g.bbox.x1 - b.x1, g.bbox.y1 - b.y1, g.bbox.x2 - b.x2, g.bbox.y2 - b.y2];
            g.class_id == *c && d.iter().all(|v| v.abs() <= px) && (g.score - s).abs() <= ds
        };
        let i = (0..got.len()).find(|&i| !used[i] && close(&got[i]));
        let i = i.unwrap_or_else(|| panic!("{what}: no detection within {px} px / {ds} of {b:?} {s} class {c}; got {got:?}"));
        used[i] = true;
    }
}

#[test]
fn centernet_heads_decoder_equals_the_models_own_top_100() {
    if !common::require_models(
        "centernet_heads_decoder_equals_the_models_own_top_100",
        &["centernet.onnx", "centernet-heads.onnx"],
    ) {
        return;
    }
    // The full model's [1,100,6] output and the heads decoded in Rust, both at letterbox 512²,
    // every class, no NMS (IoU threshold 1): the same detections above 0.3.
    let base = DetectorConfig {
        classes: Vec::new(),
        iou_threshold: 1.0,
        ..Default::default()
    };
    let full = load(&base);
    let heads = load(&DetectorConfig {
        model: "centernet-heads.onnx".into(),
        input_width: 512,
        input_height: 512,
        ..base.clone()
    });
    assert_eq!(full.layout().kind(), "end2end");
    assert!(
        matches!(heads.layout(), OutputLayout::CenterNet { num_classes: 80, .. }),
        "{:?}",
        heads.layout()
    );
    let mut images = vec![(
        "bus.jpg".to_string(),
        image_io::read_image("left", &common::cached("assets/bus.jpg"), 4096).unwrap(),
    )];
    if let Some(d) = common::require_shared("centernet_heads_decoder_equals_the_models_own_top_100 (KITTI frames)") {
        for id in ["000001", "000008", "000107"] {
            images.push((id.to_string(), kitti_image(&d, id)));
        }
    }
    let mut total = 0;
    for (name, img) in &images {
        let want: Vec<(BBox, f32, u32)> = full.detect(img).unwrap().iter().map(|s| (s.bbox, s.score, s.class_id)).collect();
        let got = heads.detect(img).unwrap();
        assert!(!want.is_empty(), "{name}: the full model finds nothing");
        assert_same(&got, &want, 1.0, 0.01, name);
        total += want.len();
    }
    eprintln!(
        "centernet heads: {total} detections on {} images equal the built-in top-100",
        images.len()
    );
}

#[test]
fn nanodet_decoder_matches_the_numpy_reference() {
    let refs = reference("nanodet_reference.json");
    let kitti = common::require_shared("nanodet_decoder_matches_the_numpy_reference (KITTI cases)");
    let mut checked = 0;
    for (case, want) in refs["images"].as_object().unwrap() {
        let (image, how) = case.split_once('@').unwrap();
        let cfg = match how.split_once('x') {
            Some((w, h)) => nanodet("letterbox", w.parse().unwrap(), h.parse().unwrap()),
            None => nanodet(how, 0, 0),
        };
        let img = match image.strip_prefix("kitti/") {
            Some(file) => {
                let Some(d) = &kitti else { continue };
                image_io::read_image("left", &d.join("kitti/object/image_2").join(file), 4096).unwrap()
            }
            None => image_io::read_image("left", &common::cached(&format!("assets/{image}")), 4096).unwrap(),
        };
        let det = load(&cfg);
        if checked == 0 {
            let OutputLayout::Gfl { levels, num_classes, bins } = det.layout() else {
                panic!("not GFL: {:?}", det.layout())
            };
            assert_eq!((levels.len(), *num_classes, *bins), (3, 80, 11));
            assert_eq!(
                (levels[0].scores.as_str(), levels[0].boxes.as_str()),
                ("Identity:0", "Identity_3:0")
            );
            assert_eq!(det.stride(), 32);
        }
        let mut v = serde_json::Map::new();
        v.insert(case.clone(), want.clone());
        let want = ref_boxes(&Value::Object(v), case);
        assert!(!want.is_empty(), "{case}: empty reference");
        assert_same(&det.detect(&img).unwrap(), &want, 1.0, 0.01, case);
        checked += 1;
    }
    assert!(checked >= 2, "only {checked} reference cases checked");
}

#[test]
fn native_wide_and_stretched_inputs_map_boxes_onto_the_labels() {
    if !common::require_models(
        "native_wide_and_stretched_inputs_map_boxes_onto_the_labels",
        &["centernet-heads.onnx"],
    ) {
        return;
    }
    let Some(d) = common::require_shared("native_wide_and_stretched_inputs_map_boxes_onto_the_labels") else {
        return;
    };
    let img = kitti_image(&d, "000107");
    let labels = farsight::eval::kitti::KittiDir::new(d.join("kitti/object"))
        .labels("000107")
        .unwrap();
    let cars: Vec<BBox> = labels.iter().filter(|l| l.class == "Car").map(|l| l.bbox).collect();
    let cases = [
        ("native", 0, 0, (1248, 384)),
        ("letterbox", 832, 256, (832, 256)),
        ("stretch", 512, 160, (512, 160)),
    ];
    for model in ["centernet-heads.onnx", "nanodet.onnx"] {
        for (resize, w, h, fed) in cases {
            let base = if model == "nanodet.onnx" {
                nanodet(resize, w, h)
            } else {
                DetectorConfig {
                    model: model.into(),
                    resize: resize.into(),
                    input_width: w,
                    input_height: h,
                    ..Default::default()
                }
            };
            let det = load(&base);
            assert_eq!(det.input_size_for(1242, 375), fed, "{model} {resize}");
            assert_eq!(det.preprocess().resize, Resize::parse(resize).unwrap());
            let got = det.detect(&img).unwrap();
            // Boxes are in the frame's pixels: they land on the labelled cars.
            let hits = cars
                .iter()
                .filter(|c| {
                    got.iter()
                        .any(|g| ["car", "truck"].contains(&det.class_name(g.class_id).as_str()) && g.bbox.iou(c) >= 0.5)
                })
                .count();
            let need = if resize == "stretch" { 2 } else { 4 };
            assert!(hits >= need, "{model} {resize}: {hits} of {} cars found; got {got:?}", cars.len());
            assert!(got.iter().all(|g| g.bbox.x2 <= 1242.0 && g.bbox.y2 <= 375.0));
        }
    }
}

#[test]
fn native_mosaic_maps_boxes_back_into_each_crop() {
    // Crops around the labelled cars of a real frame, packed by detect_mosaic into one native
    // canvas: each crop's boxes come back in that crop's pixels, on its car.
    let Some(d) = common::require_shared("native_mosaic_maps_boxes_back_into_each_crop") else {
        return;
    };
    let img = kitti_image(&d, "000107");
    let labels = farsight::eval::kitti::KittiDir::new(d.join("kitti/object"))
        .labels("000107")
        .unwrap();
    let det = load(&nanodet("native", 0, 0));
    let mut crops = Vec::new();
    let mut cars = Vec::new();
    for l in labels.iter().filter(|l| l.class == "Car" && l.bbox.height() < 100.0) {
        let b = l.bbox;
        let m = b.height().max(16.0);
        let (x0, y0) = ((b.x1 - m).max(0.0) as i32, (b.y1 - m).max(0.0) as i32);
        let (x1, y1) = ((b.x2 + m).min(img.cols() as f32) as i32, (b.y2 + m).min(img.rows() as f32) as i32);
        let r = opencv::core::Rect::new(x0, y0, x1 - x0, y1 - y0);
        crops.push(opencv::core::Mat::roi(&img, r).unwrap().try_clone().unwrap());
        cars.push(BBox::new(
            b.x1 - r.x as f32,
            b.y1 - r.y as f32,
            b.x2 - r.x as f32,
            b.y2 - r.y as f32,
        ));
    }
    assert!(crops.len() >= 4, "{} crops", crops.len());
    let per_crop = det.detect_mosaic(&crops, 16).unwrap();
    assert_eq!(per_crop.len(), crops.len());
    let mut hits = 0;
    for ((boxes, car), crop) in per_crop.iter().zip(&cars).zip(&crops) {
        assert!(boxes
            .iter()
            .all(|b| b.bbox.x1 >= 0.0 && b.bbox.y1 >= 0.0 && b.bbox.x2 <= crop.cols() as f32 && b.bbox.y2 <= crop.rows() as f32));
        hits += boxes.iter().any(|b| det.class_name(b.class_id) == "car" && b.bbox.iou(car) >= 0.5) as usize;
    }
    assert!(hits + 1 >= crops.len(), "{hits} of {} cars found: {per_crop:?}", crops.len());
}

#[test]
fn input_settings_a_model_cannot_take_are_refused_by_name() {
    if !common::require_models(
        "input_settings_a_model_cannot_take_are_refused_by_name",
        &["centernet.onnx", "centernet-heads.onnx", "yolov8-fall.onnx"],
    ) {
        return;
    }
    let heads = |w: i32, h: i32| DetectorConfig {
        model: "centernet-heads.onnx".into(),
        input_width: w,
        input_height: h,
        ..Default::default()
    };
    let e = config_error(&heads(816, 256));
    assert_eq!(e, "detect.far.input_width: 816 is not a multiple of the model's stride 32");
    let e = config_error(&heads(832, 250));
    assert_eq!(e, "detect.far.input_height: 250 is not a multiple of the model's stride 32");
    let e = config_error(&heads(0, 0));
    assert!(
        e.starts_with("detect.far.input_width: the input size of centernet-heads.onnx is symbolic"),
        "{e}"
    );
    let e = config_error(&heads(-5, 0));
    assert!(e.starts_with("detect.far.input_width: -5"), "{e}");
    let e = config_error(&DetectorConfig {
        resize: "native".into(),
        ..heads(100, 0)
    });
    assert_eq!(e, "detect.far.input_width: 100 is not a multiple of the model's stride 32");
    // The full CenterNet and the YOLOv8 fixture (exported with fixed axes) take only their size.
    let e = config_error(&DetectorConfig {
        resize: "native".into(),
        ..Default::default()
    });
    assert!(
        e.starts_with("detect.far.resize: \"native\" needs a model whose input size is symbolic"),
        "{e}"
    );
    let e = config_error(&DetectorConfig {
        input_width: 832,
        ..Default::default()
    });
    assert!(
        e.starts_with("detect.far.input_width: 832, but the input size of centernet.onnx is fixed at 512x512"),
        "{e}"
    );
    let yolo = common::cached("models/yolov8-fall.onnx").display().to_string();
    let e = config_error(&DetectorConfig {
        model: yolo.clone(),
        resize: "native".into(),
        classes: Vec::new(),
        ..Default::default()
    });
    assert!(e.starts_with("detect.far.resize:") && e.contains("fixed at 640x640"), "{e}");
    for (cfg, field) in [
        (
            DetectorConfig {
                resize: "crop".into(),
                ..Default::default()
            },
            "detect.far.resize: unknown value \"crop\"",
        ),
        (
            DetectorConfig {
                mean: vec![1.0, 2.0],
                ..Default::default()
            },
            "detect.far.mean: [1.0, 2.0]",
        ),
        (
            DetectorConfig {
                std: vec![1.0, 0.0, 1.0],
                ..Default::default()
            },
            "detect.far.std:",
        ),
        (
            DetectorConfig {
                channel_order: "grb".into(),
                ..Default::default()
            },
            "detect.far.channel_order: unknown value \"grb\"",
        ),
        (
            DetectorConfig {
                reliable_height_px: 40.0,
                max_height_px: 20.0,
                ..Default::default()
            },
            "detect.far.max_height_px: 20 is below reliable_height_px 40",
        ),
        (
            DetectorConfig {
                layout: "nanodet".into(),
                ..heads(512, 512)
            },
            "detect.far.layout: no GFL score",
        ),
        (
            DetectorConfig {
                layout: "centernet".into(),
                ..nanodet("native", 0, 0)
            },
            "detect.far.layout: no NHWC heatmap",
        ),
    ] {
        let e = config_error(&cfg);
        assert!(e.starts_with(field), "want {field:?}, got {e:?}");
    }
}
