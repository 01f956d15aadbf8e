"""Dask cluster specs as importable config: where the recalibration's workers come from.

A spec names a cluster class by its dotted path and the keyword arguments it takes, so
nothing here imports ``dask_kubernetes``, ``dask_gateway`` or ``dask_jobqueue`` until a
spec of that kind is actually used (:meth:`ClusterSpec.task_runner`); a missing package
is a clear error naming what to install. Specs load from YAML files
(``infra/dask/<name>.yaml`` by name, or any path)::

    kind: slurm                 # local | kubernetes | gateway | slurm
    cluster:                    # keyword arguments of the cluster class
      queue: normal
      cores: 8
      memory: 32GB
      walltime: "04:00:00"
    adapt: {minimum: 1, maximum: 100}   # optional: adaptive scaling

Strings may use ``${VAR}`` environment variables (image tags, accounts, gateway URLs).
All workers must reach the same artifact store: give ``--out`` an fsspec URL
(``s3://bucket/planetcal``) or a shared file system path.
"""

from __future__ import annotations

import importlib.util
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

SPEC_DIR = Path(__file__).resolve().parent / "dask"

CLUSTER_CLASSES: dict[str, tuple[str, str]] = {
    # kind: (cluster class, pip package that provides it)
    "local": ("distributed.LocalCluster", "distributed"),
    "kubernetes": ("dask_kubernetes.operator.KubeCluster", "dask-kubernetes"),
    "gateway": ("dask_gateway.GatewayCluster", "dask-gateway"),
    "slurm": ("dask_jobqueue.SLURMCluster", "dask-jobqueue"),
}


class ClusterSpecError(ValueError):
    """A spec cannot be read or used; the message says what to fix or install."""


def _expand(value: Any) -> Any:
    if isinstance(value, str):
        return os.path.expandvars(value)
    if isinstance(value, list):
        return [_expand(v) for v in value]
    if isinstance(value, dict):
        return {k: _expand(v) for k, v in value.items()}
    return value


@dataclass(frozen=True)
class ClusterSpec:
    """One cluster: its ``kind`` (a key of :data:`CLUSTER_CLASSES`), the cluster class's
    keyword arguments and optional adaptive-scaling bounds (``minimum``/``maximum``)."""

    kind: str
    cluster: dict[str, Any] = field(default_factory=dict)
    adapt: dict[str, Any] | None = None
    source: str = ""

    def __post_init__(self) -> None:
        if self.kind not in CLUSTER_CLASSES:
            raise ClusterSpecError(
                f"cluster spec {self.source or '<inline>'}: unknown kind {self.kind!r} "
                f"(use one of {', '.join(CLUSTER_CLASSES)})"
            )

    @property
    def cluster_class(self) -> str:
        return CLUSTER_CLASSES[self.kind][0]

    @property
    def package(self) -> str:
        return CLUSTER_CLASSES[self.kind][1]

    def check_installed(self) -> None:
        """Raise ClusterSpecError when the cluster class's package is not installed."""
        module = self.cluster_class.rsplit(".", 1)[0]
        top = module.split(".")[0]
        if importlib.util.find_spec(top) is None or importlib.util.find_spec(module) is None:
            raise ClusterSpecError(
                f"cluster kind {self.kind!r} needs the package {self.package!r}: "
                f"pip install {self.package} (in the flow's environment and the worker image)"
            )

    def task_runner(self) -> Any:
        """A :class:`prefect_dask.DaskTaskRunner` that starts this cluster for a run."""
        from prefect_dask import DaskTaskRunner

        self.check_installed()
        return DaskTaskRunner(
            cluster_class=self.cluster_class,
            cluster_kwargs=_expand(dict(self.cluster)),
            adapt_kwargs=_expand(dict(self.adapt)) if self.adapt else None,
        )


def spec_path(name_or_path: str) -> Path:
    """A spec file: an existing path, or ``infra/dask/<name>.yaml``."""
    p = Path(name_or_path).expanduser()
    if p.is_file():
        return p
    named = SPEC_DIR / f"{name_or_path}.yaml"
    if named.is_file():
        return named
    known = ", ".join(sorted(f.stem for f in SPEC_DIR.glob("*.yaml")))
    raise ClusterSpecError(
        f"no cluster spec {name_or_path!r}: give a YAML file or one of the names {known}"
    )


def load_spec(name_or_path: str) -> ClusterSpec:
    """Read a spec YAML (see the module docstring)."""
    path = spec_path(name_or_path)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as e:
        raise ClusterSpecError(f"cluster spec {path} cannot be read: {e}") from e
    if not isinstance(data, dict) or "kind" not in data:
        raise ClusterSpecError(f"cluster spec {path} must be a mapping with a 'kind' key")
    unknown = sorted(set(data) - {"kind", "cluster", "adapt"})
    if unknown:
        raise ClusterSpecError(
            f"cluster spec {path}: unknown key(s) {', '.join(unknown)} (kind, cluster, adapt)"
        )
    cluster = data.get("cluster") or {}
    adapt = data.get("adapt")
    if not isinstance(cluster, dict) or (adapt is not None and not isinstance(adapt, dict)):
        raise ClusterSpecError(f"cluster spec {path}: 'cluster' and 'adapt' must be mappings")
    return ClusterSpec(str(data["kind"]), dict(cluster), adapt, source=str(path))
