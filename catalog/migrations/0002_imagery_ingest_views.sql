-- Schema version 2: the imagery each run used, ingest bookkeeping on runs, and the view of
-- the latest accepted calibration per camera.

CREATE TABLE imagery (
    provider      VARCHAR NOT NULL,
    image_id      VARCHAR NOT NULL,
    lat           DOUBLE,
    lon           DOUBLE,
    alt           DOUBLE,
    captured_at   TIMESTAMPTZ,
    camera_type   VARCHAR,
    heading_deg   DOUBLE,
    pitch_deg     DOUBLE,
    roll_deg      DOUBLE,
    sequence_id   VARCHAR,
    licence       VARCHAR,
    attribution   VARCHAR,
    run_id        VARCHAR NOT NULL,
    site_id       VARCHAR,
    camera_id     VARCHAR
);

-- sha256 over the run's parts and run row: an ingest with the same fingerprint is a no-op.
ALTER TABLE runs ADD COLUMN parts_sha256 VARCHAR;
ALTER TABLE runs ADD COLUMN ingested_at TIMESTAMPTZ;

-- Latest = newest created_at, then the newest run start, then the largest run_id.
CREATE VIEW latest_calibrations AS
SELECT c.*
FROM calibrations AS c
LEFT JOIN runs AS r ON r.run_id = c.run_id
WHERE c.status = 'accepted'
QUALIFY row_number() OVER (
    PARTITION BY c.camera_id
    ORDER BY c.created_at DESC NULLS LAST, r.started_at DESC NULLS LAST, c.run_id DESC
) = 1;
