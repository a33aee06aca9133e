//! Middlebury stereo `calib.txt` (the 2014 and 2021 datasets): `key=value` lines, `cam0` and
//! `cam1` the 3×3 intrinsics of the rectified left and right views (`[f 0 cx; 0 f cy; 0 0 1]`),
//! `doffs` the x offset of their principal points (`cx1 − cx0`), `baseline` in millimetres,
//! `width`/`height` the image size; `ndisp`, `isint`, `vmin`, `vmax`, `dyavg`, `dymax` describe
//! the ground truth and are not needed. Depth is `baseline · f / (d + doffs)`.

use crate::calibration::CalibError;
use crate::frame::Calibration;

/// `[a b c; d e f; g h i]` as nine numbers, row-major.
fn matrix(key: &str, value: &str) -> Result<[f64; 9], String> {
    let bad = || format!("{key}: {value:?} is not a 3×3 matrix [f 0 cx; 0 f cy; 0 0 1]");
    let inner = value.trim().strip_prefix('[').and_then(|v| v.strip_suffix(']')).ok_or_else(bad)?;
    let rows: Vec<&str> = inner.split(';').collect();
    if rows.len() != 3 {
        return Err(bad());
    }
    let mut m = [0.0; 9];
    for (r, row) in rows.iter().enumerate() {
        let vals: Vec<f64> = row
            .split_whitespace()
            .map(|x| x.parse::<f64>().map_err(|_| bad()))
            .collect::<Result<_, _>>()?;
        if vals.len() != 3 || vals.iter().any(|v| !v.is_finite()) {
            return Err(bad());
        }
        m[r * 3..r * 3 + 3].copy_from_slice(&vals);
    }
    if m[1] != 0.0 || m[3] != 0.0 || m[6] != 0.0 || m[7] != 0.0 || m[8] != 1.0 {
        return Err(format!("{key}: {value:?} is not a camera matrix [f 0 cx; 0 f cy; 0 0 1]"));
    }
    if !(m[0] > 0.0 && m[4] > 0.0) {
        return Err(format!(
            "{key}: the focal length {} must be > 0 (the matrix is singular otherwise)",
            m[0].min(m[4])
        ));
    }
    Ok(m)
}

/// The rectified left camera (`cx_right = cam0.cx + doffs`) and the image size, from the text
/// of a `calib.txt`.
pub fn parse(path: &str, text: &str) -> Result<(Calibration, Option<(u32, u32)>), CalibError> {
    let err = |d: String| CalibError::file(path, d);
    let mut keys = std::collections::BTreeMap::new();
    for (i, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let (k, v) = line
            .split_once('=')
            .ok_or_else(|| err(format!("line {}: {line:?} is not key=value", i + 1)))?;
        keys.insert(k.trim().to_string(), v.trim().to_string());
    }
    let get = |k: &str, what: &str| keys.get(k).ok_or_else(|| err(format!("{k}: missing ({what})")));
    let number = |k: &str, v: &str| {
        v.parse::<f64>()
            .ok()
            .filter(|x| x.is_finite())
            .ok_or_else(|| err(format!("{k}: {v:?} is not a number")))
    };
    let cam0 = matrix("cam0", get("cam0", "the left camera's intrinsics [f 0 cx; 0 f cy; 0 0 1]")?).map_err(err)?;
    let cam1 = matrix("cam1", get("cam1", "the right camera's intrinsics [f 0 cx; 0 f cy; 0 0 1]")?).map_err(err)?;
    let baseline_mm = number("baseline", get("baseline", "the distance between the cameras, mm")?)?;
    // Finite (`number`): not above zero is zero or negative.
    if baseline_mm <= 0.0 {
        return Err(err(format!("baseline: {baseline_mm} mm must be > 0")));
    }
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-6 * a.abs().max(b.abs()).max(1.0);
    for (name, i) in [("fx", 0), ("fy", 4), ("cy", 5)] {
        if !close(cam0[i], cam1[i]) {
            return Err(err(format!(
                "cam1: {name} = {} differs from cam0's {} (the views of a rectified pair share the focal length and the rows)",
                cam1[i], cam0[i]
            )));
        }
    }
    let offset = cam1[2] - cam0[2];
    if let Some(v) = keys.get("doffs") {
        let doffs = number("doffs", v)?;
        if (doffs - offset).abs() > 0.01 {
            return Err(err(format!(
                "doffs: {doffs} disagrees with cam1's cx − cam0's cx = {offset} (the x offset of the principal points)"
            )));
        }
    }
    let size = match (keys.get("width"), keys.get("height")) {
        (Some(w), Some(h)) => {
            let int = |k: &str, v: &str| {
                v.parse::<u32>()
                    .ok()
                    .filter(|&x| x > 0)
                    .ok_or_else(|| err(format!("{k}: {v:?} is not an image size in pixels")))
            };
            Some((int("width", w)?, int("height", h)?))
        }
        (None, None) => None,
        (Some(_), None) => return Err(err("height: missing (width is given)".into())),
        (None, Some(_)) => return Err(err("width: missing (height is given)".into())),
    };
    Ok((
        Calibration {
            fx: cam0[0],
            fy: cam0[4],
            cx: cam0[2],
            cy: cam0[5],
            baseline_m: baseline_mm / 1000.0,
            cx_right: Some(cam1[2]),
        },
        size,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    const CALIB: &str = "cam0=[999.421 0 294.182; 0 999.421 252.932; 0 0 1]\ncam1=[999.421 0 326.96; 0 999.421 252.932; 0 0 1]\ndoffs=32.778\nbaseline=193.001\nwidth=741\nheight=497\nndisp=70\n";

    #[test]
    fn the_motorcycle_calibration() {
        let (c, size) = parse("calib.txt", CALIB).unwrap();
        assert_eq!(size, Some((741, 497)));
        assert_eq!((c.fx, c.cx, c.cy), (999.421, 294.182, 252.932));
        assert!((c.disparity_offset_px() - 32.778).abs() < 1e-9);
        assert!((c.baseline_m - 0.193001).abs() < 1e-12);
    }

    #[test]
    fn bad_fields_are_named() {
        for (from, to, field) in [
            ("baseline=193.001", "baseline=0", "baseline: 0 mm must be > 0"),
            ("baseline=193.001", "baseline=-3", "baseline: -3 mm"),
            ("baseline=193.001", "baseline=nan", "baseline: \"nan\" is not a number"),
            ("baseline=193.001\n", "", "baseline: missing"),
            ("doffs=32.778", "doffs=30", "doffs: 30 disagrees"),
            (
                "cam1=[999.421 0 326.96; 0 999.421 252.932; 0 0 1]",
                "cam1=[999.421 0 326.96; 0 990 252.932; 0 0 1]",
                "cam1: fy = 990",
            ),
            (
                "cam1=[999.421 0 326.96; 0 999.421 252.932; 0 0 1]",
                "cam1=[999.421 0 326.96; 0 999.421 250; 0 0 1]",
                "cam1: cy = 250",
            ),
            (
                "cam0=[999.421 0 294.182; 0 999.421 252.932; 0 0 1]",
                "cam0=[0 0 294.182; 0 0 252.932; 0 0 1]",
                "cam0: the focal length 0",
            ),
            (
                "cam0=[999.421 0 294.182; 0 999.421 252.932; 0 0 1]",
                "cam0=[999.421 0 294.182]",
                "cam0: \"[999.421 0 294.182]\" is not a 3×3",
            ),
            ("cam0=[999.421 0 294.182; 0 999.421 252.932; 0 0 1]\n", "", "cam0: missing"),
            ("height=497", "height=0", "height: \"0\" is not an image size"),
            ("height=497\n", "", "height: missing (width is given)"),
            ("ndisp=70", "ndisp 70", "line 7: \"ndisp 70\" is not key=value"),
        ] {
            let text = CALIB.replace(from, to);
            let e = parse("calib.txt", &text).unwrap_err().to_string();
            assert!(e.starts_with("calib calib.txt: ") && e.contains(field), "{field}: {e}");
        }
    }
}
