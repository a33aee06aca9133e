-- Current learner parameters and phase per camera; the sliding window as JSON so a restart resumes
-- exactly where the learner was.
CREATE TABLE learner_state (
    camera_id            TEXT PRIMARY KEY NOT NULL,
    phase                TEXT NOT NULL CHECK (phase IN ('init', 'learn', 'optimize')),
    threshold            REAL NOT NULL,
    curvature_threshold  REAL NOT NULL,
    density_threshold    REAL NOT NULL,
    visibility_threshold REAL NOT NULL,
    far_distance_m       REAL NOT NULL,
    max_tiles            INTEGER NOT NULL,
    frames_seen          INTEGER NOT NULL,
    updates              INTEGER NOT NULL,
    converged_streak     INTEGER NOT NULL,
    window_json          TEXT NOT NULL,
    activation_ratio     REAL NOT NULL,
    updated_at           TEXT NOT NULL
);

-- Append-only history of parameter updates.
CREATE TABLE learner_history (
    id                   INTEGER PRIMARY KEY AUTOINCREMENT,
    camera_id            TEXT NOT NULL,
    at                   TEXT NOT NULL,
    phase                TEXT NOT NULL,
    threshold            REAL NOT NULL,
    curvature_threshold  REAL NOT NULL,
    density_threshold    REAL NOT NULL,
    visibility_threshold REAL NOT NULL,
    far_distance_m       REAL NOT NULL,
    max_tiles            INTEGER NOT NULL,
    frames_seen          INTEGER NOT NULL,
    activation_ratio     REAL NOT NULL,
    reason               TEXT NOT NULL
);

CREATE INDEX learner_history_camera ON learner_history (camera_id, id);
