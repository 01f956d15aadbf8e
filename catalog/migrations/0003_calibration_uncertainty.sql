-- Schema version 3: honest uncertainty on calibrations (issue 34). position_sigma_m now
-- includes the site's GPS placement and scale; position_sigma_local_m is the camera's
-- within the site model alone. Columns appended in tasks.record.RECORD_FIELDS order.

ALTER TABLE calibrations ADD COLUMN position_sigma_local_m DOUBLE;
ALTER TABLE calibrations ADD COLUMN rotation_sigma_deg DOUBLE;
ALTER TABLE calibrations ADD COLUMN principal_point_sigma_px DOUBLE;

-- The view's columns were bound when it was made: make it again over the wider table.
DROP VIEW latest_calibrations;
CREATE VIEW latest_calibrations AS
SELECT c.*
FROM calibrations AS c
LEFT JOIN runs AS r ON r.run_id = c.run_id
WHERE c.status = 'accepted'
QUALIFY row_number() OVER (
    PARTITION BY c.camera_id
    ORDER BY c.created_at DESC NULLS LAST, r.started_at DESC NULLS LAST, c.run_id DESC
) = 1;
