"""The site job's child processes: reconstruction and each camera's localization.

Native calls (COLMAP, onnxruntime, the solvers) run in a child Python process
(``python -m planetcal.tasks.pipeline.children MODE REQUEST ANSWER``) that is killed when
its time is up, because Prefect does not enforce ``timeout_seconds`` for sync tasks on
Dask; a segfault in COLMAP then kills the child, not the Dask worker. Requests and answers
cross as pickles in the site's work folder.

A child never outlives the process that started it (a Dask worker killed by the run's
end, by ``kill -9`` or by the OOM killer): on Linux the kernel sends it SIGKILL when its
parent dies (``PR_SET_PDEATHSIG``), elsewhere a watchdog thread exits when its parent pid
changes.
"""

from __future__ import annotations

import ctypes
import json
import os
import pickle
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

from planetcal.tasks.imagery.providers.base import ImageryRecord
from planetcal.tasks.log import get_logger
from planetcal.tasks.pipeline.site_task import (
    SITE_MODEL_DIR,
    CameraTask,
    ChildCrashed,
    SiteDeadline,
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

# The pid of the process that started a child (read by the child's watchdog).
ENV_PARENT_PID = "PLANETCAL_CHILD_PARENT_PID"
_PR_SET_PDEATHSIG = 1  # from <linux/prctl.h>


class SiteDeadlinePassed(TimeoutError):
    """The site's wall-clock limit (``SiteJobConfig.site_timeout_s``) ran out; its text is
    the cameras' reason."""


def _die_with_parent() -> None:
    """End this process when the one that started it dies, even by SIGKILL.

    Asks the kernel for SIGKILL at the parent's death (Linux), then checks that the parent
    is still the one that started us (it may have died before the request); elsewhere a
    daemon thread polls ``os.getppid()`` twice a second."""
    expected = int(os.environ.get(ENV_PARENT_PID, "0") or 0)
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if expected and os.getppid() != expected:
        os._exit(1)

    def watch() -> None:
        while True:
            time.sleep(0.5)
            if expected and os.getppid() != expected:
                os._exit(1)

    threading.Thread(target=watch, name="parent-watchdog", daemon=True).start()


def run_child(
    mode: str,
    request: dict[str, Any],
    timeout_s: float,
    work: Path,
    child_log: Path | None = None,
    deadline: SiteDeadline | None = None,
) -> Any:
    """Run ``python -m planetcal.tasks.pipeline.children MODE`` on a pickled request, bounded by
    ``timeout_s`` and by what is left of the site's ``deadline``.

    Returns the child's pickled answer; raises SiteDeadlinePassed (the site's time ran out,
    before or during the child), TimeoutError (the child's own limit) or RuntimeError
    (crash, with the tail of its output) otherwise.
    """
    limit_s, by_site = timeout_s, False
    if deadline is not None:
        left = deadline.remaining_s()
        if left <= 0:
            raise SiteDeadlinePassed(deadline.reason())
        if left < timeout_s:
            limit_s, by_site = left, True
    work.mkdir(parents=True, exist_ok=True)
    if child_log is None and (work.parents[1] / "logs").is_dir():
        child_log = work.parents[1] / "logs" / f"{work.name}-children.log"
    fd, req_path = tempfile.mkstemp(prefix=f"{mode}-", suffix=".req.pkl", dir=work)
    with os.fdopen(fd, "wb") as f:
        pickle.dump(request, f)
    out_path = req_path.replace(".req.pkl", ".out.pkl")
    env = dict(os.environ)
    env[ENV_PARENT_PID] = str(os.getpid())
    # The child imports planetcal from where this process did (an installation or a checkout).
    env["PYTHONPATH"] = os.pathsep.join(
        [str(PACKAGE_PARENT), *([env["PYTHONPATH"]] if env.get("PYTHONPATH") else [])]
    )
    cmd = [sys.executable, "-m", "planetcal.tasks.pipeline.children", mode, req_path, out_path]
    try:
        proc = subprocess.run(
            cmd, capture_output=True, text=True, timeout=limit_s, env=env, cwd=str(work)
        )
    except subprocess.TimeoutExpired as e:
        if by_site and deadline is not None:
            raise SiteDeadlinePassed(f"{deadline.reason()}; {mode} killed") from e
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
    deadline: SiteDeadline | None = None,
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
                deadline=deadline,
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
    deadline: SiteDeadline | None = None,
    inliers_out: Path | None = None,
) -> CalibrationRecord:
    """Localize and gate one camera in a child process; never raises for the camera's
    own problems (crash, time-out, bad frame) or the site's time running out: returns a
    ``failed`` record instead. ``inliers_out``: where the child writes the localization's
    inliers (see :func:`~planetcal.tasks.pipeline.calibrate.calibrate_in_site`)."""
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
                    "inliers_out": str(inliers_out) if inliers_out is not None else None,
                },
                cfg.localize_timeout_s,
                work,
                deadline=deadline,
            )
            assert isinstance(rec, CalibrationRecord)
            rec.site_id = rec.site_id or site_id
            rec.config_hash = rec.config_hash or cfg_hash
            return rec
        except SiteDeadlinePassed as e:
            last = str(e)
            break  # a retry would have no time either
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
        inliers_out=Path(req["inliers_out"]) if req.get("inliers_out") else None,
    )


def _child_main(argv: list[str]) -> int:
    import traceback

    _die_with_parent()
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
