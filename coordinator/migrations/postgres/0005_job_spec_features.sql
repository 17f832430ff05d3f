-- The spec features (pushgen_proto::SPEC_FEATURES, bit i for feature i) that a job's
-- campaign uses: the claim statement leases a job only to a worker whose declared mask
-- covers them, so a worker too old for one campaign still runs the others' jobs. Jobs of
-- campaigns created before this column are 0 here; the coordinator's give-back after the
-- claim still keeps such jobs from a worker that does not declare their features.
ALTER TABLE jobs ADD COLUMN spec_features BIGINT NOT NULL DEFAULT 0;
