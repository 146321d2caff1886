"""The scenes' top-down maps: a bundle's ``scene_map.json``, drawn by the service's page.

Per scene: the plan axes (the two world axes seen from above, drawn right and up), the extent of
the training cameras on them, and their positions thinned to one per cell of a grid (doubled
from 0.1 m until at most ``max_points`` cells are occupied). "Above" is the mean of the cameras' up direction
(camera y points down), so z-up worlds (the rendered benchmark) and y-down ones (7Scenes) both
draw unmirrored. A few kB per bundle; torch-free.

Export writes the map (``export.export_bundle``); ``add_scene_map`` adds one to an existing
bundle from a dataset's ``labels/train.csv`` and re-writes the manifest's checksum.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from larpose.bundle import FileSpec, file_spec, load_manifest, write_manifest
from larpose.data.labels_csv import LabelTable
from larpose.errors import BundleError
from larpose.fsio import atomic_write_text
from larpose.pose import quat_to_rotmat

SCENE_MAP_NAME = "scene_map.json"
MAX_POINTS = 120
FIRST_GRID_M = 0.1


class ScenePlan(BaseModel):
    """One scene seen from above, in plan coordinates (metres along ``plan_axes``)."""

    model_config = ConfigDict(extra="forbid")

    plan_axes: tuple[int, int] = Field(description="world axes drawn to the right and upwards (0 = x, 1 = y, 2 = z)")
    extent_min: tuple[float, float] = Field(description="smallest training camera position on the plan axes, m")
    extent_max: tuple[float, float] = Field(description="largest training camera position on the plan axes, m")
    grid_m: float = Field(gt=0, description="cell size the points were thinned to, m")
    points: list[tuple[float, float]] = Field(description="one training camera per occupied grid cell, m (to 1 cm)")
    frames: int = Field(ge=1, description="training frames summarised")


class SceneMap(BaseModel):
    """``scene_map.json``: a plan per scene name (scenes without training frames are absent)."""

    model_config = ConfigDict(extra="forbid")

    schema_version: int = Field(default=1, description="scene map schema version")
    scenes: dict[str, ScenePlan]


def plan_axes(q_n4: np.ndarray) -> tuple[int, int]:
    """World axes (right, up on the page) of a top-down view of cameras with rotations `q_n4`
    (camera-to-world, w first): the two axes other than the one nearest the mean up direction,
    ordered so that right x up points towards the viewer."""
    up = -quat_to_rotmat(q_n4)[:, :, 1].mean(axis=0)
    vertical = int(np.argmax(np.abs(up)))
    a, b = (axis for axis in range(3) if axis != vertical)
    right_handed = (a, b, vertical) in ((0, 1, 2), (1, 2, 0), (2, 0, 1))
    return (a, b) if right_handed == (up[vertical] > 0) else (b, a)


def scene_plan(t_n3: np.ndarray, q_n4: np.ndarray, max_points: int = MAX_POINTS) -> ScenePlan:
    """The plan of one scene's training cameras (positions `t_n3`, rotations `q_n4`)."""
    axes = plan_axes(q_n4)
    plan = t_n3[:, list(axes)]
    grid = FIRST_GRID_M
    while len(first := np.unique(np.floor(plan / grid), axis=0, return_index=True)[1]) > max_points:
        grid *= 2
    return ScenePlan(
        plan_axes=axes,
        extent_min=tuple(np.floor(plan.min(axis=0) * 100) / 100),
        extent_max=tuple(np.ceil(plan.max(axis=0) * 100) / 100),
        grid_m=grid,
        points=[(round(x, 2), round(y, 2)) for x, y in plan[np.sort(first)].tolist()],
        frames=len(t_n3),
    )


def build_scene_map(labels: LabelTable, scenes: Sequence[str], max_points: int = MAX_POINTS) -> SceneMap:
    """The map of `scenes` from their training frames in `labels`; ValueError if none has any."""
    plans = {}
    for name in scenes:
        rows = labels.scene == name
        if rows.any():
            plans[name] = scene_plan(labels.t[rows], labels.q[rows], max_points)
    if not plans:
        raise ValueError(f"no training frame of the scenes {', '.join(scenes)}")
    return SceneMap(scenes=plans)


def write_scene_map(bundle_dir: str | Path, scene_map: SceneMap) -> FileSpec:
    """Write ``bundle_dir/scene_map.json`` (compact, mode 0644); returns its FileSpec."""
    path = atomic_write_text(Path(bundle_dir) / SCENE_MAP_NAME, scene_map.model_dump_json() + "\n")
    os.chmod(path, 0o644)
    return file_spec(bundle_dir, SCENE_MAP_NAME)


def load_scene_map(bundle_dir: str | Path, spec: FileSpec | None) -> SceneMap | None:
    """The map a manifest lists (`spec`, checksum verified by ``load_manifest``), None without one."""
    if spec is None:
        return None
    path = Path(bundle_dir) / spec.file
    try:
        return SceneMap.model_validate(json.loads(path.read_text(encoding="utf-8")))
    except (OSError, ValueError, ValidationError) as exc:
        raise BundleError(path, f"invalid scene map: {exc}") from None


def add_scene_map(bundle_dir: str | Path, train_csv: str | Path, overwrite: bool = False) -> Path:
    """Add the map of `train_csv`'s frames (a dataset's ``labels/train.csv``) to an existing bundle:
    write ``scene_map.json``, list it with its sha256 in the manifest, verify; returns its path."""
    bundle_dir = Path(bundle_dir)
    manifest = load_manifest(bundle_dir, verify=True)
    if manifest.scene_map is not None and not overwrite:
        raise BundleError(bundle_dir / manifest.scene_map.file, "the bundle has a scene map; pass overwrite")
    spec = write_scene_map(bundle_dir, build_scene_map(LabelTable.read(train_csv), manifest.scenes))
    os.chmod(write_manifest(bundle_dir, manifest.model_copy(update={"scene_map": spec})), 0o644)
    load_manifest(bundle_dir, verify=True)
    return bundle_dir / spec.file
