//! `farsight soak-learner` (hidden, for crash tests): a synthetic camera's frames
//! (`learner::soak`: the far pass finds something by a known rule) through the learner into its
//! database, one transaction per frame, printing `committed <camera> <frames_seen> <threshold>`
//! after each commit, and the learner's figures at the end.

use std::path::PathBuf;

use clap::Args;

use crate::commands::args::{self, ArgsError};
use crate::config::Config;
use crate::learner::soak::SyntheticCamera;
use crate::learner::store::{Retention, Store, StoreError};
use crate::learner::Learners;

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
        // Synthetic frames whose far pass finds something by a known rule (learner::soak).
        let mut camera = SyntheticCamera::new(0x9E37_79B9_7F4A_7C15 ^ u64::from(std::process::id()));
        let mut n = 0u64;
        while a.frames == 0 || n < a.frames {
            let (params, recent) = learners.params(&a.camera_id, cfg.learner.policy);
            let frame = camera.frame(&params, &recent);
            learners.observe(&a.camera_id, cfg.learner.policy, frame.outcome());
            let (states, history) = learners.take_pending();
            store.save(&states, &history).await?;
            if let Some(s) = states.iter().find(|s| s.camera_id == a.camera_id) {
                println!("committed {} {} {}", s.camera_id, s.frames_seen, s.threshold());
                let _ = std::io::stdout().flush();
            }
            n += 1;
        }
        if let Some(s) = learners.get(&a.camera_id, cfg.learner.policy) {
            let st = s.stats();
            eprintln!(
                "{}: {} frames, phase {}, activation {:.2}, {:.2e} yield/ms, capture {}",
                s.camera_id,
                s.frames_seen,
                s.phase.as_str(),
                st.activation_ratio,
                st.yield_per_ms,
                st.capture.map_or("unknown".into(), |c| format!("{c:.2}"))
            );
        }
        store.close().await;
        Ok(())
    })
}
