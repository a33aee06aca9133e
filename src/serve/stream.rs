//! One `DetectStream`, independent of transport: reads a stream's frames, runs them through the
//! service's workers and answers each, in order.
//!
//! Pipelined (`server.pipeline_streams`, the default): while frame t is in detection on a
//! worker, the stream reads frame t+1 and runs its first step — decoding, validation and depth
//! (`Pipeline::depth_step`) — on a depth thread; t+1's detection starts once t's has ended
//! (and updated the stream's tracks). At most [`MAX_AHEAD`] frames of a stream are in
//! the server at once: the next request is read only when fewer are, so a stream never buffers
//! without bound. A frame that arrives while nothing of its stream is in flight runs the whole
//! frame path at once (its near pass beside its own stereo). `server.max_frame_age_ms` is
//! applied when a frame arrives and until its first step starts; a frame whose depth was
//! computed is finished. Unpipelined: one frame at a time, as before.

use std::collections::VecDeque;
use std::sync::Arc;

use tokio::sync::mpsc;
use tokio::task::JoinHandle;
use tokio_stream::{Stream, StreamExt};

use crate::serve::service::{Admission, Admitted, DepthReply, DetectInput, DetectOutput, OwnedInflight, ServeError, Service, SkipReason};

/// Frames of one stream in the server at once when pipelined: one in detection, the next in
/// its depth step (or done with it and waiting for the detection before it).
pub const MAX_AHEAD: usize = 2;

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

/// A spawned step of one frame, aborted when dropped (the stream went away: the worker then
/// drops the work if it has not started it).
struct Task<T>(JoinHandle<T>);

impl<T> Drop for Task<T> {
    fn drop(&mut self) {
        self.0.abort();
    }
}

impl<T> Task<T> {
    fn spawn(f: impl std::future::Future<Output = T> + Send + 'static) -> Self
    where
        T: Send + 'static,
    {
        Task(tokio::spawn(f))
    }

    /// Waits for the step (cancel-safe: the task goes on).
    async fn join(&mut self) -> Result<T, ServeError> {
        (&mut self.0)
            .await
            .map_err(|e| ServeError::Internal(format!("a stream step failed: {e}")))
    }
}

/// A frame of the stream that is not answered yet.
enum Slot<E> {
    /// Answered without work (skipped on arrival, refused), or the stream's end (boxed: an
    /// answer is large beside the other slots).
    Answered(Option<Box<StreamAnswer<E>>>),
    /// Its first step on a depth thread.
    Depth(Task<DepthReply>, OwnedInflight),
    /// In detection (or the whole frame path); in flight until answered.
    Detect {
        task: Task<Result<DetectOutput, ServeError>>,
        _inflight: OwnedInflight,
    },
}

fn answered<E>(a: StreamAnswer<E>) -> Slot<E> {
    Slot::Answered(Some(Box::new(a)))
}

/// What became of the oldest frame.
enum Front<E> {
    Answer(StreamAnswer<E>),
    /// Its depth step ended: now its detection (the frame before it has been answered).
    DepthDone(DepthReply),
}

async fn front<E>(slot: Option<&mut Slot<E>>) -> Front<E> {
    match slot {
        None => std::future::pending().await,
        Some(Slot::Answered(a)) => match a.take() {
            Some(a) => Front::Answer(*a),
            None => std::future::pending().await,
        },
        Some(Slot::Depth(t, _)) => Front::DepthDone(t.join().await.unwrap_or_else(DepthReply::Failed)),
        Some(Slot::Detect { task: t, .. }) => Front::Answer(t.join().await.and_then(|r| r).map_err(StreamEnd::Serve)),
    }
}

/// Runs one stream: reads `inputs` (each already converted, with its receive time), sends one
/// answer per frame into `out` in order, and returns when the input has ended and every frame
/// is answered, after the first error (sent as the last answer), or when `out` is closed.
pub async fn run<S, E>(service: Arc<Service>, mut inputs: S, out: mpsc::Sender<StreamAnswer<E>>)
where
    S: Stream<Item = Result<DetectInput, E>> + Unpin,
{
    // The stream's tracks (per camera) live as long as the stream: they end with it.
    let tracks = service.stream_tracks();
    let ahead = if service.pipelines_streams() { MAX_AHEAD } else { 1 };
    let mut pending: VecDeque<Slot<E>> = VecDeque::new();
    let mut reading = true;
    let mut warned_stale = false;
    loop {
        if reading && service.is_shutting_down() {
            reading = false;
            pending.push_back(answered(Err(StreamEnd::Serve(ServeError::Unavailable(
                "server is shutting down; the stream ends after the frames already answered".into(),
            )))));
        }
        let can_read = reading && pending.len() < ahead;
        if pending.is_empty() && !can_read {
            return;
        }
        tokio::select! {
            biased;
            done = front(pending.front_mut()) => match done {
                Front::Answer(answer) => {
                    pending.pop_front();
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
                Front::DepthDone(reply) => {
                    let Some(slot) = pending.front_mut() else { continue };
                    let next = match reply {
                        DepthReply::Ready { input, ticket, frame, depth } => {
                            let Slot::Depth(_, guard) = std::mem::replace(slot, Slot::Answered(None)) else { continue };
                            let svc = service.clone();
                            Slot::Detect {
                                task: Task::spawn(async move { svc.run_ticket(input, ticket, None, Some((frame, depth))).await }),
                                _inflight: guard,
                            }
                        }
                        DepthReply::Skipped(out) => answered(Ok(out)),
                        DepthReply::Failed(e) => answered(Err(StreamEnd::Serve(e))),
                    };
                    *slot = next;
                }
            },
            next = inputs.next(), if can_read => match next {
                None => reading = false,
                Some(Err(e)) => {
                    reading = false;
                    pending.push_back(answered(Err(StreamEnd::Read(e))));
                }
                Some(Ok(mut input)) => {
                    input.tracks = tracks.clone();
                    input.stream_id.clear(); // the stream's own tracks, whatever it names
                    let slot = match service.admit(&mut input, Admission::Wait, None) {
                        Err(e) => {
                            reading = false; // the stream ends with this error, after the answers before it
                            answered(Err(StreamEnd::Serve(e)))
                        }
                        Ok(Admitted::Answered(out)) => answered(Ok(*out)),
                        Ok(Admitted::Go(ticket)) => {
                            let guard = service.inflight_owned();
                            let busy = pending.iter().any(|s| !matches!(s, Slot::Answered(_)));
                            let svc = service.clone();
                            if busy && ahead > 1 {
                                Slot::Depth(Task::spawn(async move { svc.depth_ahead(input, ticket).await }), guard)
                            } else {
                                Slot::Detect {
                                    task: Task::spawn(async move { svc.run_ticket(input, ticket, None, None).await }),
                                    _inflight: guard,
                                }
                            }
                        }
                    };
                    pending.push_back(slot);
                }
            },
        }
    }
}
