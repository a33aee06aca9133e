//! The commands of the `farsight` binary, one module each: their options (clap `Args`, beside the
//! body that reads them) and their bodies, each with its own error type. `src/main.rs` keeps the
//! top-level parser, loads the configuration and dispatches; nothing below this module imports it.
//!
//! - [`detect`] — `farsight detect`: one frame in process.
//! - [`run`] — `farsight eval`, `replay` and `report merge`: modes over a KITTI folder or a recording, evaluated.
//! - [`bench`] — `farsight bench`: per-stage timings and the tracked ratios.
//! - [`calibrate`] — `farsight calibrate`: the far branch's score tables.
//! - [`serve`] — `farsight serve`: the sidecar.
//! - [`client`] — `farsight client`: one `Detect` call.
//! - [`load`] — `farsight load`: bounded load on a sidecar (or one it spawns).
//! - [`learner`] — `farsight learner export | import | merge`.
//! - [`doctor`] — `farsight doctor`: what the installation is and whether `serve` would start.
//! - [`soak`] — the hidden `farsight soak-learner` of the crash tests.
//! - [`args`] — argument groups several commands share and what reads them.

pub mod args;
pub mod bench;
pub mod calibrate;
pub mod client;
pub mod detect;
pub mod doctor;
pub mod learner;
pub mod load;
pub mod run;
pub mod serve;
pub mod soak;
