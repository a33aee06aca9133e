//! Plain drives: a left and a right image folder (PNG/JPEG files paired in name order) or a left
//! and a right video file, with a stereo calibration (`calibration`). Frames of folders are timed
//! by a rate or a times file (one time in seconds per line, the n-th for the n-th pair, as KITTI's
//! `times.txt`); frames of videos by their presentation times in the container.
//!
//! [`Drive::for_each`] hands out the pairs as [`RecordedFrame`]s, as a recording's are: images
//! as they are (the files' bytes; the videos' decoded BGR), the rectified calibration, and the
//! raw cameras when the pair is rectified before stereo (so that a sidecar given the request
//! rectifies it alike). Everything but the images is checked when the drive is opened; an image
//! that cannot be read, or has another size than its partner or the calibration, stops the pass
//! naming the file.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use crate::calibration::{CalibError, RectifyMode, StereoCalibration};
use crate::frame::camera::StereoCameras;
use crate::image_io::{self, PixelFormat};
use crate::recordings::video::{VideoError, VideoFile};
use crate::recordings::{ImageData, RecordedFrame, Second};

#[derive(Debug, thiserror::Error)]
pub enum DriveError {
    /// What is wrong with the drive's folders, files or options; the message names them.
    #[error("{0}")]
    Input(String),
    #[error(transparent)]
    Calib(#[from] CalibError),
    #[error(transparent)]
    Video(#[from] VideoError),
}

/// How a drive is read.
#[derive(Debug, Clone, Default)]
pub struct DriveOptions {
    /// Folders: frames per second (the n-th pair at n / rate seconds).
    pub rate_hz: Option<f64>,
    /// Folders: a file of one time stamp in seconds per line.
    pub times: Option<PathBuf>,
    /// Largest accepted image side.
    pub max_dim: u32,
    pub rectify: RectifyMode,
}

/// Where the pairs come from.
#[derive(Debug, Clone)]
enum Source {
    Folders {
        left: Vec<PathBuf>,
        right: Vec<PathBuf>,
        times: Vec<f64>,
    },
    Videos {
        left: PathBuf,
        right: PathBuf,
    },
}

/// An opened drive.
#[derive(Debug, Clone)]
pub struct Drive {
    pub left: PathBuf,
    pub right: PathBuf,
    source: Source,
    /// As read (the rectified camera; the raw cameras where the file gives them).
    pub calibration: StereoCalibration,
    /// The raw cameras when the pair is rectified before stereo (`--rectify`).
    pub cameras: Option<Arc<StereoCameras>>,
    max_dim: u32,
}

const IMAGE_EXTENSIONS: &[&str] = &["png", "jpg", "jpeg"];

/// The image files of `dir`, sorted by name (hidden files and other extensions skipped).
fn images(flag: &str, dir: &Path) -> Result<Vec<PathBuf>, DriveError> {
    let rd = std::fs::read_dir(dir).map_err(|e| DriveError::Input(format!("{flag} {}: cannot list: {e}", dir.display())))?;
    let mut files: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            let hidden = p.file_name().and_then(|n| n.to_str()).is_none_or(|n| n.starts_with('.'));
            let ext = p.extension().and_then(|x| x.to_str()).map(str::to_ascii_lowercase);
            !hidden && p.is_file() && ext.is_some_and(|x| IMAGE_EXTENSIONS.contains(&x.as_str()))
        })
        .collect();
    files.sort();
    if files.is_empty() {
        return Err(DriveError::Input(format!("{flag} {}: holds no PNG or JPEG images", dir.display())));
    }
    Ok(files)
}

/// One time in seconds per non-empty line, finite and never going back (a times file, KITTI's
/// `times.txt`); errors name the line.
pub fn parse_times(text: &str) -> Result<Vec<f64>, String> {
    let mut times: Vec<f64> = Vec::new();
    for (i, line) in text.lines().enumerate().filter(|(_, l)| !l.trim().is_empty()) {
        let t = line
            .trim()
            .parse::<f64>()
            .ok()
            .filter(|t| t.is_finite())
            .ok_or_else(|| format!("line {}: {:?} is not a time in seconds", i + 1, line.trim()))?;
        if let Some(&last) = times.last() {
            if t < last {
                return Err(format!("line {}: time {t} goes back from {last}", i + 1));
            }
        }
        times.push(t);
    }
    Ok(times)
}

fn read(flag: &str, path: &Path) -> Result<Vec<u8>, DriveError> {
    std::fs::read(path).map_err(|e| DriveError::Input(format!("{flag} {}: cannot read: {e}", path.display())))
}

/// An image file as it is, its size from the header.
fn encoded(field: &'static str, path: &Path) -> Result<ImageData, DriveError> {
    let data = read(&format!("--{field}"), path)?;
    let (width, height) = image_io::sniff_size(field, &data).map_err(|e| DriveError::Input(format!("{}: {e}", path.display())))?;
    Ok(ImageData::Encoded { data, width, height })
}

/// A frame's stamp: nanoseconds since the drive's first frame, plus 1 (a recorded frame's stamp
/// 0 means "none"), so frame times keep their exact differences.
fn stamp_ns(since_first_s: f64) -> i64 {
    ((since_first_s * 1e9).round() as i64).saturating_add(1).max(1)
}

impl Drive {
    /// Opens the drive: `left`/`right` two folders or two video files; `calibration` reads the
    /// calibration, given the first left image's size (OpenCV files without one need it).
    pub fn open(
        left: &Path,
        right: &Path,
        calibration: impl FnOnce(Option<(u32, u32)>) -> Result<StereoCalibration, CalibError>,
        o: &DriveOptions,
    ) -> Result<Self, DriveError> {
        let input = |m: String| DriveError::Input(m);
        let (source, first) = match (left.is_dir(), right.is_dir()) {
            (true, true) => {
                let (l, r) = (images("--left", left)?, images("--right", right)?);
                if l.len() != r.len() {
                    return Err(input(format!(
                        "--left {} holds {} images but --right {} holds {}: the views must pair up (files in name order)",
                        left.display(),
                        l.len(),
                        right.display(),
                        r.len()
                    )));
                }
                let times = match (o.rate_hz, &o.times) {
                    (Some(_), Some(_)) => return Err(input("--rate and --times: give one".into())),
                    (None, None) => {
                        return Err(input(
                            "a drive of image folders needs its frame times: --rate HZ or --times FILE (one time in seconds per line)"
                                .into(),
                        ))
                    }
                    (Some(hz), None) => {
                        if !(hz.is_finite() && hz > 0.0 && hz <= 10_000.0) {
                            return Err(input(format!("--rate: {hz} is not a frame rate in Hz (0 < rate <= 10000)")));
                        }
                        (0..l.len()).map(|i| i as f64 / hz).collect()
                    }
                    (None, Some(p)) => {
                        let text = std::fs::read_to_string(p).map_err(|e| input(format!("--times {}: cannot read: {e}", p.display())))?;
                        let times = parse_times(&text).map_err(|e| input(format!("--times {}: {e}", p.display())))?;
                        if times.len() < l.len() {
                            return Err(input(format!(
                                "--times {}: {} time stamps for {} pairs",
                                p.display(),
                                times.len(),
                                l.len()
                            )));
                        }
                        times
                    }
                };
                let first = encoded("left", &l[0])?.size();
                (Source::Folders { left: l, right: r, times }, first)
            }
            (false, false) => {
                if o.rate_hz.is_some() || o.times.is_some() {
                    return Err(input(
                        "--rate/--times: a video drive is timed by its container's frame times".into(),
                    ));
                }
                let mut v = VideoFile::open(left)?;
                VideoFile::open(right)?;
                let first = v
                    .next_frame()?
                    .ok_or_else(|| input(format!("--left {}: the video holds no frames", left.display())))?;
                (
                    Source::Videos {
                        left: left.to_path_buf(),
                        right: right.to_path_buf(),
                    },
                    (first.frame.width, first.frame.height),
                )
            }
            _ => {
                return Err(input(format!(
                    "--left {} and --right {}: give two folders of images or two video files",
                    left.display(),
                    right.display()
                )))
            }
        };
        let calibration = calibration(Some(first))?;
        calibration.check_size("the first left image", first.0, first.1)?;
        let cameras = calibration.rectification(o.rectify)?.cloned().map(Arc::new);
        // Checked here, so cameras no maps can be made of are named before any frame (the maps
        // are built once, for the camera id the frames run as: `stages::rectify::Rectifiers`).
        if let Some(c) = &cameras {
            c.validate().map_err(|e| CalibError::file(&calibration.source, e.to_string()))?;
        }
        Ok(Self {
            left: left.to_path_buf(),
            right: right.to_path_buf(),
            source,
            calibration,
            cameras,
            max_dim: o.max_dim,
        })
    }

    /// `folders` or `videos`.
    pub fn layout(&self) -> &'static str {
        match self.source {
            Source::Folders { .. } => "folders",
            Source::Videos { .. } => "videos",
        }
    }

    /// Pairs of a folder drive (`None` for videos: known once read).
    pub fn pairs(&self) -> Option<usize> {
        match &self.source {
            Source::Folders { left, .. } => Some(left.len()),
            Source::Videos { .. } => None,
        }
    }

    fn pair(&self, index: usize, frame_id: String, t_s: f64, left: ImageData, right: ImageData) -> Result<RecordedFrame, DriveError> {
        let (lw, lh) = left.size();
        let (rw, rh) = right.size();
        if (lw, lh) != (rw, rh) {
            return Err(DriveError::Input(format!(
                "frame {frame_id}: right {rw}x{rh} differs from left {lw}x{lh} ({})",
                self.right.display()
            )));
        }
        if lw.max(lh) > self.max_dim {
            return Err(DriveError::Input(format!(
                "frame {frame_id}: {lw}x{lh} exceeds limits.max_dim = {}",
                self.max_dim
            )));
        }
        self.calibration.check_size(&format!("frame {frame_id}"), lw, lh)?;
        Ok(RecordedFrame {
            index,
            frame_id,
            stamp_ns: stamp_ns(t_s),
            log_time_ns: 0,
            left,
            second: Second::Right(right),
            calibration: self.calibration.calibration,
            cameras: self.cameras.clone(),
            left_message: None,
        })
    }

    /// Hands each pair to `each` in order until it returns false; a pair that cannot be read is
    /// handed as its error, and the pass stops there.
    pub fn for_each(&self, each: &mut dyn FnMut(Result<RecordedFrame, DriveError>) -> bool) -> Result<(), DriveError> {
        match &self.source {
            Source::Folders { left, right, times } => {
                let t0 = times.first().copied().unwrap_or(0.0);
                for (i, ((l, r), &t)) in left.iter().zip(right).zip(times).enumerate() {
                    let id = l
                        .file_stem()
                        .and_then(|s| s.to_str())
                        .map_or_else(|| format!("{i:06}"), String::from);
                    let item = encoded("left", l)
                        .and_then(|a| Ok((a, encoded("right", r)?)))
                        .and_then(|(a, b)| self.pair(i, id, t - t0, a, b));
                    let failed = item.is_err();
                    if !each(item) || failed {
                        break;
                    }
                }
            }
            Source::Videos { left, right } => {
                let (mut lv, mut rv) = (VideoFile::open(left)?, VideoFile::open(right)?);
                let mut last: Option<f64> = None;
                let mut t0 = None;
                for i in 0usize.. {
                    let (a, b) = (lv.next_frame()?, rv.next_frame()?);
                    let item = match (a, b) {
                        (None, None) => break,
                        (Some(_), None) | (None, Some(_)) => Err(DriveError::Input(format!(
                            "--left {} and --right {}: one video ends after {i} frames, the other goes on (the views must pair up)",
                            left.display(),
                            right.display()
                        ))),
                        (Some(a), Some(b)) => {
                            let interval = last.map(|l| a.time_s - l);
                            if interval.is_some_and(|d| d <= 0.0) {
                                Err(DriveError::Input(format!(
                                    "--left {}: frame {i} at {:.6} s does not follow the one before (at {:.6} s): the container gives no usable frame times",
                                    left.display(),
                                    a.time_s,
                                    last.unwrap_or_default()
                                )))
                            } else if (a.time_s - b.time_s).abs() > 0.5 * interval.unwrap_or(f64::INFINITY).min(1.0) {
                                Err(DriveError::Input(format!(
                                    "frame {i}: left at {:.6} s and right at {:.6} s are not one pair (the videos must start together at one rate)",
                                    a.time_s, b.time_s
                                )))
                            } else {
                                last = Some(a.time_s);
                                let raw = |f: crate::recordings::video::DecodedFrame| ImageData::Raw {
                                    width: f.width,
                                    height: f.height,
                                    stride: f.stride,
                                    format: PixelFormat::Bgr8,
                                    data: f.bgr,
                                };
                                let first = *t0.get_or_insert(a.time_s);
                                self.pair(i, format!("{i:06}"), a.time_s - first, raw(a.frame), raw(b.frame))
                            }
                        }
                    };
                    let failed = item.is_err();
                    if !each(item) || failed {
                        break;
                    }
                }
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn times_files_name_the_bad_line() {
        assert_eq!(parse_times("0\n0.1\n\n0.2\n").unwrap(), vec![0.0, 0.1, 0.2]);
        assert!(parse_times("0\nabc\n").unwrap_err().starts_with("line 2: \"abc\""));
        assert!(parse_times("0.5\n0.2\n").unwrap_err().starts_with("line 2: time 0.2 goes back"));
        assert!(parse_times("inf\n").unwrap_err().starts_with("line 1"));
    }
}
