//! The annotated MCAP file of a replay (`--out-mcap`): the [`Channels`] on their own context with
//! the Foxglove SDK's MCAP writer as the one sink (zstd chunks, summary and indexes), so the file
//! opens in Foxglove with the boxes on the drive.

use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use foxglove::{Context, McapWriterHandle};

use crate::recordings::annotate::{Annotated, Channels};
use crate::recordings::RecordingError;

/// An annotated recording being written.
pub struct McapOutput {
    path: PathBuf,
    channels: Channels,
    writer: McapWriterHandle<BufWriter<std::fs::File>>,
    frames: usize,
    _ctx: Arc<Context>,
}

impl std::fmt::Debug for McapOutput {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("McapOutput")
            .field("path", &self.path)
            .field("frames", &self.frames)
            .finish()
    }
}

fn write_err(path: &Path, detail: impl std::fmt::Display) -> RecordingError {
    RecordingError::Write {
        path: path.display().to_string(),
        detail: detail.to_string(),
    }
}

impl McapOutput {
    /// Creates (or replaces) `path`.
    pub fn create(path: &Path) -> Result<Self, RecordingError> {
        let file = std::fs::File::create(path).map_err(|e| write_err(path, format!("cannot create: {e}")))?;
        let ctx = Context::new();
        let writer = ctx.mcap_writer().create(BufWriter::new(file)).map_err(|e| write_err(path, e))?;
        let channels = Channels::new(&ctx).map_err(|e| write_err(path, e))?;
        Ok(Self {
            path: path.to_path_buf(),
            channels,
            writer,
            frames: 0,
            _ctx: ctx,
        })
    }

    /// Writes one frame's messages.
    pub fn write(&mut self, a: &Annotated<'_>) -> Result<(), RecordingError> {
        self.channels.publish(a).map_err(|e| write_err(&self.path, e))?;
        self.frames += 1;
        Ok(())
    }

    /// Frames written so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Finishes the file (summary, indexes, end magic).
    pub fn close(self) -> Result<PathBuf, RecordingError> {
        let w = self.writer.close().map_err(|e| write_err(&self.path, e))?;
        w.into_inner()
            .map_err(|e| write_err(&self.path, e.error()))?
            .sync_all()
            .map_err(|e| write_err(&self.path, e))?;
        Ok(self.path)
    }
}
