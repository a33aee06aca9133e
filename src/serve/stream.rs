//! One `DetectStream`, independent of transport: reads a stream's frames, runs them through the
//! service's workers one at a time, and answers each, in order.
//!
//! Frames without a capture time (an offline replay) all run: the next request is read only
//! once every earlier one is answered, so the stream itself is the backpressure. Real-time
//! frames (with a capture time, `crate::schedule`) are read as they come: one is in detection
//! and at most `schedule.max_waiting` wait behind it; a newer frame supersedes the oldest waiting
//! one, which is answered as skipped (`superseded`) — the newest wins, and a stream's latency
//! cannot grow. A worker may still skip a real-time frame it cannot finish in time (`no_time`),
//! and `server.max_frame_age_ms` skips old ones. A skipped frame of a stream with tracks is
//! answered, when it reaches the front, with its tracks' forecast to its time
//! (`schedule.forecast`; never across a reset), and its time keeps the tracks alive.

use std::collections::VecDeque;
use std::sync::Arc;

use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tokio_stream::{Stream, StreamExt};

use crate::pipeline::Mode;
use crate::schedule::{Skip, SkipReason, Waiting};
use crate::serve::service::{Admission, Admitted, DetectInput, DetectOutput, OwnedInflight, ServeError, Service, Ticket};
use crate::serve::tracks::StreamTracks;

/// Frames of one stream the server holds at once (answered and waiting for the one before them
/// to be sent, in detection, waiting); beyond it the stream is not read until one is answered.
pub const MAX_PENDING: usize = 64;

/// How a stream ends before its input does.
#[derive(Debug)]
pub enum StreamEnd<E> {
    /// A frame was refused or failed, or the server is shutting down: the stream's closing status.
    Serve(ServeError),
    /// Reading or converting the next request failed (the transport's own error).
    Read(E),
}

/// One answer of a stream, in order; an error is the last.
pub type StreamAnswer<E> = Result<DetectOutput, StreamEnd<E>>;

/// A spawned frame, aborted when dropped (the stream went away: the worker then drops the work if
/// it has not started it).
struct Task<T>(JoinHandle<T>);

impl<T> Drop for Task<T> {
    fn drop(&mut self) {
        self.0.abort();
    }
}

impl<T: Send + 'static> Task<T> {
    fn spawn(f: impl std::future::Future<Output = T> + Send + 'static) -> Self {
        Task(tokio::spawn(f))
    }

    /// Waits for the frame (cancel-safe: the task goes on).
    async fn join(&mut self) -> Result<T, ServeError> {
        (&mut self.0)
            .await
            .map_err(|e| ServeError::Internal(format!("a stream frame failed: {e}")))
    }
}

/// What a stream frame's skip answer needs: its camera and time (the tracks' forecast).
#[derive(Debug, Clone)]
struct Meta {
    camera: String,
    time_s: Option<f64>,
}

/// A frame of the stream that is not answered yet.
enum Slot<E> {
    /// Answered (skipped on arrival, refused, done), or the stream's end; boxed: an answer is
    /// large beside the other slots.
    Answered(Option<Box<StreamAnswer<E>>>),
    /// Admitted, not started: a real-time frame (supersedable) or an offline one.
    Waiting {
        input: Box<DetectInput>,
        ticket: Ticket,
        inflight: OwnedInflight,
    },
    /// In a worker; in flight until answered.
    Running {
        task: Task<Result<DetectOutput, ServeError>>,
        _inflight: OwnedInflight,
    },
}

fn answered<E>(a: StreamAnswer<E>) -> Slot<E> {
    Slot::Answered(Some(Box::new(a)))
}

async fn front<E>(slot: Option<&mut (u64, Meta, Slot<E>)>) -> StreamAnswer<E> {
    match slot {
        Some((_, _, Slot::Answered(a))) => match a.take() {
            Some(a) => *a,
            None => std::future::pending().await,
        },
        Some((_, _, Slot::Running { task, .. })) => task.join().await.and_then(|r| r).map_err(StreamEnd::Serve),
        // Not started yet (started as soon as nothing of the stream runs), or nothing left.
        Some((_, _, Slot::Waiting { .. })) | None => std::future::pending().await,
    }
}

/// The answer's tracks side: a skipped frame's time keeps the tracks alive, and with
/// `schedule.forecast` its answer is the tracks' forecast to that time.
fn with_forecast(mut out: DetectOutput, meta: &Meta, tracks: Option<&StreamTracks>, forecast: bool, service: &Service) -> DetectOutput {
    let Some(tracks) = tracks.filter(|_| out.skipped.is_some()) else {
        return out;
    };
    if forecast {
        if let Some(f) = tracks.forecast(&meta.camera, meta.time_s) {
            out.result.detections = f;
            out.forecast = true;
            service.metrics().observe_forecast(&meta.camera);
        }
    }
    tracks.skipped(&meta.camera, meta.time_s);
    out
}

/// Runs one stream: reads `inputs` (each already converted, with its receive time), sends one
/// answer per frame into `out` in order, and returns when the input has ended and every frame
/// is answered, after the first error (sent as the last answer), or when `out` is closed.
pub async fn run<S, E>(service: Arc<Service>, mut inputs: S, out: mpsc::Sender<StreamAnswer<E>>)
where
    S: Stream<Item = Result<DetectInput, E>> + Unpin,
    E: Send + 'static,
{
    // The stream's tracks (per camera) live as long as the stream: they end with it.
    let tracks = service.stream_tracks();
    let schedule = service.scheduler().config().clone();
    let mut pending: VecDeque<(u64, Meta, Slot<E>)> = VecDeque::new();
    let mut waiting: Waiting<u64> = Waiting::new(schedule.max_waiting);
    let mut seq = 0u64;
    let mut reading = true;
    let mut realtime = false;
    // The newest real-time frame's mark, set when a newer one comes (`schedule::Newer`).
    let mut newest: Option<Arc<crate::schedule::Newer>> = None;
    let mut warned_stale = false;
    loop {
        if reading && service.is_shutting_down() {
            reading = false;
            let meta = Meta {
                camera: String::new(),
                time_s: None,
            };
            pending.push_back((
                seq,
                meta,
                answered(Err(StreamEnd::Serve(ServeError::Unavailable(
                    "server is shutting down; the stream ends after the frames already answered".into(),
                )))),
            ));
        }
        start_next(&service, &mut pending, &mut waiting);
        // Offline frames: the next is read once every earlier one is answered; real-time frames
        // are read as they come (the newest wins), within MAX_PENDING.
        let can_read = reading && pending.len() < MAX_PENDING && (realtime || pending.is_empty());
        if pending.is_empty() && !can_read {
            return;
        }
        tokio::select! {
            biased;
            answer = front(pending.front_mut()) => {
                let Some((_, meta, _)) = pending.pop_front() else { continue };
                let answer = answer.map(|o| with_forecast(o, &meta, tracks.as_deref(), schedule.forecast, &service));
                if let Ok(DetectOutput { skipped: Some(s), camera_id, .. }) = &answer {
                    if s.reason == SkipReason::ArrivedStale && !warned_stale {
                        warned_stale = true; // once per stream: a clock, the network or a sender's queue, not load
                        tracing::warn!(
                            camera = %camera_id,
                            age_on_arrival_ms = s.age_on_arrival.as_millis() as u64,
                            "stream frames arrive older than server.max_frame_age_ms by their capture time; \
                             check the sender's clock against the server's, the network, and frames queued at the sender"
                        );
                    }
                }
                let failed = answer.is_err();
                if out.send(answer).await.is_err() || failed {
                    return; // the client is gone, or the stream ends with this error
                }
            }
            next = inputs.next(), if can_read => match next {
                None => reading = false,
                Some(Err(e)) => {
                    reading = false;
                    let meta = Meta { camera: String::new(), time_s: None };
                    pending.push_back((seq, meta, answered(Err(StreamEnd::Read(e)))));
                }
                Some(Ok(mut input)) => {
                    seq += 1;
                    input.tracks = tracks.clone();
                    input.stream_id.clear(); // the stream's own tracks, whatever it names
                    let meta = Meta { camera: input.camera_id.clone(), time_s: input.track_time_s() };
                    let slot = match service.admit(&mut input, Admission::Wait, None) {
                        Err(e) => {
                            reading = false; // the stream ends with this error, after the answers before it
                            answered(Err(StreamEnd::Serve(e)))
                        }
                        Ok(Admitted::Answered(out)) => answered(Ok(*out)),
                        Ok(Admitted::Go(ticket)) => {
                            realtime = ticket.is_realtime();
                            if let Some(rt) = &ticket.realtime {
                                if let Some(older) = newest.replace(rt.newer.clone()) {
                                    older.mark();
                                }
                                if let Some(old) = waiting.push(seq) {
                                    supersede(&service, &mut pending, old);
                                }
                            }
                            Slot::Waiting { input: Box::new(input), ticket, inflight: service.inflight_owned() }
                        }
                    };
                    pending.push_back((seq, meta, slot));
                }
            },
        }
    }
}

/// Starts the oldest waiting frame when nothing of the stream is in a worker.
fn start_next<E>(service: &Arc<Service>, pending: &mut VecDeque<(u64, Meta, Slot<E>)>, waiting: &mut Waiting<u64>) {
    if pending.iter().any(|(_, _, s)| matches!(s, Slot::Running { .. })) {
        return;
    }
    let Some((seq, _, slot)) = pending.iter_mut().find(|(_, _, s)| matches!(s, Slot::Waiting { .. })) else {
        return;
    };
    waiting.remove(seq);
    let Slot::Waiting { input, ticket, inflight } = std::mem::replace(slot, Slot::Answered(None)) else {
        return;
    };
    let svc = service.clone();
    *slot = Slot::Running {
        task: Task::spawn(async move { svc.run_ticket(*input, ticket, None).await }),
        _inflight: inflight,
    };
}

/// Answers the waiting frame `seq` as skipped (`superseded`): a newer frame of its stream came.
fn supersede<E>(service: &Service, pending: &mut VecDeque<(u64, Meta, Slot<E>)>, seq: u64) {
    let Some((_, _, slot)) = pending.iter_mut().find(|(s, _, _)| *s == seq) else {
        return;
    };
    let Slot::Waiting { input, ticket, .. } = &*slot else {
        return;
    };
    let skip = Skip {
        reason: SkipReason::Superseded,
        age_on_arrival: ticket.arrival_age(),
    };
    let mode: Mode = ticket.mode;
    let out = service.skipped(&input.camera_id, &input.frame_id, mode, skip);
    // The in-flight guard goes with the waiting slot: the frame is answered now.
    *slot = answered(Ok(out));
}
