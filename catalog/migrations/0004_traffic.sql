-- Schema version 4: traffic (issue 31). Speed-trap crossings measured in a camera's video
-- and their aggregate per trap, direction and period. Columns are catalog.parts
-- PART_SCHEMAS["traffic_crossings"] and ["traffic_counts"], in order. Speeds in m/s.
CREATE TABLE traffic_crossings (
    run_id              VARCHAR NOT NULL,
    camera_id           VARCHAR NOT NULL,
    trap_id             VARCHAR NOT NULL,
    track_id            INTEGER NOT NULL,
    t                   TIMESTAMPTZ NOT NULL,  -- the crossing instant (clip start + t_s)
    t_s                 DOUBLE NOT NULL,       -- seconds from the clip's first frame
    direction           INTEGER NOT NULL CHECK (direction IN (-1, 1)),
    lane                INTEGER,
    speed_mps           DOUBLE NOT NULL,
    speed_sigma_mps     DOUBLE,                -- from the calibration's own sigmas
    heading_deg         DOUBLE,
    offset_m            DOUBLE,                -- along the trap from its first end
    calibration_run_id  VARCHAR,               -- the calibration measured with
    source              VARCHAR                -- the video, stream or frames measured
);

-- One row per camera, trap, direction and period (the run's --period, whole periods
-- from the clip's start).
CREATE TABLE traffic_counts (
    run_id              VARCHAR NOT NULL,
    camera_id           VARCHAR NOT NULL,
    trap_id             VARCHAR NOT NULL,
    direction           INTEGER NOT NULL,
    period_start        TIMESTAMPTZ NOT NULL,
    period_s            DOUBLE NOT NULL,
    n_crossings         INTEGER NOT NULL,
    mean_speed_mps      DOUBLE,
    median_speed_mps    DOUBLE,
    p85_speed_mps       DOUBLE
);
