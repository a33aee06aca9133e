//! H.264 / H.265 camera streams (`foxglove.CompressedVideo`, Annex B, one frame per message)
//! decoded with FFmpeg's libavcodec through `ffmpeg-next`; frames leave as packed BGR through
//! libswscale. One [`VideoDecoder`] per camera; each packet carries its message's stamp as the
//! presentation time, so frames that a decoder hands out later (reordering, frame threads) keep
//! the stamp they were recorded with.

use ffmpeg_next as ffmpeg;

#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    #[error("{topic}: video format {format:?} is not supported (h264 or h265)")]
    Format { topic: String, format: String },
    #[error("{topic}: libavcodec: {detail}")]
    Codec { topic: String, detail: String },
}

/// A decoded frame: packed BGR rows of `stride` bytes.
#[derive(Debug, Clone)]
pub struct DecodedFrame {
    pub stamp_ns: i64,
    pub width: u32,
    pub height: u32,
    pub stride: u32,
    pub bgr: Vec<u8>,
}

/// One camera's decoder.
pub struct VideoDecoder {
    topic: String,
    format: String,
    decoder: ffmpeg::decoder::Video,
    scaler: Option<(ffmpeg::format::Pixel, u32, u32, ffmpeg::software::scaling::Context)>,
}

impl std::fmt::Debug for VideoDecoder {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VideoDecoder")
            .field("topic", &self.topic)
            .field("format", &self.format)
            .finish()
    }
}

impl VideoDecoder {
    /// A decoder for `format` (`h264` or `h265`, as `foxglove.CompressedVideo` names them).
    pub fn new(topic: &str, format: &str) -> Result<Self, VideoError> {
        let err = |detail: String| VideoError::Codec {
            topic: topic.into(),
            detail,
        };
        let id = match format.to_ascii_lowercase().as_str() {
            "h264" => ffmpeg::codec::Id::H264,
            "h265" | "hevc" => ffmpeg::codec::Id::HEVC,
            _ => {
                return Err(VideoError::Format {
                    topic: topic.into(),
                    format: format.into(),
                })
            }
        };
        ffmpeg::init().map_err(|e| err(format!("init: {e}")))?;
        let codec = ffmpeg::decoder::find(id).ok_or_else(|| err(format!("no {format} decoder in this FFmpeg build")))?;
        let decoder = ffmpeg::codec::Context::new_with_codec(codec)
            .decoder()
            .video()
            .map_err(|e| err(format!("cannot open the {format} decoder: {e}")))?;
        Ok(Self {
            topic: topic.into(),
            format: format.into(),
            decoder,
            scaler: None,
        })
    }

    /// The format it decodes.
    pub fn format(&self) -> &str {
        &self.format
    }

    /// Feeds one message's packet; returns the frames that became ready.
    pub fn push(&mut self, data: &[u8], stamp_ns: i64) -> Result<Vec<DecodedFrame>, VideoError> {
        let mut packet = ffmpeg::Packet::copy(data);
        packet.set_pts(Some(stamp_ns));
        packet.set_dts(Some(stamp_ns));
        self.decoder.send_packet(&packet).map_err(|e| VideoError::Codec {
            topic: self.topic.clone(),
            detail: format!("packet at {stamp_ns} ns: {e}"),
        })?;
        self.drain()
    }

    /// Signals the end of the stream; returns the frames still inside the decoder.
    pub fn finish(&mut self) -> Result<Vec<DecodedFrame>, VideoError> {
        self.decoder.send_eof().map_err(|e| VideoError::Codec {
            topic: self.topic.clone(),
            detail: format!("end of stream: {e}"),
        })?;
        self.drain()
    }

    fn drain(&mut self) -> Result<Vec<DecodedFrame>, VideoError> {
        let mut out = Vec::new();
        let mut frame = ffmpeg::frame::Video::empty();
        while self.decoder.receive_frame(&mut frame).is_ok() {
            out.push(self.convert(&frame)?);
        }
        Ok(out)
    }

    fn convert(&mut self, frame: &ffmpeg::frame::Video) -> Result<DecodedFrame, VideoError> {
        let err = |detail: String| VideoError::Codec {
            topic: self.topic.clone(),
            detail,
        };
        let (fmt, w, h) = (frame.format(), frame.width(), frame.height());
        let stale = !matches!(&self.scaler, Some((f, sw, sh, _)) if *f == fmt && *sw == w && *sh == h);
        if stale {
            let ctx = ffmpeg::software::scaling::Context::get(
                fmt,
                w,
                h,
                ffmpeg::format::Pixel::BGR24,
                w,
                h,
                ffmpeg::software::scaling::Flags::BILINEAR,
            )
            .map_err(|e| err(format!("swscale {fmt:?} {w}x{h} -> BGR: {e}")))?;
            self.scaler = Some((fmt, w, h, ctx));
        }
        let Some((_, _, _, scaler)) = self.scaler.as_mut() else {
            return Err(err("no scaler".into()));
        };
        let mut bgr = ffmpeg::frame::Video::empty();
        scaler.run(frame, &mut bgr).map_err(|e| err(format!("swscale: {e}")))?;
        let stride = bgr.stride(0);
        let rows = h as usize;
        let data = bgr.data(0);
        let need = stride * rows;
        if data.len() < need {
            return Err(err(format!("BGR frame holds {} bytes, {need} expected", data.len())));
        }
        Ok(DecodedFrame {
            stamp_ns: frame.pts().unwrap_or_default(),
            width: w,
            height: h,
            stride: stride as u32,
            bgr: data[..need].to_vec(),
        })
    }
}
