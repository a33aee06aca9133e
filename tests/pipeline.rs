//! The whole pipeline on real KITTI frames with the default models.

mod common;

use farsight::eval::kitti::KittiDir;
use farsight::eval::matching::{self, MatchConfig};
use farsight::frame::{Branch, FrameInput};
use farsight::pipeline::Mode;

#[test]
fn the_far_path_finds_the_far_cars_of_000107() {
    let Some(data) = common::require_shared("the_far_path_finds_the_far_cars_of_000107") else {
        return;
    };
    let dir = KittiDir::new(data.join("kitti/object"));
    let frame = dir.frame("000107", 4096).unwrap();
    assert!(matches!(frame.input, FrameInput::Stereo { .. }));
    let labels = dir.labels("000107").unwrap();
    let p = common::pipeline();
    let mcfg = MatchConfig::default();

    let base = p.run(&frame, Mode::Baseline).unwrap();
    let dynamic = p.run(&frame, Mode::Dynamic).unwrap();
    let cb = matching::match_frame(&base.detections, &labels, &mcfg);
    let cd = matching::match_frame(&dynamic.detections, &labels, &mcfg);
    eprintln!(
        "000107 true detections by bin: baseline {:?} (fp {}), dynamic {:?} (fp {})",
        cb.tp, cb.fp, cd.tp, cd.fp
    );
    assert!(cd.tp_from(30.0) >= cb.tp_from(30.0), "dynamic {:?} vs baseline {:?}", cd.tp, cb.tp);
    // The cars beyond 30 m (31.8 and 43.0 m: 35 and 26 px tall): the fused list has each, and the
    // far path on its own — crops magnified by depth, on the far detector's canvas — finds each.
    let far_cars: Vec<_> = labels.iter().filter(|l| l.class == "Car" && l.distance_m() >= 30.0).collect();
    assert_eq!(far_cars.len(), 2);
    let (boxes, _) = p.branch_boxes(&frame, Mode::Dynamic).unwrap();
    let mut far_found = Vec::new();
    for l in &far_cars {
        assert!(
            dynamic.detections.iter().any(|d| d.bbox.iou(&l.bbox) >= 0.5),
            "fused list misses the car at {:.1} m",
            l.distance_m()
        );
        let far = boxes
            .iter()
            .filter(|b| b.branch == Branch::Far && b.class_name == "car")
            .map(|b| b.scored.bbox.iou(&l.bbox))
            .fold(0.0f32, f32::max);
        far_found.push((l.distance_m(), far));
    }
    // The far path on its own finds at least one of them (the 43 m car's crop depends on the
    // band-limited stereo's depth there; the near branch, fed 832x256, finds it as well).
    assert!(
        far_found.iter().any(|&(_, iou)| iou >= 0.5),
        "the far path finds neither far car: {far_found:?}"
    );
    eprintln!("far path alone, best IoU per far car (distance, IoU): {far_found:?}");

    // Dynamic crops are far-field crops from where the near branch stops being reliable, each
    // magnified by its depth (farther: more), fitting the far detector's canvas once magnified.
    let far_from = p.far_start_m(&frame.calibration, 1242, 375);
    let (cw, ch) = p.far_canvas(1242, 375);
    assert!(!dynamic.tiles.is_empty() && dynamic.tiles.len() <= p.config().tiling.max_tiles);
    for t in &dynamic.tiles {
        assert!([1, 2, 4].contains(&t.scale), "{t:?}");
        assert!(t.width * t.scale as i32 <= cw && t.height * t.scale as i32 <= ch, "{t:?}");
        assert!(t.depth_m.is_some_and(|d| d >= far_from), "{t:?} (far field from {far_from} m)");
    }
    let mut by_depth: Vec<(f32, u32)> = dynamic.tiles.iter().map(|t| (t.depth_m.unwrap_or(0.0), t.scale)).collect();
    by_depth.sort_by(|a, b| a.0.total_cmp(&b.0));
    assert!(
        by_depth.windows(2).all(|w| w[0].1 <= w[1].1),
        "magnification must grow with depth: {by_depth:?}"
    );
    // Every detection has a distance here (stereo depth everywhere but the left border), the far
    // branch contributed, and boxes lie inside the image.
    assert!(dynamic.detections.iter().any(|d| d.branch == Branch::Far));
    for d in &dynamic.detections {
        assert!(
            d.bbox.x1 >= 0.0 && d.bbox.x2 <= 1242.0 && d.bbox.y1 >= 0.0 && d.bbox.y2 <= 375.0,
            "{d:?}"
        );
        assert!(d.distance_m.is_some_and(|z| z > 0.0), "{d:?}");
    }
    // Baseline runs no SR.
    assert!(base.tiles.is_empty() && base.sr_pixels == 0 && base.timings.sr == 0.0);
}

#[test]
fn distances_agree_with_labels_for_matched_cars() {
    let Some(data) = common::require_shared("distances_agree_with_labels_for_matched_cars") else {
        return;
    };
    let dir = KittiDir::new(data.join("kitti/object"));
    let p = common::pipeline();
    let mut errs = Vec::new();
    for id in ["000107", "000008", "000010"] {
        let frame = dir.frame(id, 4096).unwrap();
        let labels = dir.labels(id).unwrap();
        let r = p.run(&frame, Mode::Baseline).unwrap();
        for l in labels.iter().filter(|l| l.class == "Car" && l.truncated < 0.5) {
            let best = r
                .detections
                .iter()
                .filter(|d| d.bbox.iou(&l.bbox) >= 0.5)
                .max_by(|a, b| a.bbox.iou(&l.bbox).total_cmp(&b.bbox.iou(&l.bbox)));
            if let Some(z) = best.and_then(|d| d.distance_m) {
                // The label's z is the box centre; the visible surface is about half a car nearer.
                errs.push(((z - l.location[2]) / l.location[2]).abs());
            }
        }
    }
    errs.sort_by(f32::total_cmp);
    let median = errs[errs.len() / 2];
    eprintln!("relative distance error of matched cars: median {median:.3} over {}", errs.len());
    assert!(errs.len() >= 8 && median < 0.15, "{errs:?}");
}

#[test]
fn rgbd_frames_from_velodyne_and_every_mode_run() {
    let Some(data) = common::require_shared("rgbd_frames_from_velodyne_and_every_mode_run") else {
        return;
    };
    let dir = KittiDir::new(data.join("kitti/object"));
    let frame = dir.frame("000001", 4096).unwrap();
    let FrameInput::Rgbd { depth, .. } = &frame.input else {
        panic!("000001 has no image_3: expected RGB-D")
    };
    // Projected lidar is sparse: a few percent of the pixels.
    let share = depth.valid_share();
    assert!(share > 0.02 && share < 0.3, "{share}");
    let p = common::pipeline();
    for mode in [Mode::Near, Mode::Sahi, Mode::Static, Mode::Dynamic] {
        let r = p.run(&frame, mode).unwrap();
        assert_eq!(r.mode, mode);
        assert!(r.timings.total > 0.0);
        if mode == Mode::Static {
            assert_eq!(r.tiles.len(), 4);
        }
    }
}

#[test]
fn every_mode_is_a_plan() {
    use farsight::pipeline::plan::{Crops, Feed, FramePass, FusionKind};
    let p = common::pipeline();
    let (w, h) = (1242, 375);
    let base = p.plan(Mode::Baseline, w, h);
    assert_eq!((base.frame_pass, base.crops.clone()), (FramePass::Large, Crops::None));
    assert_eq!(p.plan(Mode::Near, w, h).frame_pass, FramePass::Near);
    // SAHI: the large detector on the frame and on 512-px slices, each resized to its input,
    // merged by SAHI's own postprocess.
    let sahi = p.plan(Mode::Sahi, w, h);
    assert_eq!(
        (sahi.frame_pass, sahi.feed, sahi.fusion),
        (FramePass::Large, Feed::EachResized, FusionKind::Sahi)
    );
    let Crops::Fixed(slices) = &sahi.crops else {
        panic!("{:?}", sahi.crops)
    };
    assert_eq!(slices.len(), 3);
    assert!(slices.iter().all(|s| s.scale == 1 && s.width == 512));
    // Static and full-frame SR: the near branch plus the 2x2 grid at the SR scale.
    for mode in [Mode::Static, Mode::FullSr] {
        let plan = p.plan(mode, w, h);
        let Crops::Fixed(grid) = &plan.crops else {
            panic!("{:?}", plan.crops)
        };
        assert_eq!(grid.len(), 4);
        assert!(grid.iter().all(|t| t.scale == p.sr().scale()));
        assert_eq!(plan.sr_whole_frame, mode == Mode::FullSr);
    }
    // Dynamic and adaptive: depth-scaled crops into canvases, the near branch beside them.
    for mode in [Mode::Dynamic, Mode::Adaptive] {
        let plan = p.plan(mode, w, h);
        assert_eq!(plan.frame_pass, FramePass::Near);
        assert!(matches!(plan.crops, Crops::DepthScaled { .. }));
        assert!(matches!(plan.feed, Feed::Canvases { .. }));
        assert!(plan.gate.is_none());
    }
}

/// The adaptive gate weighs the crops the far pass would be fed (cut by depth, fitted to
/// `pipeline.far_budget`) and stays authoritative when the far pass starts before it decides
/// (`pipeline.speculative_far`, the default): a frame it turns on answers dynamic's detections
/// and yield; one it turns off keeps no far box and answers near's. The same with the far pass
/// waiting for the decision.
#[test]
fn the_gate_decides_on_the_fitted_crops_and_a_skipped_frame_keeps_no_far_box() {
    use farsight::learner::LearnerConfig;
    use farsight::stages::decision::{DecisionParams, FarCrops};
    let Some(data) = common::require_shared("the_gate_decides_on_the_fitted_crops_and_a_skipped_frame_keeps_no_far_box") else {
        return;
    };
    let frame = KittiDir::new(data.join("kitti/object")).frame("000107", 4096).unwrap();
    let speculative = common::pipeline();
    assert!(
        speculative.config().pipeline.speculative_far,
        "the default starts the far pass early"
    );
    let mut cfg = common::config();
    cfg.pipeline.speculative_far = false;
    let waiting = farsight::pipeline::Pipeline::new(&cfg).unwrap();
    let on = LearnerConfig::default().initial_params(speculative.config().tiling.max_tiles);
    assert!(on.always, "a camera's first frames run the far pass");
    let off = DecisionParams {
        always: false,
        explore: false,
        bar_per_ms: 1e9,
        ..on.clone()
    };
    let mut answers = Vec::new();
    for (name, p) in [("speculative", speculative), ("waiting", &waiting)] {
        let dynamic = p.run(&frame, Mode::Dynamic).unwrap();
        let near = p.run(&frame, Mode::Near).unwrap();
        let r = p.run_adaptive(&frame, &on, &[]).unwrap();
        let d = r.decision.as_ref().unwrap();
        assert!(d.sr_on, "{name}: {d:?}");
        assert_eq!(r.tiles, dynamic.tiles, "{name}");
        assert_eq!(r.detections, dynamic.detections, "{name}");
        assert!(r.far_yield.is_some() && r.far_yield == dynamic.far_yield, "{name}");
        // What the gate weighed is what the far pass was fed.
        let fed = FarCrops::of(&r.tiles, 0.0);
        assert!(
            !r.tiles.is_empty() && (d.crop_mpx - fed.mpx).abs() < 1e-12 && d.features.is_some_and(|f| f.crops > 0.0),
            "{name}: {d:?} vs {fed:?}"
        );
        let r = p.run_adaptive(&frame, &off, &[]).unwrap();
        let d = r.decision.as_ref().unwrap();
        assert!(!d.sr_on && d.under_bar && !d.explore, "{name}: {d:?}");
        assert!(r.tiles.is_empty() && r.far_yield.is_none() && r.sr_pixels == 0, "{name}");
        assert!(r.detections.iter().all(|x| x.branch == Branch::Near), "{name}: {:?}", r.detections);
        assert_eq!(r.detections, near.detections, "{name}");
        eprintln!("{name}: far branch {:.1} ms on the skipped frame", r.timings.far);
        if name == "waiting" {
            assert_eq!(r.timings.far, 0.0, "the far pass waited for the decision: nothing to spend");
        }
        answers.push(dynamic.detections);
    }
    assert_eq!(answers[0], answers[1], "speculative or not, the same detections");
}
