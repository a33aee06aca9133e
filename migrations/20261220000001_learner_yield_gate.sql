-- The yield gate (issue 19): the learner predicts what the far pass will find and runs it where
-- that is worth its cost, instead of holding the SR activation ratio in a band.
--
-- learner_state: the model (weights by feature name, JSON), the bar, the running means of the far
-- path's cost (per far pass and per megapixel of magnified crops), recent yield and coherence,
-- and two counters. The v1 gates on 1-Sκ, 1-Sρ and Sv are
-- gone; `threshold` now holds the bar in expected far detections per frame.
ALTER TABLE learner_state ADD COLUMN weights_json TEXT NOT NULL DEFAULT '{}';
ALTER TABLE learner_state ADD COLUMN bar_per_ms REAL NOT NULL DEFAULT 0;
ALTER TABLE learner_state ADD COLUMN cost_ms REAL NOT NULL DEFAULT 0;
ALTER TABLE learner_state ADD COLUMN ms_per_mpx REAL NOT NULL DEFAULT 0;
ALTER TABLE learner_state ADD COLUMN recent_yield REAL NOT NULL DEFAULT 0;
ALTER TABLE learner_state ADD COLUMN coherence REAL NOT NULL DEFAULT 0;
ALTER TABLE learner_state ADD COLUMN under_bar INTEGER NOT NULL DEFAULT 0;
ALTER TABLE learner_state ADD COLUMN labels INTEGER NOT NULL DEFAULT 0;
-- Derived from the window at each write, for people reading the table (as activation_ratio).
ALTER TABLE learner_state ADD COLUMN yield_per_ms REAL NOT NULL DEFAULT 0;

-- A v1 camera's θ and gates held the activation ratio in a band; they say nothing about what its
-- far pass finds. Each such camera starts over in init (its window has the v1 shape), and its
-- history says so, with the values it had.
INSERT INTO learner_history (camera_id, seq, at, phase, threshold, curvature_threshold, density_threshold,
                             visibility_threshold, far_distance_m, max_tiles, frames_seen, activation_ratio, reason)
  SELECT s.camera_id,
         (SELECT COALESCE(MAX(h.seq), 0) + 1 FROM learner_history h WHERE h.camera_id = s.camera_id),
         strftime('%Y-%m-%dT%H:%M:%fZ', 'now'), 'init', 0, s.curvature_threshold, s.density_threshold,
         s.visibility_threshold, s.far_distance_m, s.max_tiles, 0, s.activation_ratio,
         printf('migrated to the yield gate: the v1 learner''s threshold %.4f and gates %.3f/%.3f/%.3f (%s, %d frames) do not carry over; back to init',
                s.threshold, s.curvature_threshold, s.density_threshold, s.visibility_threshold, s.phase, s.frames_seen)
  FROM learner_state s;
UPDATE learner_state SET phase = 'init', threshold = 0, frames_seen = 0, updates = 0, converged_streak = 0,
                         window_json = '[]', activation_ratio = 0;
ALTER TABLE learner_state DROP COLUMN curvature_threshold;
ALTER TABLE learner_state DROP COLUMN density_threshold;
ALTER TABLE learner_state DROP COLUMN visibility_threshold;

-- learner_history: what each update left. The v1 gate columns stay for the rows written before
-- (0 in rows of the yield gate); capture is NULL while no frame under the bar was explored.
ALTER TABLE learner_history ADD COLUMN bar_per_ms REAL NOT NULL DEFAULT 0;
ALTER TABLE learner_history ADD COLUMN yield_per_ms REAL NOT NULL DEFAULT 0;
ALTER TABLE learner_history ADD COLUMN cost_ms REAL NOT NULL DEFAULT 0;
ALTER TABLE learner_history ADD COLUMN capture REAL;
