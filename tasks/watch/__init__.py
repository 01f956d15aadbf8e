"""View checks: is a calibrated camera still looking where its calibration says?

:mod:`.view_check` compares a current frame with the calibration's reference frame,
:mod:`.derive` turns a pure rotation into a derived pose, :mod:`.presets` recognises a
return to an earlier calibrated view, :mod:`.check_camera` runs the three for one camera
on a worker (Parquet parts out, never DuckDB)."""
