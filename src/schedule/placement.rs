//! Where the frame path's work runs: two lanes per pipeline worker, one core each.
//!
//! ```text
//! lane A  │ whole-frame pass (near detector, 1 ONNX Runtime thread) │ far calls once free ─┐
//! lane B  │ stereo (SGBM, OpenCV on this thread) │ crops │ far calls (1 thread each) ──────┴ fusion
//! ```
//!
//! Measured on the 2-core AMD EPYC (docs/PERFORMANCE.md, "Keeping up with the camera"): with
//! OpenCV's own pool (one thread per core) SGBM took both cores while the near detector ran, and
//! each stage cost up to twice its time alone; with one thread per stage and ONNX Runtime's arena
//! on, both stages run beside each other within 1.0–1.2x their lone times. A worker therefore
//! wants two cores, and more workers pay only where there are more.

use serde::Serialize;

use crate::inference::RuntimeConfig;

/// The thread plan of the sidecar's workers on this machine.
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Placement {
    /// Cores the process may use.
    pub cores: usize,
    /// Pipeline workers (`server.workers`), each two lanes.
    pub workers: usize,
    /// ONNX Runtime threads of the near detector's session (lane A).
    pub near_threads: usize,
    /// ONNX Runtime threads of each far-detector call (two calls at once: lanes A and B).
    pub far_call_threads: usize,
    /// OpenCV's threads (`runtime.opencv_threads`; 0 = one per core).
    pub opencv_threads: usize,
}

/// Lanes one worker runs at once.
pub const LANES: usize = 2;

impl Placement {
    /// The plan of `workers` workers under `runtime` on `cores` cores.
    pub fn of(runtime: &RuntimeConfig, workers: usize, cores: usize) -> Self {
        Placement {
            cores: cores.max(1),
            workers: workers.max(1),
            near_threads: runtime.intra_threads.max(1),
            far_call_threads: runtime.intra_threads.max(1),
            opencv_threads: runtime.opencv_threads,
        }
    }

    /// The cores this process may use (its affinity mask), at least 1.
    pub fn available_cores() -> usize {
        std::thread::available_parallelism().map_or(1, |n| n.get())
    }

    /// Threads that compute at once when every worker's lanes are busy.
    pub fn busy_threads(&self) -> usize {
        let opencv = if self.opencv_threads == 0 {
            self.cores
        } else {
            self.opencv_threads
        };
        // Lane A runs a detector session; lane B runs OpenCV's stereo, then a far call.
        self.workers * (self.near_threads.max(self.far_call_threads) + opencv.max(self.far_call_threads))
    }

    /// Why this plan asks for more threads than there are cores, if it does.
    pub fn oversubscribed(&self) -> Option<String> {
        let busy = self.busy_threads();
        (busy > self.cores).then(|| {
            format!(
                "{} worker(s) x {LANES} lanes want {busy} threads at once on {} core(s): stages will slow each other \
                 (server.workers, runtime.intra_threads, runtime.opencv_threads; docs/PERFORMANCE.md)",
                self.workers, self.cores
            )
        })
    }
}

impl std::fmt::Display for Placement {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} worker(s) x {LANES} lanes on {} core(s): near detector {} thread(s), far calls {} thread(s) each, OpenCV {}",
            self.workers,
            self.cores,
            self.near_threads,
            self.far_call_threads,
            if self.opencv_threads == 0 {
                "one per core".to_string()
            } else {
                format!("{} thread(s)", self.opencv_threads)
            }
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_plan_fills_two_cores_per_worker() {
        let rt = RuntimeConfig::default();
        let p = Placement::of(&rt, 1, 2);
        assert_eq!(p.busy_threads(), 2);
        assert_eq!(p.oversubscribed(), None);
        assert!(Placement::of(&rt, 2, 2).oversubscribed().is_some());
        assert_eq!(Placement::of(&rt, 2, 4).oversubscribed(), None);
        // OpenCV's own pool beside the near detector asks for more than two cores.
        let pool = RuntimeConfig { opencv_threads: 0, ..rt };
        assert!(Placement::of(&pool, 1, 2).oversubscribed().is_some());
        assert!(p.to_string().starts_with("1 worker(s) x 2 lanes on 2 core(s)"), "{p}");
    }
}
