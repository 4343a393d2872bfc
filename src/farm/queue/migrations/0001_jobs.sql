-- The farm's shared job book. Every state write names the lease epoch it holds (the fencing token):
-- a host whose lease was superseded cannot change a job again.
CREATE TABLE hosts (
    host        text PRIMARY KEY,
    pid         integer NOT NULL,
    started_at  timestamptz NOT NULL DEFAULT now(),
    seen_at     timestamptz NOT NULL DEFAULT now(),
    printers    jsonb NOT NULL DEFAULT '[]'
);

CREATE TABLE jobs (
    id            text PRIMARY KEY,
    -- sha256 of the stem and every input's name and bytes: the same pair dropped twice is one job.
    intake_key    text NOT NULL UNIQUE,
    stem          text NOT NULL,
    state         text NOT NULL,
    want_printer  text,
    want_material text,
    submitted_by  text NOT NULL,
    host          text,
    printer       text,
    epoch         bigint NOT NULL DEFAULT 0,
    lease_until   timestamptz,
    -- Set by the first write of `printing`: from then on only the host whose printer holds the
    -- print may go on with it, so an expired lease interrupts the job instead of freeing it.
    started       boolean NOT NULL DEFAULT false,
    layers        integer,
    last_layer    integer,
    copies_done   integer NOT NULL DEFAULT 0,
    error         text,
    outputs       jsonb,
    created_at    timestamptz NOT NULL DEFAULT now(),
    updated_at    timestamptz NOT NULL DEFAULT now()
);
CREATE INDEX jobs_claimable ON jobs (created_at, id) WHERE state NOT IN ('done', 'failed', 'interrupted');

CREATE TABLE inputs (
    job_id  text NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    name    text NOT NULL,
    bytes   bytea NOT NULL,
    PRIMARY KEY (job_id, name)
);

-- Every accepted change, in order: who wrote it under which epoch.
CREATE TABLE events (
    id      bigserial PRIMARY KEY,
    job_id  text NOT NULL REFERENCES jobs (id) ON DELETE CASCADE,
    host    text,
    epoch   bigint NOT NULL,
    state   text NOT NULL,
    note    text NOT NULL DEFAULT '',
    at      timestamptz NOT NULL DEFAULT now()
);
CREATE INDEX events_job ON events (job_id, id);

-- Every write the fencing token refused: a host that lost its lease and tried anyway.
CREATE TABLE refused (
    id            bigserial PRIMARY KEY,
    job_id        text NOT NULL,
    host          text NOT NULL,
    held_epoch    bigint NOT NULL,
    current_epoch bigint,
    current_host  text,
    state         text NOT NULL,
    at            timestamptz NOT NULL DEFAULT now()
);
