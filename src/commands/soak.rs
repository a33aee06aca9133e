//! `farsight soak-learner` (hidden, for crash tests): synthetic observations into a learner
//! database, one transaction per frame, printing `committed <camera> <frames_seen> <threshold>`
//! after each commit.

use std::path::PathBuf;

use clap::Args;

use crate::commands::args::{self, ArgsError};
use crate::config::Config;
use crate::learner::store::{Retention, Store, StoreError};
use crate::learner::{Learners, Observation};

#[derive(Debug, Clone, Args)]
pub struct SoakArgs {
    #[arg(long)]
    pub db: PathBuf,
    /// Frames to write (0 = until killed).
    #[arg(long, default_value_t = 0)]
    pub frames: u64,
    #[arg(long, default_value = "soak")]
    pub camera_id: String,
}

#[derive(Debug, thiserror::Error)]
pub enum SoakError {
    #[error(transparent)]
    Args(#[from] ArgsError),
    #[error(transparent)]
    Store(#[from] StoreError),
}

pub fn command(cfg: &Config, a: &SoakArgs) -> Result<(), SoakError> {
    use std::io::Write;
    let cfg = cfg.clone();
    args::runtime()?.block_on(async move {
        let store = Store::open(&a.db, false).await?.with_retention(Retention::of(&cfg.learner)).await?;
        let learners = Learners::new(&cfg.learner, cfg.tiling.max_tiles, store.load_all().await?);
        let mut seed: u64 = 0x9E37_79B9_7F4A_7C15 ^ u64::from(std::process::id());
        let mut rnd = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 11) as f64 / (1u64 << 53) as f64
        };
        let mut n = 0u64;
        while a.frames == 0 || n < a.frames {
            let (params, _) = learners.params(&a.camera_id);
            let score = 0.3 + 0.6 * rnd();
            let obs = Observation {
                score,
                straightness: 0.5 + 0.5 * rnd(),
                openness: 0.5 + 0.5 * rnd(),
                visibility: 0.5 + 0.5 * rnd(),
                far_share: rnd(),
                sr_on: score > params.threshold,
                sr_path_ms: 300.0 * rnd(),
            };
            learners.observe(&a.camera_id, obs);
            let (states, history) = learners.take_pending();
            store.save(&states, &history).await?;
            if let Some(s) = states.iter().find(|s| s.camera_id == a.camera_id) {
                println!("committed {} {} {}", s.camera_id, s.frames_seen, s.threshold);
                let _ = std::io::stdout().flush();
            }
            n += 1;
        }
        store.close().await;
        Ok(())
    })
}
