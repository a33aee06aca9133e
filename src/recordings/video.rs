//! H.264 / H.265 camera streams (`foxglove.CompressedVideo`, Annex B, one frame per message)
//! decoded with FFmpeg's libavcodec through `ffmpeg-next`; frames leave as packed BGR through
//! libswscale. One [`VideoDecoder`] per camera; each packet carries its message's stamp as the
//! presentation time, so frames that a decoder hands out later (reordering, frame threads) keep
//! the stamp they were recorded with.
//!
//! [`VideoFile`]: a video file (any container and codec this FFmpeg reads: MP4, MKV, AVI, …)
//! demuxed by libavformat, its frames with their times from the container (presentation time ×
//! the stream's time base).

use ffmpeg_next as ffmpeg;

#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    /// A video file that cannot be opened, demuxed or decoded (`path` names it).
    #[error("{path}: {detail}")]
    File { path: String, detail: String },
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

    /// A decoder for the video stream `stream` of an opened file.
    fn for_stream(topic: &str, stream: &ffmpeg::format::stream::Stream<'_>) -> Result<Self, VideoError> {
        let err = |detail: String| VideoError::Codec {
            topic: topic.into(),
            detail,
        };
        let ctx = ffmpeg::codec::Context::from_parameters(stream.parameters()).map_err(|e| err(format!("codec parameters: {e}")))?;
        let format = format!("{:?}", ctx.id()).to_ascii_lowercase();
        let decoder = ctx
            .decoder()
            .video()
            .map_err(|e| err(format!("cannot open the {format} decoder: {e}")))?;
        Ok(Self {
            topic: topic.into(),
            format,
            decoder,
            scaler: None,
        })
    }

    /// The format it decodes.
    pub fn format(&self) -> &str {
        &self.format
    }

    /// Feeds a demuxed packet as it is (its own presentation time); returns the frames that
    /// became ready.
    fn push_packet(&mut self, packet: &ffmpeg::Packet) -> Result<Vec<DecodedFrame>, VideoError> {
        self.decoder.send_packet(packet).map_err(|e| VideoError::Codec {
            topic: self.topic.clone(),
            detail: format!("packet at pts {:?}: {e}", packet.pts()),
        })?;
        self.drain()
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

/// A video file read frame by frame: its best video stream, decoded in presentation order.
pub struct VideoFile {
    path: String,
    input: ffmpeg::format::context::Input,
    stream: usize,
    /// The stream's time base, seconds per tick.
    tick_s: f64,
    decoder: VideoDecoder,
    ready: std::collections::VecDeque<DecodedFrame>,
    ended: bool,
}

impl std::fmt::Debug for VideoFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("VideoFile")
            .field("path", &self.path)
            .field("stream", &self.stream)
            .finish()
    }
}

/// A frame of a video file: BGR pixels and its time from the container, seconds.
#[derive(Debug, Clone)]
pub struct FileFrame {
    pub time_s: f64,
    pub frame: DecodedFrame,
}

impl VideoFile {
    /// Opens `path` and its best video stream's decoder.
    pub fn open(path: &std::path::Path) -> Result<Self, VideoError> {
        let name = path.display().to_string();
        let err = |detail: String| VideoError::File {
            path: name.clone(),
            detail,
        };
        if !path.is_file() {
            return Err(err("no such file".into()));
        }
        ffmpeg::init().map_err(|e| err(format!("FFmpeg init: {e}")))?;
        // libav's own lines (a container it cannot probe, a damaged packet) would add to the one
        // error line this reader gives; fatal ones only.
        ffmpeg::util::log::set_level(ffmpeg::util::log::Level::Fatal);
        let input = ffmpeg::format::input(path).map_err(|e| err(format!("not a video file FFmpeg can read: {e}")))?;
        let stream = input
            .streams()
            .best(ffmpeg::media::Type::Video)
            .ok_or_else(|| err("holds no video stream".into()))?;
        let tb = stream.time_base();
        if tb.numerator() <= 0 || tb.denominator() <= 0 {
            return Err(err(format!("the video stream's time base {tb} gives no frame times")));
        }
        let decoder = VideoDecoder::for_stream(&name, &stream).map_err(|e| err(e.to_string()))?;
        let index = stream.index();
        Ok(Self {
            tick_s: f64::from(tb.numerator()) / f64::from(tb.denominator()),
            stream: index,
            input,
            decoder,
            path: name,
            ready: Default::default(),
            ended: false,
        })
    }

    pub fn path(&self) -> &str {
        &self.path
    }

    /// The next frame in presentation order, `None` at the end.
    pub fn next_frame(&mut self) -> Result<Option<FileFrame>, VideoError> {
        loop {
            if let Some(f) = self.ready.pop_front() {
                return Ok(Some(FileFrame {
                    time_s: f.stamp_ns as f64 * self.tick_s,
                    frame: f,
                }));
            }
            if self.ended {
                return Ok(None);
            }
            let mut packet = ffmpeg::Packet::empty();
            match packet.read(&mut self.input) {
                Ok(()) => {
                    if packet.stream() == self.stream {
                        let frames = self.decoder.push_packet(&packet).map_err(|e| VideoError::File {
                            path: self.path.clone(),
                            detail: e.to_string(),
                        })?;
                        self.ready.extend(frames);
                    }
                }
                Err(ffmpeg::Error::Eof) => {
                    self.ended = true;
                    let frames = self.decoder.finish().map_err(|e| VideoError::File {
                        path: self.path.clone(),
                        detail: e.to_string(),
                    })?;
                    self.ready.extend(frames);
                }
                Err(e) => {
                    return Err(VideoError::File {
                        path: self.path.clone(),
                        detail: format!("demuxing stopped: {e} (a truncated or damaged file)"),
                    })
                }
            }
        }
    }
}
