-- pushgen job store, SQLite. Times are ms since the Unix epoch.
CREATE TABLE campaigns (
    id          TEXT PRIMARY KEY NOT NULL,
    name        TEXT NOT NULL,
    spec        BLOB NOT NULL,              -- prost-encoded pushgen.v1.CampaignSpec
    state       TEXT NOT NULL,              -- queued running succeeded failed cancelled
    error       TEXT NOT NULL DEFAULT '',
    jobs_total  INTEGER NOT NULL,
    jobs_left   INTEGER NOT NULL,           -- jobs not yet succeeded
    created_ms  INTEGER NOT NULL,
    updated_ms  INTEGER NOT NULL
);
CREATE INDEX campaigns_created ON campaigns (created_ms);

CREATE TABLE jobs (
    id               INTEGER PRIMARY KEY AUTOINCREMENT,
    campaign_id      TEXT NOT NULL REFERENCES campaigns (id),
    key              TEXT NOT NULL,         -- artifact-key stem, unique in the campaign
    kind             TEXT NOT NULL,
    class            TEXT NOT NULL,         -- lease class: the kind, or evaluate/{policy}
    params           BLOB NOT NULL,         -- prost-encoded pushgen.v1.JobParams
    state            TEXT NOT NULL,         -- blocked ready leased succeeded failed cancelled
    deps_left        INTEGER NOT NULL,
    n_deps           INTEGER NOT NULL,
    n_dependants     INTEGER NOT NULL,
    attempt          INTEGER NOT NULL DEFAULT 0,
    run_after_ms     INTEGER NOT NULL DEFAULT 0,
    lease_token      TEXT,
    lease_expires_ms INTEGER NOT NULL DEFAULT 0,
    worker_id        TEXT NOT NULL DEFAULT '',
    progress         REAL NOT NULL DEFAULT 0,
    samples          INTEGER NOT NULL DEFAULT 0,
    n_published      INTEGER NOT NULL DEFAULT 0,
    error            TEXT NOT NULL DEFAULT '',
    summary_json     TEXT NOT NULL DEFAULT '',
    created_ms       INTEGER NOT NULL,
    started_ms       INTEGER NOT NULL DEFAULT 0,
    finished_ms      INTEGER NOT NULL DEFAULT 0,
    UNIQUE (campaign_id, key)
);
-- The claim query's index: only runnable rows, in claim order within a class.
CREATE INDEX jobs_ready ON jobs (class, id) WHERE state = 'ready';
-- The reaper's index: only leased rows.
CREATE INDEX jobs_leased ON jobs (lease_expires_ms) WHERE state = 'leased';
-- Not (campaign_id, state): every state change would move an entry of it (measured: 3x
-- slower lease + complete on SQLite). A campaign's jobs are few enough to filter.
CREATE INDEX jobs_campaign ON jobs (campaign_id);

CREATE TABLE job_deps (
    dep_id  INTEGER NOT NULL,               -- the job depended on
    job_id  INTEGER NOT NULL,               -- the dependant
    PRIMARY KEY (dep_id, job_id)
) WITHOUT ROWID;
CREATE INDEX job_deps_job ON job_deps (job_id, dep_id);

CREATE TABLE artifacts (
    id          INTEGER PRIMARY KEY AUTOINCREMENT,
    campaign_id TEXT NOT NULL,
    job_id      INTEGER NOT NULL,
    key         TEXT NOT NULL,
    kind        TEXT NOT NULL,
    size_bytes  INTEGER NOT NULL,
    records     INTEGER NOT NULL,
    sha256      TEXT NOT NULL,
    published   INTEGER NOT NULL,           -- 1: published while running, 0: a completion output
    created_ms  INTEGER NOT NULL,
    UNIQUE (campaign_id, key)
);
CREATE INDEX artifacts_job ON artifacts (job_id);
