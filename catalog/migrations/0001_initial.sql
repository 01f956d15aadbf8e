-- planetcal results catalog, schema version 1: cameras, runs, calibrations, metrics.

-- The camera catalog as last imported (upsert by camera_id). image_uri / imagery_uri are as
-- written in the Parquet catalog: relative ones are relative to catalog_uri's folder.
CREATE TABLE cameras (
    camera_id     VARCHAR PRIMARY KEY,
    lat           DOUBLE NOT NULL,
    lon           DOUBLE NOT NULL,
    image_uri     VARCHAR NOT NULL,
    name          VARCHAR,
    heading_deg   DOUBLE,
    radius_m      DOUBLE NOT NULL,
    providers     VARCHAR[],
    enabled       BOOLEAN NOT NULL,
    tags          MAP(VARCHAR, VARCHAR),
    imagery_uri   VARCHAR,
    frame_sha256  VARCHAR,
    catalog_uri   VARCHAR,
    imported_at   TIMESTAMPTZ NOT NULL
);

-- One row per recalibration run; the n_* counts are computed from its calibrations at ingest.
CREATE TABLE runs (
    run_id            VARCHAR PRIMARY KEY,
    status            VARCHAR,
    started_at        TIMESTAMPTZ,
    finished_at       TIMESTAMPTZ,
    catalog_uri       VARCHAR,
    run_dir           VARCHAR,
    config_hash       VARCHAR,
    software_version  VARCHAR,
    config_json       VARCHAR,
    n_cameras         INTEGER,
    n_accepted        INTEGER,
    n_rejected        INTEGER,
    n_failed          INTEGER
);

-- Columns are exactly tasks.record.RECORD_FIELDS, in order. Units: pixels, metres, degrees.
CREATE TABLE calibrations (
    camera_id              VARCHAR NOT NULL,
    run_id                 VARCHAR NOT NULL,
    status                 VARCHAR NOT NULL CHECK (status IN ('accepted', 'rejected', 'failed')),
    reason                 VARCHAR,
    site_id                VARCHAR,
    width                  INTEGER,
    height                 INTEGER,
    fx                     DOUBLE,
    fy                     DOUBLE,
    cx                     DOUBLE,
    cy                     DOUBLE,
    k1                     DOUBLE,
    k2                     DOUBLE,
    p1                     DOUBLE,
    p2                     DOUBLE,
    qw                     DOUBLE,
    qx                     DOUBLE,
    qy                     DOUBLE,
    qz                     DOUBLE,
    tx                     DOUBLE,
    ty                     DOUBLE,
    tz                     DOUBLE,
    lat                    DOUBLE,
    lon                    DOUBLE,
    alt                    DOUBLE,
    heading_deg            DOUBLE,
    tilt_deg               DOUBLE,
    roll_deg               DOUBLE,
    plane_nx               DOUBLE,
    plane_ny               DOUBLE,
    plane_nz               DOUBLE,
    plane_d                DOUBLE,
    enu_origin_lat         DOUBLE,
    enu_origin_lon         DOUBLE,
    enu_origin_alt         DOUBLE,
    camera_height_m        DOUBLE,
    ground_homography      DOUBLE[],
    num_inliers            INTEGER,
    inlier_ratio           DOUBLE,
    reprojection_error_px  DOUBLE,
    matched_views          INTEGER,
    gps_residual_m         DOUBLE,
    focal_sigma_px         DOUBLE,
    position_sigma_m       DOUBLE,
    imagery_ids            VARCHAR[],
    imagery_dates          VARCHAR[],
    software_version       VARCHAR,
    config_hash            VARCHAR,
    frame_sha256           VARCHAR,
    created_at             TIMESTAMPTZ
);

-- Long format: one figure per row; camera_id is NULL for run-level figures.
CREATE TABLE metrics (
    run_id     VARCHAR NOT NULL,
    camera_id  VARCHAR,
    name       VARCHAR NOT NULL,
    value      DOUBLE
);
