//! Reading images and depth maps from files, encoded bytes (PNG/JPEG) and raw pixel buffers.
//!
//! Sizes are read from the PNG/JPEG header and checked against the limit *before* decoding, so a
//! small file that declares a huge image is refused without allocating it.

use std::path::Path;

use opencv::core::{Mat, MatTraitConst, Vector, CV_16U, CV_32F, CV_8UC1, CV_8UC3};
use opencv::imgcodecs;
use opencv::imgproc;
use opencv::prelude::*;

use crate::frame::DepthMap;

#[derive(Debug, thiserror::Error)]
pub enum ImageError {
    #[error("{field}: cannot read {path}: {source}")]
    Read {
        field: &'static str,
        path: String,
        source: std::io::Error,
    },
    #[error("{field}: empty image data")]
    EmptyData { field: &'static str },
    #[error("{field}: not a PNG or JPEG image")]
    UnknownFormat { field: &'static str },
    #[error("{field}: truncated or corrupt {format} header")]
    BadHeader { field: &'static str, format: &'static str },
    #[error("{field}: declared size {width}x{height} exceeds the size limit {limit}x{limit}")]
    TooLarge {
        field: &'static str,
        width: u32,
        height: u32,
        limit: u32,
    },
    #[error("{field}: image could not be decoded (truncated or corrupt)")]
    Undecodable { field: &'static str },
    #[error("{field}: raw image {detail}")]
    Raw { field: &'static str, detail: String },
    #[error("{field}: depth map must be a 16-bit single-channel PNG (metres = value/256), got {detail}")]
    DepthFormat { field: &'static str, detail: String },
    #[error("{field}: {source}")]
    OpenCv { field: &'static str, source: opencv::Error },
}

/// Pixel layout of a raw buffer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelFormat {
    Bgr8,
    Rgb8,
    Gray8,
}

impl PixelFormat {
    pub fn channels(&self) -> usize {
        match self {
            PixelFormat::Bgr8 | PixelFormat::Rgb8 => 3,
            PixelFormat::Gray8 => 1,
        }
    }
}

/// Width and height declared by a PNG or JPEG header.
pub fn sniff_size(field: &'static str, data: &[u8]) -> Result<(u32, u32), ImageError> {
    if data.is_empty() {
        return Err(ImageError::EmptyData { field });
    }
    if data.starts_with(b"\x89PNG\r\n\x1a\n") {
        if data.len() < 24 || &data[12..16] != b"IHDR" {
            return Err(ImageError::BadHeader { field, format: "PNG" });
        }
        let w = u32::from_be_bytes([data[16], data[17], data[18], data[19]]);
        let h = u32::from_be_bytes([data[20], data[21], data[22], data[23]]);
        return Ok((w, h));
    }
    if data.starts_with(&[0xFF, 0xD8]) {
        // Walk the JPEG markers to the first start-of-frame.
        let mut i = 2usize;
        while i + 4 <= data.len() {
            if data[i] != 0xFF {
                return Err(ImageError::BadHeader { field, format: "JPEG" });
            }
            let marker = data[i + 1];
            if marker == 0xFF {
                i += 1;
                continue;
            }
            if marker == 0xD8 || (0xD0..=0xD7).contains(&marker) || marker == 0x01 {
                i += 2;
                continue;
            }
            let len = usize::from(u16::from_be_bytes([data[i + 2], data[i + 3]]));
            let is_sof = matches!(marker, 0xC0..=0xCF) && !matches!(marker, 0xC4 | 0xC8 | 0xCC);
            if is_sof {
                if i + 9 > data.len() {
                    break;
                }
                let h = u32::from(u16::from_be_bytes([data[i + 5], data[i + 6]]));
                let w = u32::from(u16::from_be_bytes([data[i + 7], data[i + 8]]));
                return Ok((w, h));
            }
            if len < 2 {
                break;
            }
            i += 2 + len;
        }
        return Err(ImageError::BadHeader { field, format: "JPEG" });
    }
    Err(ImageError::UnknownFormat { field })
}

fn check_declared(field: &'static str, data: &[u8], max_dim: u32) -> Result<(), ImageError> {
    let (w, h) = sniff_size(field, data)?;
    if w > max_dim || h > max_dim {
        return Err(ImageError::TooLarge {
            field,
            width: w,
            height: h,
            limit: max_dim,
        });
    }
    if w == 0 || h == 0 {
        return Err(ImageError::BadHeader {
            field,
            format: if data[0] == 0x89 { "PNG" } else { "JPEG" },
        });
    }
    // A file cut short never reaches the decoder (whose library would print its own complaints).
    let tail = &data[data.len().saturating_sub(64)..];
    let complete = if data[0] == 0x89 {
        tail.windows(8).any(|w| w == b"IEND\xaeB`\x82")
    } else {
        tail.windows(2).any(|w| w == [0xFF, 0xD9])
    };
    if !complete {
        return Err(ImageError::Undecodable { field });
    }
    Ok(())
}

/// Decodes PNG/JPEG bytes into 8-bit BGR.
pub fn decode_image(field: &'static str, data: &[u8], max_dim: u32) -> Result<Mat, ImageError> {
    check_declared(field, data, max_dim)?;
    let buf = Vector::<u8>::from_slice(data);
    let m = imgcodecs::imdecode(&buf, imgcodecs::IMREAD_COLOR).map_err(|source| ImageError::OpenCv { field, source })?;
    if m.empty() {
        return Err(ImageError::Undecodable { field });
    }
    Ok(m)
}

/// Whether the file at `path` starts as a PNG or JPEG does (its first bytes; false when it
/// cannot be read).
pub fn is_image_file(path: &Path) -> bool {
    use std::io::Read;
    let mut head = [0u8; 8];
    let n = std::fs::File::open(path).and_then(|mut f| f.read(&mut head)).unwrap_or(0);
    head[..n].starts_with(b"\x89PNG\r\n\x1a\n") || head[..n].starts_with(&[0xFF, 0xD8, 0xFF])
}

/// Reads a PNG/JPEG file into 8-bit BGR.
pub fn read_image(field: &'static str, path: &Path, max_dim: u32) -> Result<Mat, ImageError> {
    let data = read_file(field, path)?;
    decode_image(field, &data, max_dim)
}

fn read_file(field: &'static str, path: &Path) -> Result<Vec<u8>, ImageError> {
    std::fs::read(path).map_err(|source| ImageError::Read {
        field,
        path: path.display().to_string(),
        source,
    })
}

/// Declared size of a raw buffer: not zero, within the limit.
fn check_raw_dims(field: &'static str, width: u32, height: u32, max_dim: u32) -> Result<(), ImageError> {
    if width == 0 || height == 0 {
        return Err(ImageError::Raw {
            field,
            detail: format!("has zero size {width}x{height}"),
        });
    }
    if width > max_dim || height > max_dim {
        return Err(ImageError::TooLarge {
            field,
            width,
            height,
            limit: max_dim,
        });
    }
    Ok(())
}

/// Wraps a raw pixel buffer (rows of `stride` bytes) as 8-bit BGR.
pub fn raw_image(
    field: &'static str,
    data: &[u8],
    width: u32,
    height: u32,
    stride: u32,
    format: PixelFormat,
    max_dim: u32,
) -> Result<Mat, ImageError> {
    check_raw_dims(field, width, height, max_dim)?;
    let row = width as usize * format.channels();
    let stride = if stride == 0 { row } else { stride as usize };
    if stride < row {
        return Err(ImageError::Raw {
            field,
            detail: format!("stride {stride} is less than width·channels {row}"),
        });
    }
    let need = stride * height as usize;
    if data.len() != need {
        return Err(ImageError::Raw {
            field,
            detail: format!("data length {} != stride·height = {stride}·{height} = {need}", data.len()),
        });
    }
    let typ = if format.channels() == 3 { CV_8UC3 } else { CV_8UC1 };
    let mut packed = Mat::new_rows_cols_with_default(height as i32, width as i32, typ, 0.into())
        .map_err(|source| ImageError::OpenCv { field, source })?;
    {
        let dst = packed.data_bytes_mut().map_err(|source| ImageError::OpenCv { field, source })?;
        for y in 0..height as usize {
            dst[y * row..(y + 1) * row].copy_from_slice(&data[y * stride..y * stride + row]);
        }
    }
    let cv = |source| ImageError::OpenCv { field, source };
    match format {
        PixelFormat::Bgr8 => Ok(packed),
        PixelFormat::Rgb8 => {
            let mut out = Mat::default();
            imgproc::cvt_color_def(&packed, &mut out, imgproc::COLOR_RGB2BGR).map_err(cv)?;
            Ok(out)
        }
        PixelFormat::Gray8 => {
            let mut out = Mat::default();
            imgproc::cvt_color_def(&packed, &mut out, imgproc::COLOR_GRAY2BGR).map_err(cv)?;
            Ok(out)
        }
    }
}

/// Decodes a uint16 PNG depth map (metres = value/256, 0 = unknown; the KITTI depth format).
pub fn decode_depth_png(field: &'static str, data: &[u8], max_dim: u32) -> Result<DepthMap, ImageError> {
    check_declared(field, data, max_dim)?;
    let buf = Vector::<u8>::from_slice(data);
    let m = imgcodecs::imdecode(&buf, imgcodecs::IMREAD_UNCHANGED).map_err(|source| ImageError::OpenCv { field, source })?;
    if m.empty() {
        return Err(ImageError::Undecodable { field });
    }
    if m.typ() != CV_16U {
        return Err(ImageError::DepthFormat {
            field,
            detail: format!("{} channel(s) of depth {}", m.channels(), m.depth()),
        });
    }
    let mut metres = Mat::default();
    m.convert_to(&mut metres, CV_32F, 1.0 / 256.0, 0.0)
        .map_err(|source| ImageError::OpenCv { field, source })?;
    Ok(DepthMap { metres })
}

/// Reads a uint16 PNG depth map file.
pub fn read_depth_png(field: &'static str, path: &Path, max_dim: u32) -> Result<DepthMap, ImageError> {
    let data = read_file(field, path)?;
    decode_depth_png(field, &data, max_dim)
}

/// Wraps raw little-endian float32 metres (row-major, `width·height` values) as a depth map;
/// non-finite and non-positive values mean unknown.
pub fn raw_depth_f32(field: &'static str, data: &[u8], width: u32, height: u32, max_dim: u32) -> Result<DepthMap, ImageError> {
    check_raw_dims(field, width, height, max_dim)?;
    let need = width as usize * height as usize * 4;
    if data.len() != need {
        return Err(ImageError::Raw {
            field,
            detail: format!("float32 data length {} != width·height·4 = {need}", data.len()),
        });
    }
    let mut metres = Mat::new_rows_cols_with_default(height as i32, width as i32, CV_32F, 0.into())
        .map_err(|source| ImageError::OpenCv { field, source })?;
    let dst = metres
        .data_typed_mut::<f32>()
        .map_err(|source| ImageError::OpenCv { field, source })?;
    for (d, c) in dst.iter_mut().zip(data.chunks_exact(4)) {
        let v = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
        *d = if v.is_finite() && v > 0.0 { v } else { 0.0 };
    }
    Ok(DepthMap { metres })
}

/// Encodes a depth map as a uint16 PNG (metres·256, saturating).
pub fn encode_depth_png(depth: &DepthMap) -> opencv::Result<Vec<u8>> {
    let mut u16m = Mat::default();
    depth.metres.convert_to(&mut u16m, CV_16U, 256.0, 0.0)?;
    let mut buf = Vector::<u8>::new();
    imgcodecs::imencode(".png", &u16m, &mut buf, &Vector::new())?;
    Ok(buf.to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn png_bomb_is_refused_before_decoding() {
        // A PNG signature with an IHDR declaring 100000x100000.
        let mut data = b"\x89PNG\r\n\x1a\n\0\0\0\x0dIHDR".to_vec();
        data.extend_from_slice(&100_000u32.to_be_bytes());
        data.extend_from_slice(&100_000u32.to_be_bytes());
        data.extend_from_slice(&[8, 2, 0, 0, 0, 0, 0, 0, 0]);
        let err = decode_image("left", &data, 4096).unwrap_err();
        assert!(matches!(err, ImageError::TooLarge { field: "left", .. }), "{err}");
    }

    #[test]
    fn garbage_and_truncation_are_errors() {
        assert!(matches!(
            decode_image("left", b"hello", 4096),
            Err(ImageError::UnknownFormat { .. })
        ));
        assert!(matches!(decode_image("left", b"", 4096), Err(ImageError::EmptyData { .. })));
        let img = crate::frame::bgr_image(32, 16).unwrap();
        let mut buf = Vector::<u8>::new();
        imgcodecs::imencode(".png", &img, &mut buf, &Vector::new()).unwrap();
        let bytes = buf.to_vec();
        assert_eq!(sniff_size("left", &bytes).unwrap(), (32, 16));
        let truncated = &bytes[..bytes.len() / 2];
        assert!(decode_image("left", truncated, 4096).is_err());
        let ok = decode_image("left", &bytes, 4096).unwrap();
        assert_eq!((ok.cols(), ok.rows()), (32, 16));
    }

    #[test]
    fn jpeg_header_size_is_read() {
        let img = crate::frame::bgr_image(40, 24).unwrap();
        let mut buf = Vector::<u8>::new();
        imgcodecs::imencode(".jpg", &img, &mut buf, &Vector::new()).unwrap();
        assert_eq!(sniff_size("left", &buf.to_vec()).unwrap(), (40, 24));
    }

    #[test]
    fn raw_length_must_match_stride() {
        let data = vec![0u8; 10 * 4 * 3];
        assert!(raw_image("left", &data, 10, 4, 0, PixelFormat::Rgb8, 4096).is_ok());
        let e = raw_image("left", &data[1..], 10, 4, 0, PixelFormat::Rgb8, 4096).unwrap_err();
        assert!(e.to_string().contains("stride"), "{e}");
        let padded = vec![7u8; 32 * 4];
        let m = raw_image("left", &padded, 10, 4, 32, PixelFormat::Bgr8, 4096).unwrap();
        assert_eq!((m.cols(), m.rows()), (10, 4));
    }

    #[test]
    fn depth_png_round_trip() {
        let mut m = Mat::new_rows_cols_with_default(4, 6, CV_32F, 0.into()).unwrap();
        *m.at_2d_mut::<f32>(1, 2).unwrap() = 42.5;
        let d = DepthMap { metres: m };
        let png = encode_depth_png(&d).unwrap();
        let back = decode_depth_png("depth", &png, 4096).unwrap();
        assert_eq!(back.at(2, 1), Some(42.5));
        assert_eq!(back.at(0, 0), None);
    }
}
