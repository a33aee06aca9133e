//! Logging: the `[log]` section and the `tracing` subscriber the binary installs (stderr).

use serde::{Deserialize, Serialize};

/// The `[log]` section.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LogConfig {
    /// `text` or `json`.
    pub format: String,
    /// A `tracing` filter such as `info` or `farsight=debug` (`RUST_LOG` wins when set).
    pub level: String,
}

impl Default for LogConfig {
    fn default() -> Self {
        Self {
            format: "text".into(),
            level: "info".into(),
        }
    }
}

/// Colour (ANSI escapes) only on a terminal, and never when `NO_COLOR` is set to anything but
/// "" (<https://no-color.org>): a log written to a file or to journald stays plain text.
pub fn colour(stream_is_terminal: bool, no_color: Option<&std::ffi::OsStr>) -> bool {
    stream_is_terminal && no_color.is_none_or(|v| v.is_empty())
}

/// Installs the global subscriber on stderr (once; later calls do nothing). `RUST_LOG`
/// overrides `level`. `json`: one object per line, with the current span's fields (`span`) and
/// every enclosing span (`spans`), so a frame's lines carry its `camera_id` and `frame_id`.
pub fn init(cfg: &LogConfig) {
    use std::io::IsTerminal;
    let filter = tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(&cfg.level));
    let ansi = colour(std::io::stderr().is_terminal(), std::env::var_os("NO_COLOR").as_deref());
    let b = tracing_subscriber::fmt().with_env_filter(filter).with_writer(std::io::stderr);
    let _ = if cfg.format == "json" {
        b.json().with_ansi(false).with_current_span(true).with_span_list(true).try_init()
    } else {
        b.with_ansi(ansi).try_init()
    };
}

#[cfg(test)]
mod tests {
    use super::colour;
    use std::ffi::OsStr;

    #[test]
    fn colour_only_on_a_terminal_without_no_color() {
        assert!(colour(true, None));
        assert!(colour(true, Some(OsStr::new(""))), "an empty NO_COLOR does not count");
        assert!(!colour(true, Some(OsStr::new("1"))));
        assert!(!colour(false, None));
        assert!(!colour(false, Some(OsStr::new("1"))));
    }
}
