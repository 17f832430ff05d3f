-- The CPU time a runner's process spent on a job's completing attempt (CompleteJob's cpu_ms),
-- so that a stage's status says how many cores its jobs kept busy, not only how long they
-- held their leases.
ALTER TABLE jobs ADD COLUMN cpu_ms BIGINT NOT NULL DEFAULT 0;
