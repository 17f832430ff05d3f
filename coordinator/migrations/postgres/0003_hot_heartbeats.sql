-- Heartbeats are most of the writes (a fleet of 1,000 workers renews 2,000 leases a second).
-- With `lease_expires_ms` indexed, every renewal was a non-HOT update: a new entry in each of
-- the table's indexes and a dead tuple, 53,000 of them in 20 s of load, which the renewal and
-- completion statements (planned as a bitmap scan of this index) then walked past, so their
-- latency grew with the run until autovacuum came (BENCHMARKS.md, "Load"). Keyed by `id`,
-- the index no longer covers a column a heartbeat changes: renewals are HOT updates, pruned in
-- place without vacuum, and the reaper filters the few leased rows by their expiry instead.
DROP INDEX jobs_leased;
CREATE INDEX jobs_leased ON jobs (id) WHERE state = 'leased';
