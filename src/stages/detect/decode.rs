//! Output layouts and their decoders: raw model outputs → scored boxes in model-input pixels,
//! before the boxes are mapped back to the image and before NMS.
//!
//! | layout      | outputs                                                   | decode |
//! |-------------|-----------------------------------------------------------|--------|
//! | `yolo`      | `[1, 4+nc, N]`: cx, cy, w, h, one score per class          | best class per anchor, threshold |
//! | `end2end`   | `[1, N, 6]`: x1, y1, x2, y2, score, class                  | threshold |
//! | `centernet` | heatmap `[1, H/s, W/s, nc]` (sigmoid), sizes `[1, H/s, W/s, 4]` | 3×3 peaks, threshold, top-K |
//! | `nanodet`   | per level: scores `[1, N, nc]` (sigmoid), boxes `[1, N, 4·bins]` | GFL: softmax expectation |

use crate::frame::{BBox, Scored};

/// How a model's outputs are read; each variant names the outputs it reads by role.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum OutputLayout {
    /// Raw Ultralytics YOLOv8/YOLO11 head `[1, 4+nc, N]`: rows cx, cy, w, h, then one score per
    /// class (no objectness); anchors along the last axis.
    YoloRaw { output: String, num_classes: usize },
    /// `[1, N, 6]`: x1, y1, x2, y2, score, class, in input pixels (CenterNet's built-in top-100,
    /// Ultralytics end-to-end / `nms=True` exports).
    EndToEnd { output: String },
    /// CenterNet heads, NHWC. `heatmap` `[1, H/s, W/s, nc]` is already sigmoid; `sizes`
    /// `[1, H/s, W/s, 4]` holds the left, top, right and bottom distances in input pixels from
    /// the cell centre (s·x, s·y), where s = H / heatmap rows (4 for CenterNet-MobileNetV3).
    /// Peaks are cells equal to their 3×3 max; no offset head.
    CenterNet {
        heatmap: String,
        sizes: String,
        num_classes: usize,
    },
    /// NanoDet's generalised-focal-loss head: per level (stride 8, 16, 32, …) class scores
    /// `[1, N, nc]` (already sigmoid) and box distributions `[1, N, 4·bins]` (left, top, right,
    /// bottom × bins). Levels are paired by N at run time; each level's stride follows from N and
    /// the input size; cells are row-major.
    Gfl {
        levels: Vec<GflLevel>,
        num_classes: usize,
        bins: usize,
    },
}

/// One level of a GFL head: the names of its score and box outputs.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GflLevel {
    pub scores: String,
    pub boxes: String,
}

impl OutputLayout {
    /// The config name of the layout (`yolo`, `end2end`, `centernet`, `nanodet`).
    pub fn kind(&self) -> &'static str {
        match self {
            OutputLayout::YoloRaw { .. } => "yolo",
            OutputLayout::EndToEnd { .. } => "end2end",
            OutputLayout::CenterNet { .. } => "centernet",
            OutputLayout::Gfl { .. } => "nanodet",
        }
    }

    /// The number of classes the outputs carry (`None` for `end2end`, where a class is a value).
    pub fn num_classes(&self) -> Option<usize> {
        match self {
            OutputLayout::YoloRaw { num_classes, .. }
            | OutputLayout::CenterNet { num_classes, .. }
            | OutputLayout::Gfl { num_classes, .. } => Some(*num_classes),
            OutputLayout::EndToEnd { .. } => None,
        }
    }

    /// The outputs a run must fetch.
    pub fn outputs(&self) -> Vec<&str> {
        match self {
            OutputLayout::YoloRaw { output, .. } | OutputLayout::EndToEnd { output } => vec![output],
            OutputLayout::CenterNet { heatmap, sizes, .. } => vec![heatmap, sizes],
            OutputLayout::Gfl { levels, .. } => levels.iter().flat_map(|l| [l.scores.as_str(), l.boxes.as_str()]).collect(),
        }
    }
}

/// A model output as declared: name and shape (`-1` = symbolic).
pub type OutputInfo = (String, Vec<i64>);

/// Finds `kind`'s outputs among the model's (`auto`: the first layout that fits, in the order
/// end2end, yolo, nanodet, centernet). `num_classes` tells a GFL head's score outputs from its
/// box outputs (both may have a multiple of 4 columns).
pub fn find_layout(kind: &str, outputs: &[OutputInfo], num_classes: usize) -> Result<OutputLayout, String> {
    let shapes = || outputs.iter().map(|(n, s)| format!("{n} {s:?}")).collect::<Vec<_>>().join(", ");
    let found = match kind {
        "auto" => find_end2end(outputs)
            .or_else(|| find_yolo(outputs))
            .or_else(|| find_gfl(outputs, num_classes))
            .or_else(|| find_centernet(outputs)),
        "yolo" => find_yolo(outputs),
        "end2end" => find_end2end(outputs),
        "centernet" => find_centernet(outputs),
        "nanodet" => find_gfl(outputs, num_classes),
        other => return Err(format!("unknown layout {other:?} (auto, yolo, end2end, centernet, nanodet)")),
    };
    found.ok_or_else(|| match kind {
        "auto" => format!(
            "cannot tell the layout of the outputs {}; set yolo, end2end, centernet or nanodet",
            shapes()
        ),
        "yolo" => format!("no output of shape [1,4+nc,N] among {}", shapes()),
        "end2end" => format!("no output of shape [1,N,6] among {}", shapes()),
        "centernet" => format!("no NHWC heatmap [1,h,w,nc] and sizes [1,h,w,4] outputs among {}", shapes()),
        _ => format!(
            "no GFL score [1,N,{num_classes}] and box [1,N,4*bins] output pairs among {} \
             (class_names sets the number of classes)",
            shapes()
        ),
    })
}

fn rank3(outputs: &[OutputInfo]) -> impl Iterator<Item = &OutputInfo> {
    outputs.iter().filter(|(_, s)| s.len() == 3)
}

fn find_end2end(outputs: &[OutputInfo]) -> Option<OutputLayout> {
    rank3(outputs)
        .find(|(_, s)| s[2] == 6 && s[1] != 6)
        .map(|(n, _)| OutputLayout::EndToEnd { output: n.clone() })
}

/// `[1, 4+nc, N]` with `N > 4+nc` (or symbolic N): the first rank-3 output only, as Ultralytics
/// exports have one output.
fn find_yolo(outputs: &[OutputInfo]) -> Option<OutputLayout> {
    let (n, s) = rank3(outputs).next()?;
    let (a, b) = (s[1], s[2]);
    (a >= 5 && (b > a || b == -1)).then(|| OutputLayout::YoloRaw {
        output: n.clone(),
        num_classes: (a - 4) as usize,
    })
}

/// Rank-3 outputs `[1, N, C]` of two column counts, as many of each: the scores have
/// `num_classes` columns, the boxes `4·bins`. Paired by N where the shapes say it, else in name
/// order (`Identity` … `Identity_2` with `Identity_3` … `Identity_5`); run time checks N again.
fn find_gfl(outputs: &[OutputInfo], num_classes: usize) -> Option<OutputLayout> {
    let cols: Vec<&OutputInfo> = rank3(outputs).filter(|(_, s)| s[2] > 0).collect();
    let mut scores: Vec<&OutputInfo> = cols.iter().copied().filter(|(_, s)| s[2] as usize == num_classes).collect();
    let box_cols = cols.iter().map(|(_, s)| s[2]).find(|&c| c as usize != num_classes)?;
    let mut boxes: Vec<&OutputInfo> = cols.iter().copied().filter(|(_, s)| s[2] == box_cols).collect();
    if scores.is_empty() || scores.len() != boxes.len() || box_cols % 4 != 0 || box_cols < 8 {
        return None;
    }
    if cols.len() != scores.len() + boxes.len() {
        return None;
    }
    let natural = |a: &&OutputInfo, b: &&OutputInfo| natural_key(&a.0).cmp(&natural_key(&b.0));
    scores.sort_by(natural);
    boxes.sort_by(natural);
    let static_n = scores.iter().chain(&boxes).all(|(_, s)| s[1] > 0);
    if static_n {
        // Pair by N (cells per level); every N must occur once on each side.
        let mut levels = Vec::new();
        for (sn, ss) in &scores {
            let (bn, _) = boxes.iter().find(|(_, bs)| bs[1] == ss[1])?;
            levels.push(GflLevel {
                scores: sn.clone(),
                boxes: bn.clone(),
            });
        }
        let mut ns: Vec<i64> = scores.iter().map(|(_, s)| s[1]).collect();
        ns.dedup();
        if ns.len() != scores.len() {
            return None;
        }
        return Some(OutputLayout::Gfl {
            levels,
            num_classes,
            bins: box_cols as usize / 4,
        });
    }
    Some(OutputLayout::Gfl {
        levels: scores
            .iter()
            .zip(&boxes)
            .map(|((sn, _), (bn, _))| GflLevel {
                scores: sn.clone(),
                boxes: bn.clone(),
            })
            .collect(),
        num_classes,
        bins: box_cols as usize / 4,
    })
}

/// `Identity_10` after `Identity_9`: the name with its trailing number as a number.
fn natural_key(name: &str) -> (String, u64) {
    let stem = name.split(':').next().unwrap_or(name);
    let digits = stem.len() - stem.trim_end_matches(|c: char| c.is_ascii_digit()).len();
    let (head, num) = stem.split_at(stem.len() - digits);
    (head.to_string(), num.parse().unwrap_or(0))
}

/// Two NHWC rank-4 outputs over the same grid: sizes with 4 channels, the heatmap with the
/// classes (the one named `keypoints`/`heatmap` when there are several).
fn find_centernet(outputs: &[OutputInfo]) -> Option<OutputLayout> {
    let r4: Vec<&OutputInfo> = outputs.iter().filter(|(_, s)| s.len() == 4).collect();
    let (sizes, ss) = r4.iter().find(|(_, s)| s[3] == 4)?;
    let same_grid = |s: &[i64]| (s[1] == ss[1] || s[1] < 0 || ss[1] < 0) && (s[2] == ss[2] || s[2] < 0 || ss[2] < 0);
    let heats: Vec<&&OutputInfo> = r4
        .iter()
        .filter(|(n, s)| n != sizes && s[3] > 0 && s[3] != 4 && same_grid(s))
        .collect();
    let (heatmap, hs) = heats
        .iter()
        .find(|(n, _)| n.contains("keypoints") || n.contains("heatmap"))
        .or_else(|| heats.first())?;
    Some(OutputLayout::CenterNet {
        heatmap: heatmap.clone(),
        sizes: sizes.clone(),
        num_classes: hs[3] as usize,
    })
}

/// One image's slice of an output tensor, the batch axis removed.
#[derive(Debug, Clone, Copy)]
pub struct View<'a> {
    pub shape: &'a [usize],
    pub data: &'a [f32],
}

/// What every decoder keeps: score threshold and class filter.
#[derive(Debug, Clone, Copy)]
pub struct Filter<'a> {
    pub conf: f32,
    /// Classes kept (index = class id); `None` = all.
    pub keep: Option<&'a [bool]>,
}

impl Filter<'_> {
    fn kept(&self, cls: usize) -> bool {
        self.keep.is_none_or(|k| k.get(cls).copied().unwrap_or(false))
    }
}

/// `[4+nc, N]`: best class per anchor.
pub fn decode_yolo(v: View, num_classes: usize, f: Filter) -> Result<Vec<Scored>, String> {
    if v.shape.len() != 2 || v.shape[0] != 4 + num_classes {
        return Err(format!("output shape {:?}, expected [{}, N]", v.shape, 4 + num_classes));
    }
    let (n, img) = (v.shape[1], v.data);
    let mut out = Vec::new();
    for j in 0..n {
        let (mut best, mut cls) = (f32::MIN, 0usize);
        for c in 0..num_classes {
            let s = img[(4 + c) * n + j];
            if s > best {
                best = s;
                cls = c;
            }
        }
        if best < f.conf || !f.kept(cls) {
            continue;
        }
        let (cx, cy, w, h) = (img[j], img[n + j], img[2 * n + j], img[3 * n + j]);
        out.push(Scored {
            bbox: BBox::new(cx - w / 2.0, cy - h / 2.0, cx + w / 2.0, cy + h / 2.0),
            score: best,
            class_id: cls as u32,
        });
    }
    Ok(out)
}

/// `[N, 6]` rows x1, y1, x2, y2, score, class.
pub fn decode_end2end(v: View, f: Filter) -> Result<Vec<Scored>, String> {
    if v.shape.len() != 2 || v.shape[1] != 6 {
        return Err(format!("output shape {:?}, expected [N, 6]", v.shape));
    }
    let mut out = Vec::new();
    for row in v.data.chunks_exact(6) {
        let (score, cls) = (row[4], row[5]);
        if !score.is_finite() || score < f.conf || cls < 0.0 || !cls.is_finite() {
            continue;
        }
        let cls = cls.round() as usize;
        if !f.kept(cls) {
            continue;
        }
        out.push(Scored {
            bbox: BBox::new(row[0], row[1], row[2], row[3]),
            score,
            class_id: cls as u32,
        });
    }
    Ok(out)
}

/// CenterNet heads for an input `input_h` pixels tall: heatmap `[h, w, nc]`, sizes `[h, w, 4]`.
/// Candidates are kept classes at cells equal to the 3×3 max of their class (borders padded
/// with −∞) with score ≥ threshold; the `top_k` best become boxes (s·x − l, s·y − t, s·x + r,
/// s·y + b), unclipped.
pub fn decode_centernet(heat: View, sizes: View, input_h: usize, f: Filter, top_k: usize) -> Result<Vec<Scored>, String> {
    let [h, w, nc] = *heat.shape else {
        return Err(format!("heatmap shape {:?}, expected [h, w, classes]", heat.shape));
    };
    if sizes.shape != [h, w, 4] {
        return Err(format!("sizes shape {:?}, expected [{h}, {w}, 4]", sizes.shape));
    }
    if h == 0 || !input_h.is_multiple_of(h) {
        return Err(format!("heatmap of {h} rows for an input of {input_h} rows"));
    }
    let stride = (input_h / h) as f32;
    let hm = heat.data;
    let at = |y: usize, x: usize, c: usize| hm[(y * w + x) * nc + c];
    let classes: Vec<usize> = (0..nc).filter(|&c| f.kept(c)).collect();
    // (score, cell, class), threshold first: a peak test for every cell would cost more than
    // the whole decode.
    let mut cand: Vec<(f32, usize, usize)> = Vec::new();
    for y in 0..h {
        for x in 0..w {
            for &c in &classes {
                let v = at(y, x, c);
                if v < f.conf {
                    continue; // NaN passes here and fails the peak test
                }
                let peak =
                    (y.saturating_sub(1)..(y + 2).min(h)).all(|yy| (x.saturating_sub(1)..(x + 2).min(w)).all(|xx| at(yy, xx, c) <= v));
                if peak {
                    cand.push((v, y * w + x, c));
                }
            }
        }
    }
    // Highest first; ties in flattened (cell, class) order, as a top-K over H·W·nc gives.
    cand.sort_by(|a, b| b.0.total_cmp(&a.0).then((a.1 * nc + a.2).cmp(&(b.1 * nc + b.2))));
    cand.truncate(top_k);
    Ok(cand
        .into_iter()
        .map(|(score, cell, c)| {
            let (cx, cy) = ((cell % w) as f32 * stride, (cell / w) as f32 * stride);
            let d = &sizes.data[cell * 4..cell * 4 + 4];
            Scored {
                bbox: BBox::new(cx - d[0], cy - d[1], cx + d[2], cy + d[3]),
                score,
                class_id: c as u32,
            }
        })
        .collect())
}

/// GFL levels for an input of `input_w`×`input_h`: `(scores [N, nc], boxes [N, 4·bins])` per
/// level, in any order. Each level's stride s solves N = (H/s)(W/s); cell i sits at
/// ((i mod W/s) + ½, (i div W/s) + ½)·s. Every kept (cell, class) with score ≥ threshold is a
/// candidate; its box sides are the expectation of the softmax over the bins, times s.
pub fn decode_gfl(levels: &[(View, View)], input_w: usize, input_h: usize, bins: usize, f: Filter) -> Result<Vec<Scored>, String> {
    let mut out = Vec::new();
    let mut probs = vec![0f32; bins];
    for (scores, boxes) in levels {
        let [n, nc] = *scores.shape else {
            return Err(format!("scores shape {:?}, expected [N, classes]", scores.shape));
        };
        if boxes.shape != [n, 4 * bins] {
            return Err(format!("boxes shape {:?}, expected [{n}, {}]", boxes.shape, 4 * bins));
        }
        let stride = level_stride(n, input_w, input_h)
            .ok_or_else(|| format!("a level of {n} cells fits no stride of a {input_w}x{input_h} input"))?;
        let fw = input_w / stride;
        let s = stride as f32;
        for i in 0..n {
            let row = &scores.data[i * nc..(i + 1) * nc];
            let mut sides: Option<[f32; 4]> = None;
            for (c, &score) in row.iter().enumerate() {
                if score < f.conf || score.is_nan() || !f.kept(c) {
                    continue;
                }
                let d = *sides.get_or_insert_with(|| {
                    let dist = &boxes.data[i * 4 * bins..(i + 1) * 4 * bins];
                    let mut d = [0f32; 4];
                    for (k, side) in d.iter_mut().enumerate() {
                        *side = expectation(&dist[k * bins..(k + 1) * bins], &mut probs) * s;
                    }
                    d
                });
                let (cx, cy) = (((i % fw) as f32 + 0.5) * s, ((i / fw) as f32 + 0.5) * s);
                out.push(Scored {
                    bbox: BBox::new(cx - d[0], cy - d[1], cx + d[2], cy + d[3]),
                    score,
                    class_id: c as u32,
                });
            }
        }
    }
    Ok(out)
}

/// The stride s (a power of two) with (H/s)·(W/s) = n cells, H and W multiples of s.
fn level_stride(n: usize, w: usize, h: usize) -> Option<usize> {
    (0..12)
        .map(|p| 1usize << p)
        .find(|&s| w.is_multiple_of(s) && h.is_multiple_of(s) && (w / s) * (h / s) == n)
}

/// Σ i·softmax(logits)_i.
fn expectation(logits: &[f32], probs: &mut [f32]) -> f32 {
    let m = logits.iter().copied().fold(f32::MIN, f32::max);
    let mut sum = 0f32;
    for (p, &l) in probs.iter_mut().zip(logits) {
        *p = (l - m).exp();
        sum += *p;
    }
    probs.iter().enumerate().map(|(i, p)| i as f32 * p).sum::<f32>() / sum
}

#[cfg(test)]
mod tests {
    use super::*;

    fn info(n: &str, s: &[i64]) -> OutputInfo {
        (n.to_string(), s.to_vec())
    }
    const ALL: Filter = Filter { conf: 0.3, keep: None };

    #[test]
    fn layouts_from_output_shapes() {
        let yolo = [info("output0", &[1, 6, 8400])];
        assert_eq!(
            find_layout("auto", &yolo, 80),
            Ok(OutputLayout::YoloRaw {
                output: "output0".into(),
                num_classes: 2
            })
        );
        // The full CenterNet: its built-in [1,100,6] wins over its heads.
        let full = [
            info("tower_0/wh", &[1, 128, 128, 4]),
            info("tower_0/keypoints", &[1, 128, 128, 80]),
            info("tower_0/detections", &[1, 100, 6]),
        ];
        assert_eq!(find_layout("auto", &full, 80).unwrap().kind(), "end2end");
        assert_eq!(find_layout("centernet", &full, 80).unwrap().kind(), "centernet");
        let heads = [info("tower_0/wh", &[1, -1, -1, 4]), info("tower_0/keypoints", &[1, -1, -1, 80])];
        assert_eq!(
            find_layout("auto", &heads, 80),
            Ok(OutputLayout::CenterNet {
                heatmap: "tower_0/keypoints".into(),
                sizes: "tower_0/wh".into(),
                num_classes: 80
            })
        );
        // NanoDet as tf2onnx names it, outputs out of order, N symbolic: paired by name order.
        let nano: Vec<OutputInfo> = [
            ("Identity_2:0", 80),
            ("Identity_5:0", 44),
            ("Identity_1:0", 80),
            ("Identity:0", 80),
            ("Identity_4:0", 44),
            ("Identity_3:0", 44),
        ]
        .iter()
        .map(|(n, c)| info(n, &[1, -1, *c]))
        .collect();
        let OutputLayout::Gfl { levels, num_classes, bins } = find_layout("auto", &nano, 80).unwrap() else {
            panic!("not GFL")
        };
        assert_eq!((num_classes, bins), (80, 11));
        let pairs: Vec<(&str, &str)> = levels.iter().map(|l| (l.scores.as_str(), l.boxes.as_str())).collect();
        assert_eq!(
            pairs,
            [
                ("Identity:0", "Identity_3:0"),
                ("Identity_1:0", "Identity_4:0"),
                ("Identity_2:0", "Identity_5:0")
            ]
        );
        // Static N: paired by shape whatever the names.
        let fixed = [
            info("a", &[1, 2704, 80]),
            info("b", &[1, 169, 44]),
            info("c", &[1, 676, 80]),
            info("d", &[1, 2704, 44]),
            info("e", &[1, 169, 80]),
            info("f", &[1, 676, 44]),
        ];
        let OutputLayout::Gfl { levels, .. } = find_layout("nanodet", &fixed, 80).unwrap() else {
            panic!("not GFL")
        };
        let pairs: Vec<(&str, &str)> = levels.iter().map(|l| (l.scores.as_str(), l.boxes.as_str())).collect();
        assert_eq!(pairs, [("a", "d"), ("c", "f"), ("e", "b")]);
        // Wrong class count: no score outputs found, and the error says what sets it.
        let e = find_layout("nanodet", &fixed, 20).unwrap_err();
        assert!(e.contains("class_names"), "{e}");
        assert!(find_layout("auto", &[info("x", &[1, 2])], 80).is_err());
        assert!(find_layout("ssd", &yolo, 80).unwrap_err().contains("unknown layout"));
    }

    #[test]
    fn centernet_peaks_threshold_top_k_and_boxes() {
        // A 4x6 grid, 2 classes, input 16x24 (stride 4).
        let (h, w, nc) = (4, 6, 2);
        let mut heat = vec![0f32; h * w * nc];
        let mut sizes = vec![0f32; h * w * 4];
        let mut set = |y: usize, x: usize, c: usize, v: f32| heat[(y * w + x) * nc + c] = v;
        set(1, 1, 0, 0.9); // peak
        set(1, 2, 0, 0.8); // beside a higher value: not a peak
        set(2, 4, 0, 0.5); // peak
        set(0, 5, 1, 0.6); // peak at the border, other class
        set(3, 0, 1, 0.2); // peak below the threshold
        set(3, 3, 1, 0.4); // peak, but beyond top_k = 3
        for (cell, d) in [(w + 1, [3.0, 2.0, 5.0, 6.0]), (5, [1.0, 1.0, 1.0, 1.0])] {
            sizes[cell * 4..cell * 4 + 4].copy_from_slice(&d);
        }
        let hv = View {
            shape: &[h, w, nc],
            data: &heat,
        };
        let sv = View {
            shape: &[h, w, 4],
            data: &sizes,
        };
        let got = decode_centernet(hv, sv, 16, ALL, 3).unwrap();
        let summary: Vec<(f32, u32)> = got.iter().map(|s| (s.score, s.class_id)).collect();
        assert_eq!(summary, [(0.9, 0), (0.6, 1), (0.5, 0)]);
        // Cell (x 1, y 1) → centre (4, 4): (4−3, 4−2, 4+5, 4+6). Boxes are not clipped.
        assert_eq!(got[0].bbox, BBox::new(1.0, 2.0, 9.0, 10.0));
        assert_eq!(got[1].bbox, BBox::new(19.0, -1.0, 21.0, 1.0));
        // The class filter applies before top-K: class 1 only gives its two peaks ≥ 0.3.
        let only1 = [false, true];
        let f = Filter {
            conf: 0.3,
            keep: Some(&only1),
        };
        let got = decode_centernet(hv, sv, 16, f, 3).unwrap();
        assert_eq!(got.iter().map(|s| s.score).collect::<Vec<_>>(), [0.6, 0.4]);
        assert!(decode_centernet(hv, sv, 18, ALL, 3).is_err());
    }

    #[test]
    fn gfl_softmax_expectation_from_cell_centres() {
        // Input 32x64: stride 16 → 2x4 cells, stride 32 → 1x2 cells; 2 classes, 4 bins.
        let bins = 4;
        let logits = |k: usize| {
            // Nearly one-hot at bin k.
            let mut v = [-30f32; 4];
            v[k] = 30.0;
            v
        };
        let mut s16 = vec![0f32; 8 * 2];
        let mut b16 = vec![0f32; 8 * 16];
        s16[6 * 2 + 1] = 0.7; // cell 6 = (x 2, y 1), class 1
        for (side, k) in [1usize, 2, 3, 0].iter().enumerate() {
            b16[6 * 16 + side * 4..6 * 16 + side * 4 + 4].copy_from_slice(&logits(*k));
        }
        let mut s32 = vec![0f32; 2 * 2];
        let b32 = vec![0f32; 2 * 16];
        s32[2] = 0.5; // cell 1 = (x 1, y 0), class 0; its bins are uniform → 1.5 each
        s32[3] = 0.4; // same cell, class 1: a second candidate
        s32[0] = 0.2; // below the threshold
        let levels = [
            (
                View {
                    shape: &[2, 2],
                    data: &s32,
                },
                View {
                    shape: &[2, 16],
                    data: &b32,
                },
            ),
            (
                View {
                    shape: &[8, 2],
                    data: &s16,
                },
                View {
                    shape: &[8, 16],
                    data: &b16,
                },
            ),
        ];
        let got = decode_gfl(&levels, 64, 32, bins, ALL).unwrap();
        assert_eq!(got.len(), 3, "{got:?}");
        let near = |a: BBox, b: BBox| {
            (a.x1 - b.x1).abs() < 1e-3 && (a.y1 - b.y1).abs() < 1e-3 && (a.x2 - b.x2).abs() < 1e-3 && (a.y2 - b.y2).abs() < 1e-3
        };
        // Stride 32, cell (1, 0): centre (48, 16); sides 1.5 · 32 = 48.
        assert!(near(got[0].bbox, BBox::new(0.0, -32.0, 96.0, 64.0)), "{:?}", got[0]);
        assert_eq!((got[0].class_id, got[1].class_id), (0, 1));
        // Stride 16, cell (2, 1): centre (40, 24); sides (1, 2, 3, 0) · 16.
        assert!(near(got[2].bbox, BBox::new(24.0, -8.0, 88.0, 24.0)), "{:?}", got[2]);
        assert_eq!((got[2].score, got[2].class_id), (0.7, 1));
        // A level whose N fits no stride of the input is an error.
        assert!(decode_gfl(&levels[..1], 64, 48, bins, ALL).is_err());
    }

    #[test]
    fn natural_order_of_output_names() {
        assert!(natural_key("Identity_10:0") > natural_key("Identity_9:0"));
        assert!(natural_key("Identity:0") < natural_key("Identity_1:0"));
    }
}
