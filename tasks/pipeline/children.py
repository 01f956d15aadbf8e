"""The site job's child processes: reconstruction and each camera's localization.

Native calls (COLMAP, onnxruntime, the solvers) run in a child Python process
(``python -m planetcal.tasks.pipeline.children MODE REQUEST ANSWER``) that is killed when
its time is up, because Prefect does not enforce ``timeout_seconds`` for sync tasks on
Dask; a segfault in COLMAP then kills the child, not the Dask worker. Requests and answers
cross as pickles in the site's work folder.
"""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from planetcal.tasks.imagery.providers.base import ImageryRecord
from planetcal.tasks.log import get_logger
from planetcal.tasks.pipeline.site_task import (
    SITE_MODEL_DIR,
    CameraTask,
    ChildCrashed,
    SiteJobConfig,
    failed_camera_record,
    record_config_hash,
    site_model_key,
)
from planetcal.tasks.pipeline.store import ArtifactStore
from planetcal.tasks.record import CalibrationRecord

log = get_logger(__name__)

# The folder holding the planetcal package (planetcal/tasks/pipeline/ lies under it, in a
# checkout through planetcal/'s links), for the children's import path.
PACKAGE_PARENT = Path(__file__).absolute().parents[3]


def run_child(
    mode: str,
    request: dict[str, Any],
    timeout_s: float,
    work: Path,
    child_log: Path | None = None,
) -> Any:
    """Run ``python -m planetcal.tasks.pipeline.children MODE`` on a pickled request, bounded by ``timeout_s``.

    Returns the child's pickled answer; raises TimeoutError or RuntimeError (crash, with
    the tail of its output) otherwise.
    """
    work.mkdir(parents=True, exist_ok=True)
    if child_log is None and (work.parents[1] / "logs").is_dir():
        child_log = work.parents[1] / "logs" / f"{work.name}-children.log"
    fd, req_path = tempfile.mkstemp(prefix=f"{mode}-", suffix=".req.pkl", dir=work)
    with os.fdopen(fd, "wb") as f:
        pickle.dump(request, f)
    out_path = req_path.replace(".req.pkl", ".out.pkl")
    env = dict(os.environ)
    # The child imports planetcal from where this process did (an installation or a checkout).
    env["PYTHONPATH"] = os.pathsep.join(
        [str(PACKAGE_PARENT), *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])]
    )
    cmd = [sys.executable, "-m", "planetcal.tasks.pipeline.children", mode, req_path, out_path]
    try:
        proc = subprocess.run(
            cmd, capture_output=True, text=True, timeout=timeout_s, env=env, cwd=str(work)
        )
    except subprocess.TimeoutExpired as e:
        raise TimeoutError(f"{mode} did not finish within {timeout_s:g} s (killed)") from e
    finally:
        Path(req_path).unlink(missing_ok=True)
    if child_log is not None:
        # COLMAP's and the stages' own output, kept beside the site's log.
        with open(child_log, "a") as f:
            f.write(f"==== {mode} (exit {proc.returncode}) ====\n{proc.stdout}{proc.stderr}\n")
    if proc.returncode != 0 or not Path(out_path).exists():
        tail = (proc.stderr or proc.stdout or "").strip().splitlines()[-3:]
        how = (
            f"killed by signal {-proc.returncode}"
            if proc.returncode < 0
            else f"exit code {proc.returncode}"
        )
        cls = ChildCrashed if proc.returncode < 0 else RuntimeError
        raise cls(f"{mode} process failed ({how}): {' | '.join(tail)}")
    try:
        with open(out_path, "rb") as f:
            answer = pickle.load(f)
    finally:
        Path(out_path).unlink(missing_ok=True)
    if isinstance(answer, dict) and answer.get("error"):
        raise RuntimeError(str(answer["error"]))
    return answer


def build_site_model(
    store: ArtifactStore,
    images: list[tuple[ImageryRecord, Path]],
    cfg: SiteJobConfig,
    work: Path,
) -> tuple[str, Path, bool, dict[str, Any]]:
    """The site model for ``images``: from the store when this content key exists, else
    reconstructed in a child process under ``cfg.reconstruct_timeout_s``.

    Returns (store key, local SITE_DIR, cached?, info with status/reason/stats).
    """
    ids = [f"{r.provider}:{r.image_id}" for r, _ in images]
    recon_cfg = cfg.calibrate.reconstruction
    key = site_model_key(ids, recon_cfg)
    cached = store.dir_complete(key)
    if not cached:
        with store.staging_dir(key) as tmp:
            answer = run_child(
                "reconstruct",
                {
                    "images": [(r.to_dict(), str(p)) for r, p in images],
                    "out_dir": str(tmp / SITE_MODEL_DIR),
                    "cfg": recon_cfg,
                },
                cfg.reconstruct_timeout_s,
                work,
            )
            store_json = {"imagery_ids": sorted(ids), **answer}
            (tmp / "result.json").write_text(json.dumps(store_json, indent=2, default=str))
    local = store.local_dir(key)
    info = json.loads((local / "result.json").read_text())
    return key, local / SITE_MODEL_DIR, cached, info


def localize_camera(
    cam: CameraTask,
    frame: Path,
    site_dir: Path,
    site_id: str,
    run_id: str,
    cfg: SiteJobConfig,
    work: Path,
) -> CalibrationRecord:
    """Localize and gate one camera in a child process; never raises for the camera's
    own problems (crash, time-out, bad frame): returns a ``failed`` record instead."""
    cfg_hash = record_config_hash(cfg)
    last = ""
    for attempt in range(1, max(cfg.camera_attempts, 1) + 1):
        try:
            rec = run_child(
                "localize",
                {
                    "camera": cam,
                    "frame": str(frame),
                    "site_dir": str(site_dir),
                    "site_id": site_id,
                    "run_id": run_id,
                    "cfg": cfg,
                },
                cfg.localize_timeout_s,
                work,
            )
            assert isinstance(rec, CalibrationRecord)
            rec.site_id = rec.site_id or site_id
            rec.config_hash = rec.config_hash or cfg_hash
            return rec
        except (TimeoutError, RuntimeError) as e:
            last = str(e)
            log.warning("camera %s: localization attempt %d failed: %s", cam.camera_id, attempt, e)
    return failed_camera_record(
        cam, run_id, site_id, f"localization: {last}", record_config_hash(cfg)
    )


def _child_reconstruct(req: dict[str, Any]) -> dict[str, Any]:
    from planetcal.tasks.sfm.reconstruct import reconstruct_site

    images = [(ImageryRecord.from_dict(d), Path(p)) for d, p in req["images"]]
    res = reconstruct_site(images, Path(req["out_dir"]), req["cfg"])
    return {
        "status": getattr(res, "status", ""),
        "reason": getattr(res, "reason", ""),
        "stats": getattr(res, "stats", {}),
    }


def _child_localize(req: dict[str, Any]) -> CalibrationRecord:
    from planetcal.tasks.pipeline.calibrate import calibrate_in_site
    from planetcal.tasks.sfm.site_model import SiteModel

    cam: CameraTask = req["camera"]
    cfg: SiteJobConfig = req["cfg"]
    site = SiteModel.load(Path(req["site_dir"]))
    return calibrate_in_site(
        cam.camera_id,
        Path(req["frame"]),
        site,
        req["run_id"],
        cfg.calibrate,
        lat=cam.lat,
        lon=cam.lon,
        site_id=req["site_id"],
    )


def _child_main(argv: list[str]) -> int:
    import traceback

    mode, req_path, out_path = argv
    with open(req_path, "rb") as f:
        req = pickle.load(f)
    try:
        answer: Any = {"reconstruct": _child_reconstruct, "localize": _child_localize}[mode](req)
    except Exception as e:  # the parent turns it into the camera's/site's reason
        traceback.print_exc()
        answer = {"error": f"{type(e).__name__}: {e}"}
    tmp = out_path + ".tmp"
    with open(tmp, "wb") as f:
        pickle.dump(answer, f)
    os.replace(tmp, out_path)
    return 0


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1:]))


if __name__ == "__main__":
    sys.exit(_child_main(sys.argv[1:]))
