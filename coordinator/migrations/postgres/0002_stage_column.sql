-- One word per concept: the column that holds a job's stage (its kind, or evaluate/{policy})
-- was called `class`. The jobs_ready index follows the rename.
ALTER TABLE jobs RENAME COLUMN class TO stage;
