-- Schema version 6: calibrations without a road plane (issue 33). ground_model is 'plane'
-- (plane, camera height and homography from the site's road plane) or 'none' (the site
-- found no road plane: those columns are NULL and ground_reason says why); NULL for a
-- record without a localization. Columns appended in tasks.record.RECORD_FIELDS order.

ALTER TABLE calibrations ADD COLUMN ground_model VARCHAR;
ALTER TABLE calibrations ADD COLUMN ground_reason VARCHAR;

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
