//! The learned gate over long runs (docs/LEARNER.md): a KITTI folder looped through one
//! camera's learner, against `dynamic` and `near`, per learner phase — activation, far-path time
//! against dynamic's, yield per ms, and the share of dynamic's far true detections adaptive kept.
//!
//! `cargo run --release --example gate_long_run -- KITTI_DIR [LOOPS] [PROTOCOL] [JSON_OUT] [REAL_LOOPS]`
//! (defaults: 10 loops, protocol `reference`, every loop through the pipeline; with REAL_LOOPS
//! the later loops are replayed from the recorded outcomes, see `eval::gate::Loops`). The
//! learner's settings are the configuration's (`FARSIGHT_CONFIG`, `FARSIGHT__LEARNER__*`).

use std::path::PathBuf;

use anyhow::{Context, Result};
use farsight::config::Config;
use farsight::eval::gate;
use farsight::eval::kitti::KittiSource;
use farsight::eval::matching::{MatchConfig, Protocol};
use farsight::pipeline::Pipeline;

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let dir = PathBuf::from(
        args.get(1)
            .context("usage: gate_long_run KITTI_DIR [LOOPS] [PROTOCOL] [JSON_OUT]")?,
    );
    let loops: usize = args.get(2).map_or(Ok(10), |s| s.parse()).context("LOOPS")?;
    let protocol: Protocol = args
        .get(3)
        .map_or("reference", String::as_str)
        .parse()
        .map_err(anyhow::Error::msg)?;
    let cfg = Config::load(std::env::var_os("FARSIGHT_CONFIG").map(PathBuf::from).as_deref())?;
    let pipeline = Pipeline::new(&cfg)?;
    let source = KittiSource::open(&dir)?;
    let ids = source.frame_ids()?;
    let trace = std::env::var_os("FARSIGHT_TRACE").is_some();
    let real_loops: usize = args.get(5).map_or(Ok(loops), |s| s.parse()).context("REAL_LOOPS")?;
    let run = gate::run(
        &pipeline,
        &cfg.learner,
        &source,
        &ids,
        gate::Loops { loops, real_loops },
        &MatchConfig::new(protocol, 0.5),
        |f| {
            if trace {
                eprintln!(
                    "{} {} {:<8} on {:<5} explore {:<5} E {:.2} bar {:.2} far {:.0} ms yield {} (dynamic {}) far TD {}/{}",
                    f.loop_index,
                    f.frame_id,
                    f.phase,
                    f.sr_on,
                    f.explore,
                    f.expected_yield,
                    f.threshold,
                    f.far_ms,
                    f.far_yield,
                    f.dynamic_yield,
                    f.kept_far_td,
                    f.dynamic_far_td
                );
            }
        },
    )?;
    println!(
        "{} frames × {loops} loops ({real_loops} through the pipeline), {} ({}); replay mismatches: {}",
        ids.len(),
        dir.display(),
        protocol.as_str(),
        run.mismatches
    );
    print!("{}", gate::table(&run));
    if let Some(l) = &run.learner {
        println!(
            "learner: phase {}, threshold {:.3}, bar {:.3e}/ms, far path {:.0} ms, weights {:?}",
            l.phase.as_str(),
            l.threshold(),
            l.bar(),
            l.cost_ms,
            farsight::learner::transfer::weights_map(&l.weights)
        );
    }
    if let Some(out) = args.get(4) {
        std::fs::write(out, serde_json::to_string_pretty(&run)?)?;
    }
    Ok(())
}
