-- The paper's gate beside the yield gate (issue 27, docs/LEARNER.md): a camera has one state per
-- gate policy ('yield', the default, or 'paper'), so both gates learn side by side on the same
-- camera and neither overwrites the other. learner_state is rebuilt with the key
-- (camera_id, policy); every existing row is a yield-gate state. theta is the paper gate's
-- threshold on S (0 in yield rows). learner_history says which gate each update row is of (the
-- per-camera seq and retention still count a camera's rows of both).
CREATE TABLE learner_state_by_policy (
    camera_id            TEXT NOT NULL,
    policy               TEXT NOT NULL DEFAULT 'yield' CHECK (policy IN ('yield', 'paper')),
    phase                TEXT NOT NULL CHECK (phase IN ('init', 'learn', 'optimize')),
    threshold            REAL NOT NULL,
    far_distance_m       REAL NOT NULL,
    max_tiles            INTEGER NOT NULL,
    frames_seen          INTEGER NOT NULL,
    updates              INTEGER NOT NULL,
    converged_streak     INTEGER NOT NULL,
    window_json          TEXT NOT NULL,
    activation_ratio     REAL NOT NULL,
    updated_at           TEXT NOT NULL,
    weights_json         TEXT NOT NULL DEFAULT '{}',
    bar_per_ms           REAL NOT NULL DEFAULT 0,
    cost_ms              REAL NOT NULL DEFAULT 0,
    ms_per_mpx           REAL NOT NULL DEFAULT 0,
    recent_yield         REAL NOT NULL DEFAULT 0,
    coherence            REAL NOT NULL DEFAULT 0,
    under_bar            INTEGER NOT NULL DEFAULT 0,
    labels               INTEGER NOT NULL DEFAULT 0,
    yield_per_ms         REAL NOT NULL DEFAULT 0,
    theta                REAL NOT NULL DEFAULT 0,
    PRIMARY KEY (camera_id, policy)
);
INSERT INTO learner_state_by_policy (camera_id, policy, phase, threshold, far_distance_m, max_tiles, frames_seen, updates,
                                     converged_streak, window_json, activation_ratio, updated_at, weights_json, bar_per_ms,
                                     cost_ms, ms_per_mpx, recent_yield, coherence, under_bar, labels, yield_per_ms)
  SELECT camera_id, 'yield', phase, threshold, far_distance_m, max_tiles, frames_seen, updates, converged_streak,
         window_json, activation_ratio, updated_at, weights_json, bar_per_ms, cost_ms, ms_per_mpx, recent_yield,
         coherence, under_bar, labels, yield_per_ms
  FROM learner_state;
DROP TABLE learner_state;
ALTER TABLE learner_state_by_policy RENAME TO learner_state;

ALTER TABLE learner_history ADD COLUMN policy TEXT NOT NULL DEFAULT 'yield';
