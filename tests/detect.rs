//! The detector decoders on real models and real photos, checked against boxes obtained
//! independently with the Python onnxruntime API (`deploy/convert/*_reference.py`, stored in
//! `tests/fixtures/`).

mod common;

use farsight::frame::BBox;
use farsight::frame::Scored;
use farsight::image_io;
use farsight::stages::detect::{Detector, DetectorConfig, OutputLayout};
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
    let cfg = DetectorConfig {
        model: common::cached("models/yolov8-fall.onnx").display().to_string(),
        conf_threshold: 0.25,
        iou_threshold: 0.45,
        classes: Vec::new(),
        ..Default::default()
    };
    let det = Detector::new("detect.far", &cfg, &common::config().runtime, "").unwrap();
    assert_eq!(det.layout(), OutputLayout::YoloRaw { num_classes: 2 });
    // Names and input size come from the ONNX metadata.
    assert_eq!(det.class_names(), ["Normal", "Fall"]);
    assert_eq!((det.preprocess().width, det.preprocess().height), (640, 640));
    assert!(det.preprocess().center && det.preprocess().pad_value == 114.0);
    let refs = reference("yolo_reference.json");
    for image in ["bus.jpg", "zidane.jpg"] {
        let img = image_io::read_image("left", &common::cached(&format!("assets/{image}")), 4096).unwrap();
        let got = det.detect(&img).unwrap();
        assert_matches(&got, &ref_boxes(&refs, image), image);
    }
}

#[test]
fn yolo_class_filter_must_name_model_classes() {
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
    let cfg = DetectorConfig {
        resize: "stretch".into(),
        classes: Vec::new(),
        ..Default::default()
    };
    let det = Detector::new("detect.far", &cfg, &common::config().runtime, "").unwrap();
    assert_eq!(det.layout(), OutputLayout::EndToEnd);
    assert_eq!(det.class_names().len(), 80);
    let refs = reference("centernet_reference.json");
    let img = image_io::read_image("left", &common::cached("assets/bus.jpg"), 4096).unwrap();
    let got = det.detect(&img).unwrap();
    // The reference keeps duplicates (no NMS); compare against its NMS-filtered boxes.
    let mut want = ref_boxes(&refs, "bus.jpg");
    let scored: Vec<Scored> = want
        .iter()
        .map(|(b, s, c)| Scored {
            bbox: *b,
            score: *s,
            class_id: *c,
        })
        .collect();
    let kept = farsight::frame::boxes::nms(scored, 0.5, true);
    want.retain(|(b, _, _)| kept.iter().any(|k| k.bbox == *b));
    assert_matches(&got, &want, "bus.jpg");
    let people = got.iter().filter(|g| det.class_name(g.class_id) == "person").count();
    assert_eq!(people, 3);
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
