-- Schema version 5: view checks (issue 32). One row per camera per watch run: the current
-- frame against the reference frame of the camera's current calibration. Columns are
-- catalog.parts PART_SCHEMAS["view_checks"], in order. Angles in degrees, metres.
CREATE TABLE view_checks (
    run_id                  VARCHAR NOT NULL,
    camera_id               VARCHAR NOT NULL,
    checked_at              TIMESTAMPTZ NOT NULL,
    outcome                 VARCHAR NOT NULL CHECK (outcome IN
                                ('unchanged', 'moved', 'offline', 'placeholder', 'frozen', 'unknown')),
    reason                  VARCHAR,
    frame_sha256            VARCHAR,
    reference_run_id        VARCHAR,  -- the calibration checked against
    reference_frame_sha256  VARCHAR,
    preset_run_id           VARCHAR,  -- an earlier calibration the view returned to (made current)
    rotation_deg            DOUBLE,
    zoom_ratio              DOUBLE,
    n_features              INTEGER,
    n_matches               INTEGER,
    n_inliers               INTEGER,
    residual_px             DOUBLE,
    cpu_s                   DOUBLE,
    -- Derived pose (a pan/tilt at the same zoom): cam_from_ecef, not accepted.
    derived_qw              DOUBLE,
    derived_qx              DOUBLE,
    derived_qy              DOUBLE,
    derived_qz              DOUBLE,
    derived_tx              DOUBLE,
    derived_ty              DOUBLE,
    derived_tz              DOUBLE,
    derived_heading_deg     DOUBLE,
    derived_tilt_deg        DOUBLE,
    derived_roll_deg        DOUBLE
);

-- The newest check of each camera.
CREATE VIEW latest_view_checks AS
SELECT * FROM view_checks
QUALIFY row_number() OVER (PARTITION BY camera_id ORDER BY checked_at DESC, run_id DESC) = 1;
