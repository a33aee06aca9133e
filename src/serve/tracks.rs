//! The tracks the sidecar keeps for its streams (`stages::track`): every `DetectStream` owns a
//! [`StreamTracks`] — one [`Tracker`] per camera, at most `server.max_cameras_per_stream` — that
//! ends with the stream; unary calls that name a `stream_id` share one from [`Sessions`]: at most
//! `server.max_track_sessions`, each dropped after `server.track_session_idle_s` without a frame, and
//! a full table gives up its least recently used session for a new one.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::frame::Detection;
use crate::stages::track::{FrameGeometry, TrackConfig, TrackError, TrackView, Tracker, Update};

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TracksError {
    #[error("camera_id: this stream already tracks {0} cameras (server.max_cameras_per_stream); send each camera on a stream of its own")]
    Cameras(usize),
    #[error(transparent)]
    Track(#[from] TrackError),
}

/// The tracks of one stream, per camera.
#[derive(Debug)]
pub struct StreamTracks {
    cfg: TrackConfig,
    max_cameras: usize,
    cameras: Mutex<HashMap<String, Tracker>>,
    /// A reset of the tracks was logged at WARN (once per stream; later ones at DEBUG).
    warned_reset: std::sync::atomic::AtomicBool,
}

impl StreamTracks {
    pub fn new(cfg: &TrackConfig, max_cameras: usize) -> Self {
        Self {
            cfg: cfg.clone(),
            max_cameras: max_cameras.max(1),
            cameras: Mutex::new(HashMap::new()),
            warned_reset: std::sync::atomic::AtomicBool::new(false),
        }
    }

    /// Whether a frame of `camera` may join (checked before its work starts; [`Self::update`]
    /// checks again).
    pub fn admit(&self, camera: &str) -> Result<(), TracksError> {
        let cameras = self.cameras.lock().unwrap_or_else(|p| p.into_inner());
        if !cameras.contains_key(camera) && cameras.len() >= self.max_cameras {
            return Err(TracksError::Cameras(self.max_cameras));
        }
        Ok(())
    }

    /// Tracks one frame of `camera` (see [`Tracker::update`]).
    pub fn update(
        &self,
        camera: &str,
        detections: &mut [Detection],
        time_s: Option<f64>,
        geometry: FrameGeometry,
    ) -> Result<Update, TracksError> {
        self.update_with(camera, detections, Vec::new(), time_s, geometry).map(|(u, _)| u)
    }

    /// Tracks one frame of `camera` with its low-score candidates ([`Tracker::update_with`]):
    /// the update and the candidates that kept a track. A reset of the tracks is logged at WARN
    /// once per stream (a stream skipping frames under load would otherwise say it every frame).
    pub fn update_with(
        &self,
        camera: &str,
        detections: &mut [Detection],
        candidates: Vec<Detection>,
        time_s: Option<f64>,
        geometry: FrameGeometry,
    ) -> Result<(Update, Vec<Detection>), TracksError> {
        let mut cameras = self.cameras.lock().unwrap_or_else(|p| p.into_inner());
        if !cameras.contains_key(camera) && cameras.len() >= self.max_cameras {
            return Err(TracksError::Cameras(self.max_cameras));
        }
        let tracker = cameras.entry(camera.to_string()).or_insert_with(|| Tracker::new(&self.cfg));
        let out = tracker.update_with(detections, candidates, time_s, geometry)?;
        if let Some(r) = out.0.reset {
            if self.warned_reset.swap(true, std::sync::atomic::Ordering::Relaxed) {
                tracing::debug!(camera, reason = r.as_str(), "the camera's tracks were reset before this frame");
            } else {
                tracing::warn!(
                    camera,
                    reason = r.as_str(),
                    "the camera's tracks were reset before this frame (said once per stream; later resets are logged at debug)"
                );
            }
        }
        Ok(out)
    }

    /// A frame of `camera` at `time_s` that was not processed: its time keeps the tracks from
    /// a gap reset ([`Tracker::skipped`]).
    pub fn skipped(&self, camera: &str, time_s: Option<f64>) {
        let mut cameras = self.cameras.lock().unwrap_or_else(|p| p.into_inner());
        if let Some(t) = cameras.get_mut(camera) {
            t.skipped(time_s);
        }
    }

    /// `camera`'s tracks forecast to a frame at `time_s` that is not processed
    /// ([`Tracker::forecast`]); `None` without tracks, or where the frame would reset them.
    pub fn forecast(&self, camera: &str, time_s: Option<f64>) -> Option<Vec<Detection>> {
        let cameras = self.cameras.lock().unwrap_or_else(|p| p.into_inner());
        cameras.get(camera).and_then(|t| t.forecast(time_s))
    }

    /// `camera`'s tracks predicted to its next frame (one frame interval after its latest); empty
    /// for a camera without frames yet.
    pub fn predict_next(&self, camera: &str) -> Vec<TrackView> {
        let cameras = self.cameras.lock().unwrap_or_else(|p| p.into_inner());
        cameras
            .get(camera)
            .and_then(|t| t.next_time().map(|at| t.predict(at)))
            .unwrap_or_default()
    }

    /// What `camera`'s tracks expect in its next frame, of `width`×`height` at `time_s`
    /// ([`Tracker::expect`]), and that frame's place in the stream ([`Tracker::frames`]).
    pub fn expect(&self, camera: &str, time_s: Option<f64>, width: i32, height: i32) -> (Vec<TrackView>, u64) {
        let cameras = self.cameras.lock().unwrap_or_else(|p| p.into_inner());
        cameras
            .get(camera)
            .map_or((Vec::new(), 0), |t| (t.expect(time_s, width, height), t.frames()))
    }

    /// `camera`'s open tracks at its latest frame.
    pub fn tracks(&self, camera: &str) -> Vec<TrackView> {
        let cameras = self.cameras.lock().unwrap_or_else(|p| p.into_inner());
        cameras.get(camera).map(Tracker::tracks).unwrap_or_default()
    }

    /// Cameras with tracks on this stream.
    pub fn cameras(&self) -> usize {
        self.cameras.lock().unwrap_or_else(|p| p.into_inner()).len()
    }
}

struct Session {
    tracks: Arc<StreamTracks>,
    last: Instant,
}

/// The unary calls' streams, by `stream_id`.
pub struct Sessions {
    cfg: TrackConfig,
    max_cameras: usize,
    max_sessions: usize,
    idle: Duration,
    map: Mutex<HashMap<String, Session>>,
}

impl std::fmt::Debug for Sessions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Sessions").field("open", &self.len()).finish()
    }
}

impl Sessions {
    pub fn new(cfg: &TrackConfig, max_cameras: usize, max_sessions: usize, idle: Duration) -> Self {
        Self {
            cfg: cfg.clone(),
            max_cameras,
            max_sessions: max_sessions.max(1),
            idle,
            map: Mutex::new(HashMap::new()),
        }
    }

    /// The tracks of stream `id` as of `now`: its own if it is still open, else new ones (idle
    /// sessions are dropped first; a full table drops its least recently used).
    pub fn get(&self, id: &str, now: Instant) -> Arc<StreamTracks> {
        let mut map = self.map.lock().unwrap_or_else(|p| p.into_inner());
        let idle = self.idle;
        map.retain(|_, s| now.saturating_duration_since(s.last) <= idle);
        if let Some(s) = map.get_mut(id) {
            s.last = now;
            return s.tracks.clone();
        }
        if map.len() >= self.max_sessions {
            if let Some(oldest) = map.iter().min_by_key(|(_, s)| s.last).map(|(k, _)| k.clone()) {
                tracing::info!(stream_id = %oldest, "track sessions full (server.max_track_sessions): the least recently used one ends");
                map.remove(&oldest);
            }
        }
        let tracks = Arc::new(StreamTracks::new(&self.cfg, self.max_cameras));
        map.insert(
            id.to_string(),
            Session {
                tracks: tracks.clone(),
                last: now,
            },
        );
        tracks
    }

    /// Open sessions.
    pub fn len(&self) -> usize {
        self.map.lock().unwrap_or_else(|p| p.into_inner()).len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::frame::{BBox, Branch};

    fn det() -> Detection {
        Detection {
            bbox: BBox::new(10.0, 10.0, 50.0, 40.0),
            score: 0.8,
            class_id: 2,
            class_name: "car".into(),
            distance_m: Some(20.0),
            branch: Branch::Near,
            track: None,
        }
    }

    const GEOM: FrameGeometry = FrameGeometry {
        width: 640,
        height: 480,
        focal_baseline: 300.0,
    };

    #[test]
    fn cameras_per_stream_are_bounded() {
        let s = StreamTracks::new(&TrackConfig::default(), 2);
        for cam in ["a", "b", "a"] {
            s.update(cam, &mut [det()], None, GEOM).unwrap();
        }
        let e = s.update("c", &mut [det()], None, GEOM).unwrap_err();
        assert_eq!(e, TracksError::Cameras(2));
        assert!(e.to_string().starts_with("camera_id: this stream already tracks 2 cameras"));
        assert_eq!(s.cameras(), 2);
        assert_eq!(s.tracks("a").len(), 1);
        assert_eq!(s.predict_next("a").len(), 1);
        assert!(s.predict_next("c").is_empty());
        // The next frame of "a" (two seen) expects its track; another size or an unseen camera none.
        assert_eq!(s.expect("a", None, 640, 480), (s.predict_next("a"), 2));
        assert_eq!(s.expect("a", None, 320, 240).0.len(), 0);
        assert_eq!(s.expect("c", None, 640, 480), (Vec::new(), 0));
    }

    #[test]
    fn sessions_expire_and_stay_bounded() {
        let s = Sessions::new(&TrackConfig::default(), 4, 3, Duration::from_secs(60));
        let t0 = Instant::now();
        let a = s.get("a", t0);
        let mut d = [det()];
        a.update("cam", &mut d, None, GEOM).unwrap();
        let id = d[0].track.unwrap().id;
        // The same session within the idle time: the same tracks.
        let again = s.get("a", t0 + Duration::from_secs(30));
        again.update("cam", &mut d, None, GEOM).unwrap();
        assert_eq!(d[0].track.unwrap().id, id);
        s.get("b", t0 + Duration::from_secs(31));
        s.get("c", t0 + Duration::from_secs(32));
        s.get("d", t0 + Duration::from_secs(33)); // full: "a" (used at 30 s) goes
        assert_eq!(s.len(), 3);
        let fresh = s.get("a", t0 + Duration::from_secs(34));
        assert_eq!(fresh.cameras(), 0);
        // Idle for longer than the limit: all gone but the one asked for.
        s.get("e", t0 + Duration::from_secs(200));
        assert_eq!(s.len(), 1);
    }
}
