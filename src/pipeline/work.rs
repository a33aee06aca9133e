//! The far detector's calls of one frame, shared by the frame's two threads.
//!
//! The executor runs the whole-frame pass on its own thread and depth, the crops and their
//! canvases on the caller's. Both threads then take the far detector's calls (one canvas or
//! slice each) from one [`FarJobs`] queue, each on its own session of the far detector
//! ([`crate::stages::detect::Detector::detect_on`]): the caller's thread from the moment its
//! canvases are ready, the frame pass's thread once its own pass is done. Two one-thread calls
//! at once use both cores without the synchronisation of one two-thread call.
//!
//! The queue is closed by the caller's thread on every path (a [`Closer`] guard), so the other
//! thread never waits for jobs that will not come; [`FarJobs::cancel`] drops the calls not yet
//! started (the adaptive gate turned the far pass off), and past a real-time frame's deadline
//! ([`FarJobs::set_deadline`]) no call starts. Each call's canvas pixels and time are kept for
//! the scheduler's cost model ([`super::FarCall`]).

use std::collections::VecDeque;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::{Condvar, Mutex, MutexGuard};
use std::time::Instant;

use opencv::core::{Mat, MatTraitConst};

use super::FarCall;
use crate::frame::Scored;
use crate::stages::detect::{DetectError, Detector};

/// Why a far-detector call gave no boxes.
#[derive(Debug, thiserror::Error)]
pub enum JobError {
    #[error(transparent)]
    Detect(#[from] DetectError),
    #[error("pipeline: a far-detector call stopped unexpectedly")]
    Panicked,
}

/// A call's result (`None`: not run, the queue was cancelled).
pub type JobResult = Option<Result<Vec<Scored>, JobError>>;

/// One frame's far-detector calls.
#[derive(Default)]
pub struct FarJobs {
    state: Mutex<State>,
    changed: Condvar,
}

#[derive(Default)]
struct State {
    pending: VecDeque<(usize, Mat)>,
    results: Vec<JobResult>,
    calls: Vec<FarCall>,
    running: usize,
    closed: bool,
    cancelled: bool,
    /// No call starts after this.
    deadline: Option<Instant>,
    /// Calls not started because the deadline had passed.
    late: usize,
}

impl FarJobs {
    fn lock(&self) -> MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Queues one call per image (in order: the first is taken first) and closes the queue.
    pub fn push_all(&self, images: Vec<Mat>) {
        let mut s = self.lock();
        let base = s.results.len();
        s.results.extend((0..images.len()).map(|_| None));
        if !s.cancelled {
            s.pending.extend(images.into_iter().enumerate().map(|(i, m)| (base + i, m)));
        }
        s.closed = true;
        drop(s);
        self.changed.notify_all();
    }

    /// No more calls will come.
    pub fn close(&self) {
        self.lock().closed = true;
        self.changed.notify_all();
    }

    /// Drops the calls not yet started; those running finish.
    pub fn cancel(&self) {
        let mut s = self.lock();
        s.cancelled = true;
        s.pending.clear();
        drop(s);
        self.changed.notify_all();
    }

    pub fn cancelled(&self) -> bool {
        self.lock().cancelled
    }

    /// No call starts after `deadline` (a real-time frame's far budget).
    pub fn set_deadline(&self, deadline: Option<Instant>) {
        self.lock().deadline = deadline;
    }

    /// A guard that closes the queue when dropped.
    pub fn closer(&self) -> Closer<'_> {
        Closer(self)
    }

    /// Takes calls and runs them on `det`'s session `worker` until the queue is closed and empty;
    /// `before_each` runs before every call is taken (the gate's chance to decide).
    pub fn work(&self, det: &Detector, worker: Option<usize>, mut before_each: impl FnMut()) {
        loop {
            before_each();
            let mut s = self.lock();
            let job = loop {
                if s.deadline.is_some_and(|d| Instant::now() >= d) && !s.pending.is_empty() {
                    s.late += s.pending.len();
                    s.pending.clear();
                }
                if let Some(j) = s.pending.pop_front() {
                    s.running += 1;
                    break Some(j);
                }
                if s.closed {
                    break None;
                }
                s = self.changed.wait(s).unwrap_or_else(|p| p.into_inner());
            };
            drop(s);
            let Some((i, img)) = job else { return };
            let t = Instant::now();
            let r = catch_unwind(AssertUnwindSafe(|| det.detect_on(worker, &img)))
                .map_err(|_| JobError::Panicked)
                .and_then(|r| r.map_err(JobError::from));
            let call = FarCall {
                width: img.cols(),
                height: img.rows(),
                px: i64::from(img.cols()) * i64::from(img.rows()),
                ms: t.elapsed().as_secs_f64() * 1000.0,
            };
            let mut s = self.lock();
            s.running -= 1;
            s.results[i] = Some(r);
            s.calls.push(call);
            drop(s);
            self.changed.notify_all();
        }
    }

    /// Waits until no call is pending or running, then returns every call's result (`None`: not
    /// run: cancelled, or past the deadline), the calls that ran, and how many the deadline left out.
    pub fn finish(&self) -> Finished {
        let mut s = self.lock();
        while s.running > 0 || !s.pending.is_empty() {
            s = self.changed.wait(s).unwrap_or_else(|p| p.into_inner());
        }
        Finished {
            results: std::mem::take(&mut s.results),
            calls: std::mem::take(&mut s.calls),
            late: s.late,
        }
    }
}

/// What a frame's far calls gave ([`FarJobs::finish`]).
pub struct Finished {
    pub results: Vec<JobResult>,
    pub calls: Vec<FarCall>,
    /// Calls not started because the deadline had passed.
    pub late: usize,
}

/// Closes its queue when dropped.
pub struct Closer<'a>(&'a FarJobs);

impl Drop for Closer<'_> {
    fn drop(&mut self) {
        self.0.close();
    }
}

/// A value one thread publishes and another may wait for.
pub struct Published<T> {
    value: Mutex<Option<T>>,
    set: Condvar,
}

impl<T: Clone> Published<T> {
    pub fn new() -> Self {
        Self {
            value: Mutex::new(None),
            set: Condvar::new(),
        }
    }

    pub fn publish(&self, v: T) {
        *self.value.lock().unwrap_or_else(|p| p.into_inner()) = Some(v);
        self.set.notify_all();
    }

    /// The value, if published.
    pub fn get(&self) -> Option<T> {
        self.value.lock().unwrap_or_else(|p| p.into_inner()).clone()
    }

    /// Waits for the value.
    pub fn wait(&self) -> T {
        let mut g = self.value.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            if let Some(v) = g.as_ref() {
                return v.clone();
            }
            g = self.set.wait(g).unwrap_or_else(|p| p.into_inner());
        }
    }
}

impl<T: Clone> Default for Published<T> {
    fn default() -> Self {
        Self::new()
    }
}
