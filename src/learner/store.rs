//! Every SQL statement of the learner: SQLite through sqlx, WAL mode, `synchronous = FULL`, one
//! transaction per write. Migrations in `migrations/` are embedded and run on open. The update
//! history is bounded per camera by [`Retention`].

use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Duration;

use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous};
use sqlx::Row;

use super::{CameraLearner, Phase, UpdateRecord};

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("learner database {path}: {detail}")]
    Open { path: String, detail: String },
    #[error("learner database {path}: {detail} (start with --reset-learner to move it aside and begin anew)")]
    Corrupt { path: String, detail: String },
    #[error("learner database {path}: {detail}")]
    Query { path: String, detail: String },
    #[error("learner database {path}: locked by another process (is another farsight using this file?): {detail}")]
    Locked { path: String, detail: String },
    #[error("learner database {path}: cannot be written: {detail}")]
    Unwritable { path: String, detail: String },
    #[error("learner database {path}: in use by another process ({lock} is locked: a running farsight serve? Stop it, or import through its ImportLearner RPC)")]
    InUse { path: String, lock: String },
}

/// Holds `<database>.lock` exclusively (an advisory lock, released when dropped or when the
/// process ends, however it ends): `farsight serve` for as long as it runs, `farsight learner
/// import` while it writes. SQLite's own locks last one transaction only, so they cannot tell
/// a writer that a sidecar is about to overwrite what it imports.
#[derive(Debug)]
pub struct DbLock {
    _file: std::fs::File,
}

impl DbLock {
    /// The lock file beside `db`.
    pub fn path_of(db: &Path) -> PathBuf {
        let mut p = db.as_os_str().to_owned();
        p.push(".lock");
        PathBuf::from(p)
    }

    /// Takes the lock, or fails at once with [`StoreError::InUse`].
    pub fn acquire(db: &Path) -> Result<DbLock, StoreError> {
        let lock = Self::path_of(db);
        let name = db.display().to_string();
        let file = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&lock)
            .map_err(|e| StoreError::Open {
                path: name.clone(),
                detail: format!("cannot create {}: {e}", lock.display()),
            })?;
        match fs4::FileExt::try_lock(&file) {
            Ok(()) => Ok(DbLock { _file: file }),
            Err(fs4::TryLockError::WouldBlock) => Err(StoreError::InUse {
                path: name,
                lock: lock.display().to_string(),
            }),
            Err(fs4::TryLockError::Error(e)) => Err(StoreError::Open {
                path: name,
                detail: format!("cannot lock {}: {e}", lock.display()),
            }),
        }
    }
}

/// How much update history is kept per camera. Old rows go in the same transaction that adds
/// new ones (and, for every camera, when the database is opened).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Retention {
    /// Newest rows kept per camera; 0 = no row limit.
    pub max_rows: u64,
    /// Rows older than this many days go; 0 = no age limit.
    pub max_age_days: f64,
}

impl Retention {
    /// `learner.history_max_rows` and `learner.history_max_age_days`.
    pub fn of(cfg: &super::LearnerConfig) -> Retention {
        Retention {
            max_rows: cfg.history_max_rows,
            max_age_days: cfg.history_max_age_days,
        }
    }

    /// SQLite's date modifier for the age cut-off, e.g. `-90.000000 days`.
    fn age_modifier(&self) -> Option<String> {
        (self.max_age_days > 0.0 && self.max_age_days.is_finite()).then(|| format!("-{:.6} days", self.max_age_days))
    }
}

/// The learner database.
#[derive(Debug, Clone)]
pub struct Store {
    pool: SqlitePool,
    path: PathBuf,
    retention: Retention,
}

/// The default database path: `${XDG_STATE_HOME:-~/.local/state}/farsight/learner.db`.
pub fn default_path() -> PathBuf {
    let base = std::env::var_os("XDG_STATE_HOME")
        .filter(|p| !p.is_empty())
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".local/state")))
        .unwrap_or_else(|| PathBuf::from("."));
    base.join("farsight").join("learner.db")
}

/// What `farsight doctor` finds of a learner database, without changing it: whether it opens
/// (read-only) as a sound SQLite database, whether this process could write it (the file and its
/// folder, where SQLite keeps its WAL), whether another process holds it, or, when it does not
/// exist yet, whether `serve` could create it.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct DbCheck {
    pub path: PathBuf,
    pub exists: bool,
    /// `serve` could open it.
    pub ok: bool,
    pub detail: String,
}

impl DbCheck {
    pub fn failed(path: &Path, detail: String) -> DbCheck {
        DbCheck {
            path: path.to_path_buf(),
            exists: path.exists(),
            ok: false,
            detail,
        }
    }
}

/// `access(2)` with `W_OK`: permissions and a read-only file system alike.
fn writable(p: &Path) -> Result<(), String> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(p.as_os_str().as_bytes()).map_err(|e| e.to_string())?;
    // SAFETY: `c` is a valid NUL-terminated path for the duration of the call.
    if unsafe { libc::access(c.as_ptr(), libc::W_OK) } == 0 {
        Ok(())
    } else {
        Err(format!("{}: {}", p.display(), std::io::Error::last_os_error()))
    }
}

/// See [`DbCheck`].
pub async fn check(path: &Path) -> DbCheck {
    let mut c = DbCheck::failed(path, String::new());
    let dir = match path.parent().filter(|d| !d.as_os_str().is_empty()) {
        Some(d) => d.to_path_buf(),
        None => PathBuf::from("."),
    };
    if !c.exists {
        // The nearest folder that exists must be a folder this process may write into.
        let mut probe = dir.clone();
        while !probe.exists() {
            match probe.parent().filter(|d| !d.as_os_str().is_empty()) {
                Some(p) => probe = p.to_path_buf(),
                None => probe = PathBuf::from("."),
            }
        }
        c.detail = if !probe.is_dir() {
            format!("cannot be created: {} is not a folder", probe.display())
        } else if let Err(e) = writable(&probe) {
            format!("cannot be created: {e}")
        } else {
            c.ok = true;
            "does not exist yet; serve creates it".into()
        };
        return c;
    }
    if !path.is_file() {
        c.detail = "is not a file".into();
        return c;
    }
    let opts = match SqliteConnectOptions::from_str(&format!("sqlite://{}", path.display())) {
        // Immutable: no lock, no -shm or -wal file is made; it only has to open and read.
        Ok(o) => o.read_only(true).immutable(true).create_if_missing(false),
        Err(e) => {
            c.detail = format!("does not open: {e}");
            return c;
        }
    };
    let opened = async {
        let mut conn = sqlx::ConnectOptions::connect(&opts).await?;
        let check: String = sqlx::query_scalar("PRAGMA quick_check").fetch_one(&mut conn).await?;
        sqlx::Connection::close(conn).await?;
        Ok::<_, sqlx::Error>(check)
    }
    .await;
    match opened {
        Err(e) => c.detail = format!("does not open: {e} (start serve with --reset-learner to move it aside)"),
        Ok(check) if check != "ok" => c.detail = format!("does not open: integrity check: {check}"),
        Ok(_) => {
            if let Err(e) = writable(path).and_then(|()| writable(&dir)) {
                c.detail = format!("opens, but cannot be written: {e}");
            } else if let Err(e) = held(path) {
                c.detail = e;
            } else {
                c.ok = true;
                c.detail = "opens, writable".into();
            }
        }
    }
    c
}

/// Whether another process holds `<db>.lock` (a running `serve`); the lock file is only opened
/// when it exists already, and released at once.
fn held(db: &Path) -> Result<(), String> {
    let lock = DbLock::path_of(db);
    let Ok(file) = std::fs::OpenOptions::new().write(true).open(&lock) else {
        return Ok(());
    };
    match fs4::FileExt::try_lock(&file) {
        Ok(()) => {
            let _ = fs4::FileExt::unlock(&file);
            Ok(())
        }
        Err(fs4::TryLockError::WouldBlock) => Err(format!(
            "in use by another process ({} is locked: a running farsight serve?)",
            lock.display()
        )),
        Err(fs4::TryLockError::Error(e)) => Err(format!("cannot lock {}: {e}", lock.display())),
    }
}

impl Store {
    /// Opens (or creates) the database and runs the migrations. A file that is not a sound
    /// SQLite database is an error naming it, unless `reset`, which moves it aside first.
    pub async fn open(path: &Path, reset: bool) -> Result<Store, StoreError> {
        let name = path.display().to_string();
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| StoreError::Open {
                path: name.clone(),
                detail: format!("cannot create {}: {e}", dir.display()),
            })?;
        }
        match Self::open_checked(path).await {
            Ok(s) => Ok(s),
            Err(StoreError::Corrupt { detail, .. }) if reset => {
                let aside = path.with_extension(format!("corrupt-{}", std::process::id()));
                tracing::warn!(db = %name, moved_to = %aside.display(), %detail, "learner database unusable; starting anew");
                for suffix in ["", "-wal", "-shm"] {
                    let p = PathBuf::from(format!("{}{suffix}", path.display()));
                    if p.exists() {
                        let to = PathBuf::from(format!("{}{suffix}", aside.display()));
                        std::fs::rename(&p, &to).map_err(|e| StoreError::Open {
                            path: name.clone(),
                            detail: format!("cannot move aside: {e}"),
                        })?;
                    }
                }
                Self::open_checked(path).await
            }
            Err(e) => Err(e),
        }
    }

    async fn open_checked(path: &Path) -> Result<Store, StoreError> {
        let name = path.display().to_string();
        let opts = SqliteConnectOptions::from_str(&format!("sqlite://{}", path.display()))
            .map_err(|e| StoreError::Open {
                path: name.clone(),
                detail: e.to_string(),
            })?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Full)
            .busy_timeout(Duration::from_secs(2));
        let corrupt = |e: sqlx::Error| {
            let s = e.to_string();
            let path = name.clone();
            if s.contains("not a database") || s.contains("malformed") || s.contains("corrupt") {
                StoreError::Corrupt { path, detail: s }
            } else if s.contains("database is locked") || s.contains("database table is locked") {
                StoreError::Locked { path, detail: s }
            } else if s.contains("readonly") || s.contains("read-only") {
                StoreError::Unwritable { path, detail: s }
            } else {
                StoreError::Open { path, detail: s }
            }
        };
        let pool = SqlitePoolOptions::new()
            .max_connections(1)
            .acquire_timeout(Duration::from_secs(5))
            .connect_with(opts)
            .await
            .map_err(corrupt)?;
        let check: String = sqlx::query_scalar("PRAGMA quick_check").fetch_one(&pool).await.map_err(corrupt)?;
        if check != "ok" {
            return Err(StoreError::Corrupt {
                path: name,
                detail: format!("integrity check: {check}"),
            });
        }
        sqlx::migrate!("./migrations").run(&pool).await.map_err(|e| corrupt(e.into()))?;
        // One write, rolled back: a database another process holds (BEGIN IMMEDIATE waits
        // busy_timeout, then fails) or one that opened read-only is a clear start-up error
        // rather than a stream of failed writes later.
        {
            let mut conn = pool.acquire().await.map_err(corrupt)?;
            let mut tx = sqlx::Connection::begin_with(&mut *conn, "BEGIN IMMEDIATE").await.map_err(corrupt)?;
            sqlx::query("CREATE TABLE farsight_write_probe (x INTEGER)")
                .execute(&mut *tx)
                .await
                .map_err(corrupt)?;
            tx.rollback().await.map_err(corrupt)?;
        }
        Ok(Store {
            pool,
            path: path.to_path_buf(),
            retention: Retention::default(),
        })
    }

    /// Applies `retention` from now on, and at once to every camera's history (a bound lowered
    /// across a restart, a camera that has gone quiet).
    pub async fn with_retention(mut self, retention: Retention) -> Result<Store, StoreError> {
        self.retention = retention;
        if retention != Retention::default() {
            let cameras: Vec<String> = sqlx::query_scalar("SELECT DISTINCT camera_id FROM learner_history")
                .fetch_all(&self.pool)
                .await
                .map_err(|e| self.err(e))?;
            let mut tx = self.pool.begin().await.map_err(|e| self.err(e))?;
            for c in &cameras {
                self.prune(&mut tx, c).await?;
            }
            tx.commit().await.map_err(|e| self.err(e))?;
        }
        Ok(self)
    }

    /// Deletes the camera's history rows beyond the retention bounds (inside the caller's
    /// transaction). Each delete is one range of an index, (camera_id, seq) or (camera_id, at):
    /// its cost grows with the rows deleted, not with the rows kept.
    async fn prune(&self, conn: &mut sqlx::SqliteConnection, camera: &str) -> Result<(), StoreError> {
        if self.retention.max_rows > 0 {
            let keep = i64::try_from(self.retention.max_rows).unwrap_or(i64::MAX);
            sqlx::query(
                "DELETE FROM learner_history WHERE camera_id = ?1 AND seq <= (SELECT MAX(seq) FROM learner_history WHERE camera_id = ?1) - ?2",
            )
            .bind(camera)
            .bind(keep)
            .execute(&mut *conn)
            .await
            .map_err(|e| self.err(e))?;
        }
        if let Some(age) = self.retention.age_modifier() {
            sqlx::query("DELETE FROM learner_history WHERE camera_id = ?1 AND at < strftime('%Y-%m-%dT%H:%M:%fZ', 'now', ?2)")
                .bind(camera)
                .bind(age)
                .execute(&mut *conn)
                .await
                .map_err(|e| self.err(e))?;
        }
        Ok(())
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn err(&self, e: sqlx::Error) -> StoreError {
        StoreError::Query {
            path: self.path.display().to_string(),
            detail: e.to_string(),
        }
    }

    /// Every camera's last committed state. A row this build cannot read (a value of the wrong
    /// type, a weight that is not a number, an unknown feature or phase, a window of another
    /// shape) is an error naming the camera and the column; nothing is changed.
    pub async fn load_all(&self) -> Result<Vec<CameraLearner>, StoreError> {
        let rows = sqlx::query(
            "SELECT camera_id, phase, threshold, far_distance_m, max_tiles, frames_seen, updates, converged_streak, window_json,
                    weights_json, bar_per_ms, cost_ms, recent_yield, coherence, under_bar, labels, ms_per_mpx, policy, theta
             FROM learner_state ORDER BY camera_id, policy",
        )
        .fetch_all(&self.pool)
        .await
        .map_err(|e| self.err(e))?;
        let mut out = Vec::with_capacity(rows.len());
        for r in rows {
            let camera_id: String = r.try_get(0).map_err(|e| self.corrupt("?", "camera_id", e.to_string()))?;
            let bad = |column: &str, d: String| self.corrupt(&camera_id, column, d);
            let real = |i: usize, column: &str| -> Result<f64, StoreError> {
                let v: Option<f64> = r.try_get(i).map_err(|e| bad(column, e.to_string()))?;
                match v {
                    Some(v) if v.is_finite() => Ok(v),
                    Some(v) => Err(bad(column, format!("{v} is not a finite number"))),
                    None => Err(bad(column, "NULL".into())),
                }
            };
            let count = |i: usize, column: &str| -> Result<u64, StoreError> {
                let v: i64 = r.try_get(i).map_err(|e| bad(column, e.to_string()))?;
                u64::try_from(v).map_err(|_| bad(column, format!("{v} is negative")))
            };
            let phase: String = r.try_get(1).map_err(|e| bad("phase", e.to_string()))?;
            let phase = Phase::parse(&phase).ok_or_else(|| bad("phase", format!("unknown phase {phase:?}")))?;
            let window_json: String = r.try_get(8).map_err(|e| bad("window_json", e.to_string()))?;
            let window = serde_json::from_str(&window_json).map_err(|e| bad("window_json", e.to_string()))?;
            let weights_json: String = r.try_get(9).map_err(|e| bad("weights_json", e.to_string()))?;
            let weights = super::transfer::weights_from_json(&weights_json).map_err(|d| bad("weights_json", d))?;
            let _threshold = real(2, "threshold")?;
            let policy: String = r.try_get(17).map_err(|e| bad("policy", e.to_string()))?;
            let policy = super::Policy::parse(&policy).map_err(|d| bad("policy", d))?;
            out.push(CameraLearner {
                camera_id: camera_id.clone(),
                policy,
                theta: real(18, "theta")?,
                phase,
                weights,
                bar_per_ms: real(10, "bar_per_ms")?,
                cost_ms: real(11, "cost_ms")?,
                recent_yield: real(12, "recent_yield")?,
                coherence: real(13, "coherence")?,
                under_bar: count(14, "under_bar")?,
                labels: count(15, "labels")?,
                ms_per_mpx: real(16, "ms_per_mpx")?,
                far_m: real(3, "far_distance_m")? as f32,
                max_tiles: (count(4, "max_tiles")? as usize).max(1),
                frames_seen: count(5, "frames_seen")?,
                updates: count(6, "updates")?,
                converged_streak: u32::try_from(count(7, "converged_streak")?).unwrap_or(u32::MAX),
                window,
            });
        }
        Ok(out)
    }

    fn corrupt(&self, camera: &str, column: &str, detail: String) -> StoreError {
        StoreError::Corrupt {
            path: self.path.display().to_string(),
            detail: format!("learner_state row of camera {camera:?}: {column}: {detail}"),
        }
    }

    /// The cameras that have a stored state, each with the policy of that state.
    pub async fn camera_ids(&self) -> Result<Vec<(String, super::Policy)>, StoreError> {
        let rows: Vec<(String, String)> = sqlx::query_as("SELECT camera_id, policy FROM learner_state ORDER BY camera_id, policy")
            .fetch_all(&self.pool)
            .await
            .map_err(|e| self.err(e))?;
        rows.into_iter()
            .map(|(c, p)| {
                let policy = super::Policy::parse(&p).map_err(|d| self.corrupt(&c, "policy", d))?;
                Ok((c, policy))
            })
            .collect()
    }

    /// Writes states and history in one transaction.
    pub async fn save(&self, states: &[CameraLearner], history: &[UpdateRecord]) -> Result<(), StoreError> {
        if states.is_empty() && history.is_empty() {
            return Ok(());
        }
        let mut conn = self.pool.acquire().await.map_err(|e| self.err(e))?;
        let r = self.write(&mut conn, states, history).await;
        if r.is_err() {
            // When COMMIT fails (disk full, I/O error) SQLite rolls the transaction back, but
            // sqlx still counts it as open and would turn the next BEGIN into a SAVEPOINT of
            // it: later writes would report success and never reach the file. A fresh
            // connection starts clean.
            let _ = conn.close().await;
        }
        r
    }

    async fn write(&self, conn: &mut sqlx::SqliteConnection, states: &[CameraLearner], history: &[UpdateRecord]) -> Result<(), StoreError> {
        let mut tx = sqlx::Connection::begin(conn).await.map_err(|e| self.err(e))?;
        let json_err = |e: serde_json::Error| StoreError::Query {
            path: self.path.display().to_string(),
            detail: e.to_string(),
        };
        for s in states {
            let window = serde_json::to_string(&s.window).map_err(json_err)?;
            let weights = super::transfer::weights_to_json(&s.weights);
            let stats = s.stats();
            sqlx::query(
                "INSERT INTO learner_state (camera_id, phase, threshold, far_distance_m, max_tiles, frames_seen, updates, converged_streak, window_json, activation_ratio, updated_at,
                                            weights_json, bar_per_ms, cost_ms, recent_yield, coherence, under_bar, labels, yield_per_ms, ms_per_mpx, policy, theta)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, strftime('%Y-%m-%dT%H:%M:%fZ', 'now'), ?11, ?12, ?13, ?14, ?15, ?16, ?17, ?18, ?19, ?20, ?21)
                 ON CONFLICT (camera_id, policy) DO UPDATE SET phase = excluded.phase, threshold = excluded.threshold,
                   far_distance_m = excluded.far_distance_m, max_tiles = excluded.max_tiles, frames_seen = excluded.frames_seen,
                   updates = excluded.updates, converged_streak = excluded.converged_streak, window_json = excluded.window_json,
                   activation_ratio = excluded.activation_ratio, updated_at = excluded.updated_at,
                   weights_json = excluded.weights_json, bar_per_ms = excluded.bar_per_ms,
                   cost_ms = excluded.cost_ms, recent_yield = excluded.recent_yield, coherence = excluded.coherence,
                   under_bar = excluded.under_bar, labels = excluded.labels, yield_per_ms = excluded.yield_per_ms,
                   ms_per_mpx = excluded.ms_per_mpx, theta = excluded.theta",
            )
            .bind(&s.camera_id)
            .bind(s.phase.as_str())
            .bind(s.threshold())
            .bind(f64::from(s.far_m))
            .bind(s.max_tiles as i64)
            .bind(s.frames_seen as i64)
            .bind(s.updates as i64)
            .bind(i64::from(s.converged_streak))
            .bind(window)
            .bind(stats.activation_ratio)
            .bind(weights)
            .bind(s.bar_per_ms)
            .bind(s.cost_ms)
            .bind(s.recent_yield)
            .bind(s.coherence)
            .bind(i64::try_from(s.under_bar).unwrap_or(i64::MAX))
            .bind(i64::try_from(s.labels).unwrap_or(i64::MAX))
            .bind(stats.yield_per_ms)
            .bind(s.ms_per_mpx)
            .bind(s.policy.as_str())
            .bind(s.theta)
            .execute(&mut *tx)
            .await
            .map_err(|e| self.err(e))?;
        }
        for h in history {
            sqlx::query(
                "INSERT INTO learner_history (camera_id, seq, at, phase, threshold, curvature_threshold, density_threshold, visibility_threshold, far_distance_m, max_tiles, frames_seen, activation_ratio, reason,
                                              bar_per_ms, yield_per_ms, cost_ms, capture, policy)
                 VALUES (?1, (SELECT COALESCE(MAX(seq), 0) + 1 FROM learner_history WHERE camera_id = ?1), strftime('%Y-%m-%dT%H:%M:%fZ', 'now'), ?2, ?3, 0, 0, 0, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13)",
            )
            .bind(&h.camera_id)
            .bind(h.phase.as_str())
            .bind(h.threshold)
            .bind(f64::from(h.far_m))
            .bind(h.max_tiles as i64)
            .bind(h.frames_seen as i64)
            .bind(h.activation_ratio)
            .bind(&h.reason)
            .bind(h.bar_per_ms)
            .bind(h.yield_per_ms)
            .bind(h.cost_ms)
            .bind(h.capture)
            .bind(h.policy.as_str())
            .execute(&mut *tx)
            .await
            .map_err(|e| self.err(e))?;
        }
        // Retention in the same transaction: the bound holds at every commit.
        let mut cameras: Vec<&str> = history.iter().map(|h| h.camera_id.as_str()).collect();
        cameras.sort_unstable();
        cameras.dedup();
        for c in cameras {
            self.prune(&mut tx, c).await?;
        }
        tx.commit().await.map_err(|e| self.err(e))
    }

    /// The row ids of a camera's history (never reused), oldest first (for tests and status).
    pub async fn history_ids(&self, camera: &str) -> Result<Vec<i64>, StoreError> {
        sqlx::query_scalar("SELECT id FROM learner_history WHERE camera_id = ?1 ORDER BY seq")
            .bind(camera)
            .fetch_all(&self.pool)
            .await
            .map_err(|e| self.err(e))
    }

    /// Number of history rows (for tests and status).
    pub async fn history_len(&self, camera: &str) -> Result<i64, StoreError> {
        sqlx::query_scalar("SELECT COUNT(*) FROM learner_history WHERE camera_id = ?1")
            .bind(camera)
            .fetch_one(&self.pool)
            .await
            .map_err(|e| self.err(e))
    }

    /// `PRAGMA integrity_check` result.
    pub async fn integrity_check(&self) -> Result<String, StoreError> {
        sqlx::query_scalar("PRAGMA integrity_check")
            .fetch_one(&self.pool)
            .await
            .map_err(|e| self.err(e))
    }

    pub async fn close(&self) {
        self.pool.close().await;
    }
}
