-- Retention of learner_history (learner.history_max_rows, learner.history_max_age_days).
-- seq numbers a camera's rows 1, 2, 3, … (MAX + 1 on insert; it starts again at 1 only when
-- none of the camera's rows is left), so that "keep the newest N" is one index range
-- (seq <= MAX(seq) - N) instead of a walk over all N kept rows; the age bound walks
-- (camera_id, at). The (camera_id, seq) index replaces (camera_id, id): the same order per camera.
ALTER TABLE learner_history ADD COLUMN seq INTEGER NOT NULL DEFAULT 0;
UPDATE learner_history SET seq = r.n
  FROM (SELECT id, row_number() OVER (PARTITION BY camera_id ORDER BY id) AS n FROM learner_history) AS r
  WHERE learner_history.id = r.id;
DROP INDEX learner_history_camera;
CREATE UNIQUE INDEX learner_history_camera_seq ON learner_history (camera_id, seq);
CREATE INDEX learner_history_camera_at ON learner_history (camera_id, at);
