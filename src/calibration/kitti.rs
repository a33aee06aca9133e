//! KITTI calibration files: the object layout's `calib/<id>.txt` and an odometry sequence's
//! `calib.txt` (`P0:` … `P3:` lines, `R0_rect`, `Tr_velo_to_cam`), and a raw drive's
//! `calib_cam_to_cam.txt` (`P_rect_02`, `P_rect_03`, `R_rect_00`) with `calib_velo_to_cam.txt`.
//! The pair is rectified: the left camera is P2, the right one P3.

use std::collections::HashMap;

use crate::calibration::CalibError;
use crate::frame::Calibration;

/// The matrices of a KITTI object calibration file.
#[derive(Debug, Clone)]
pub struct KittiCalib {
    /// 3×4 projection matrices of the left (P2) and right (P3) colour cameras.
    pub p2: [f64; 12],
    pub p3: [f64; 12],
    /// 3×3 rectifying rotation.
    pub r0_rect: [f64; 9],
    /// 3×4 lidar → camera transform.
    pub tr_velo_to_cam: [f64; 12],
}

impl KittiCalib {
    /// Either kind of file: a raw drive's `calib_cam_to_cam.txt` (it has `P_rect_02`), else an
    /// object or odometry calib file.
    pub fn parse_any(path: &str, text: &str) -> Result<Self, CalibError> {
        if text.lines().any(|l| l.trim_start().starts_with("P_rect_02:")) {
            Self::parse_raw(path, text, None)
        } else {
            Self::parse(path, text)
        }
    }

    /// Parses the text of a calib file (`KEY: v v v …` lines).
    pub fn parse(path: &str, text: &str) -> Result<Self, CalibError> {
        let keys = numeric_lines(text);
        // Every line of an object-layout calib file is numeric: any other line is an error.
        if let Some(detail) = keys.values().find_map(|v| v.as_ref().err()) {
            return Err(CalibError::File {
                path: path.into(),
                detail: detail.clone(),
            });
        }
        let p2 = arr12(&calib_values(&keys, path, "P2", 12)?);
        let p3 = arr12(&calib_values(&keys, path, "P3", 12)?);
        let optional = |a: &str, b: &str, n: usize| {
            keys.get(a)
                .or_else(|| keys.get(b))
                .and_then(|v| v.as_ref().ok())
                .filter(|v| v.len() == n)
                .cloned()
        };
        let r0v = optional("R0_rect", "R_rect", 9).unwrap_or_else(|| vec![1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
        let mut r0_rect = [0.0; 9];
        r0_rect.copy_from_slice(&r0v);
        let tr = optional("Tr_velo_to_cam", "Tr_velo_cam", 12).map_or([0.0; 12], |v| arr12(&v));
        Ok(Self {
            p2,
            p3,
            r0_rect,
            tr_velo_to_cam: tr,
        })
    }

    /// `fx = P2[0,0]`, `fy = P2[1,1]`, `cx = P2[0,2]`, `cy = P2[1,2]`, `baseline = (P2[0,3] − P3[0,3]) / fx`,
    /// `cx_right = P3[0,2]` (unset where it equals `cx`).
    pub fn calibration(&self) -> Calibration {
        let fx = self.p2[0];
        Calibration {
            fx,
            fy: self.p2[5],
            cx: self.p2[2],
            cy: self.p2[6],
            baseline_m: (self.p2[3] - self.p3[3]) / fx,
            cx_right: Calibration::right_cx(self.p2[2], self.p3[2]),
        }
    }
}

/// `KEY: v v v …` lines; a line whose values are not all numbers keeps its error, reported only
/// if that key is asked for (the raw calibration files carry `calib_time: 09-Jan-2012 13:57:47`).
fn numeric_lines(text: &str) -> HashMap<String, Result<Vec<f64>, String>> {
    let mut keys = HashMap::new();
    for line in text.lines() {
        let Some((k, v)) = line.split_once(':') else {
            continue;
        };
        let vals: Result<Vec<f64>, String> = v
            .split_whitespace()
            .map(|x| x.parse::<f64>().map_err(|e| format!("{}: {e}", k.trim())))
            .collect();
        keys.insert(k.trim().to_string(), vals);
    }
    keys
}

/// The first 12 values as an array (callers check the length).
fn arr12(v: &[f64]) -> [f64; 12] {
    let mut a = [0.0; 12];
    a.copy_from_slice(&v[..12]);
    a
}

/// The values of `key` in parsed calibration lines: exactly `n` finite numbers.
fn calib_values(keys: &HashMap<String, Result<Vec<f64>, String>>, path: &str, key: &str, n: usize) -> Result<Vec<f64>, CalibError> {
    let err = |detail: String| CalibError::File { path: path.into(), detail };
    let v = keys.get(key).ok_or_else(|| err(format!("missing {key}")))?.clone().map_err(err)?;
    if v.len() != n {
        return Err(err(format!("{key} has {} values, expected {n}", v.len())));
    }
    if v.iter().any(|x| !x.is_finite()) {
        return Err(err(format!("{key} has non-finite values")));
    }
    Ok(v)
}

impl KittiCalib {
    /// The raw layout's calibration: `P_rect_02`, `P_rect_03` and `R_rect_00` from
    /// `calib_cam_to_cam.txt`; `R` and `T` from `calib_velo_to_cam.txt` when given (else the lidar
    /// transform is zero and RGB-D frames cannot be projected).
    pub fn parse_raw(cam_path: &str, cam_text: &str, velo: Option<(&str, &str)>) -> Result<Self, CalibError> {
        let cam = numeric_lines(cam_text);
        let p2 = arr12(&calib_values(&cam, cam_path, "P_rect_02", 12)?);
        let p3 = arr12(&calib_values(&cam, cam_path, "P_rect_03", 12)?);
        let mut r0_rect = [0.0; 9];
        r0_rect.copy_from_slice(&calib_values(&cam, cam_path, "R_rect_00", 9)?);
        let mut tr_velo_to_cam = [0.0; 12];
        if let Some((velo_path, velo_text)) = velo {
            let v = numeric_lines(velo_text);
            let r = calib_values(&v, velo_path, "R", 9)?;
            let t = calib_values(&v, velo_path, "T", 3)?;
            for row in 0..3 {
                tr_velo_to_cam[row * 4..row * 4 + 3].copy_from_slice(&r[row * 3..row * 3 + 3]);
                tr_velo_to_cam[row * 4 + 3] = t[row];
            }
        }
        Ok(Self {
            p2,
            p3,
            r0_rect,
            tr_velo_to_cam,
        })
    }
}
