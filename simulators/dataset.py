"""Labelled point-cloud sets from the simulated cell, in the `cdrgp-boxes-v1` format of
docs/PERCEPTION_CONTRACTS.md: world → camera-twin capture (noise on) → base-frame cloud →
pick-area crop → one point per occupied 0.005 m voxel, labelled by majority.

The camera, its hand-eye pose and the pick area come in a `CaptureRig`, which cell.wiring
builds from a system file (simulators never import cell). A `Realism` (simulators/realism.py)
makes the worlds harder; the world carries it, so render_scene's capture adds the sensor
artefacts too, and static structure (the background) is labelled background.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Callable, Iterable, Literal

import numpy as np
from scipy.spatial.transform import Rotation

from hal.specs import CameraSpec
from perception.baseline import group_means, crop_to_box, voxel_downsample
from perception.dataset import (BACKGROUND_CLASS, BACKGROUND_INSTANCE, BOXES_KIND, CLASSES, FORMAT,
                                OPEN_KIND, UNSEEN_LABEL, open_scenario, save_meta, save_scene,
                                scene_path)
from perception.deproject import camera_to_base, depth_to_points_cam, drop_veils
from simulators.camera_twin import BACKGROUND_LABEL, SimCamera
from simulators.context import SimContext
from simulators.realism import Realism
from simulators.scenarios import SCENARIOS, make_boxes_world, make_world
from simulators.world import World

# Viewpoint augmentation (camera_pose_jitter): the camera moves by up to this much per
# scene and the cloud is deprojected with the moved pose, so it stays metrically true.
JITTER_ROTATION_RAD = math.radians(2.0)
JITTER_TRANSLATION_M = 0.02
_JITTER_STREAM = 1000  # random stream of the jitter, apart from the worlds' (0..6)

DatasetKind = Literal["boxes", "open"] | int


@dataclass(frozen=True)
class CaptureRig:
    """What a system file fixes about a capture: camera model, hand-eye pose, pick area
    and the perception voxel pitch."""

    camera: CameraSpec
    T_base_cam: np.ndarray  # 4×4
    pick_min_m: np.ndarray  # (3,)
    pick_max_m: np.ndarray  # (3,)
    voxel_size_m: float


def kind_name(kind: DatasetKind) -> str:
    """meta.json's name of a set kind: "boxes" (training), "open" (the scenarios mixed) or
    "scenario<N>" for N in 1–6."""
    if kind in (BOXES_KIND, OPEN_KIND):
        return kind
    if isinstance(kind, int) and not isinstance(kind, bool) and kind in SCENARIOS:
        return f"scenario{kind}"
    raise ValueError(f"dataset kind must be {BOXES_KIND!r}, {OPEN_KIND!r} or a scenario in "
                     f"{sorted(SCENARIOS)}, got {kind!r}")


def world_of(kind: DatasetKind, seed: int, realism: Realism = Realism.OFF,
             split: str = "eval") -> World:
    """The world of a set kind; `split`: the object library's (realism `library`). An
    "open" world is that of scenario open_scenario(seed), realism on: the kind stands for
    the randomized scenes, and meta.json has no key for the realism."""
    name = kind_name(kind)
    if name == BOXES_KIND:
        return make_boxes_world(seed, realism)
    if name == OPEN_KIND:
        if realism != Realism.ON:
            raise ValueError(f"kind {OPEN_KIND!r} is the randomized scenes with every realism "
                             f"effect on; got realism {realism} (pass --realism on)")
        return make_world(open_scenario(seed), seed, realism, split)
    return make_world(kind, seed, realism, split)


def jittered_pose(T_base_cam: np.ndarray, seed: int) -> np.ndarray:
    """T_base_cam turned about a random axis by up to JITTER_ROTATION_RAD (about its own
    centre) and shifted by up to JITTER_TRANSLATION_M, seeded by the world seed."""
    rng = np.random.default_rng([seed, _JITTER_STREAM])
    axis, shift = rng.normal(size=3), rng.normal(size=3)
    T = np.array(T_base_cam, dtype=float)
    turn = Rotation.from_rotvec(rng.uniform(0.0, JITTER_ROTATION_RAD) * axis / np.linalg.norm(axis))
    T[:3, :3] = turn.as_matrix() @ T[:3, :3]
    T[:3, 3] += rng.uniform(0.0, JITTER_TRANSLATION_M) * shift / np.linalg.norm(shift)
    return T


def _class_of_object(world: World) -> dict[int, int]:
    """Semantic class of each object id: its kind's CLASSES index if seen, else UNSEEN_LABEL."""
    classes = {}
    for obj in world.objects:
        if obj.seen and obj.kind not in CLASSES:
            raise ValueError(f"seen kind {obj.kind!r} has no class in perception.dataset.CLASSES")
        classes[obj.obj_id] = CLASSES.index(obj.kind) if obj.seen else UNSEEN_LABEL
    return classes


def render_scene(world: World, rig: CaptureRig, seed: int,
                 T_base_cam: np.ndarray | None = None, veil_angle_deg: float = 0.0,
                 veil_min_jump_m: float = 0.0) -> dict[str, np.ndarray]:
    """One scene's arrays (contract format) from a capture of `world` with noise seeded by
    `seed` (and the sensor artefacts when world.realism has them on); `T_base_cam`
    overrides the rig's pose (jitter); with `veil_angle_deg` > 0 the veil pixels carry no
    point (perception.deproject.drop_veils, as the cell's deprojection drops them).

    A voxel's instance is the object id most of its points hit (ties go to the lower id,
    background first); its semantic class is that instance's class, so the two never disagree."""
    T = rig.T_base_cam if T_base_cam is None else T_base_cam
    if not rig.camera.has_color:
        raise ValueError(f"camera {rig.camera.model} has no colour; the dataset format needs rgb")
    # A fresh twin per scene: its noise is seeded by (seed, capture number), so a scene
    # depends on its world seed only, not on its place in a set.
    with SimCamera(rig.camera, T, {}, SimContext(world, seed=seed)) as camera:
        frame, labels = camera.capture_with_labels()
    K = frame.intrinsics.K
    p_cam, pixel = depth_to_points_cam(
        drop_veils(frame.depth_m, K, veil_angle_deg, veil_min_jump_m), K)
    p_base = camera_to_base(p_cam, T[:3, :3], T[:3, 3])
    crop = crop_to_box(p_base, rig.pick_min_m, rig.pick_max_m)
    if len(crop) == 0:
        raise ValueError(f"world seed {seed}: no point of the capture lies in the pick area")
    pixel = pixel[crop]
    xyz, voxel, _ = voxel_downsample(p_base[crop], rig.voxel_size_m)
    rgb = group_means(voxel, frame.color.reshape(-1, 3)[pixel].astype(np.float64))

    obj_class = _class_of_object(world)
    n_labels = max(obj_class, default=-1) + 2  # labels -1..max id, shifted to 0..
    point_label = labels.reshape(-1)[pixel].astype(np.int64) - BACKGROUND_LABEL
    votes = np.bincount(voxel * n_labels + point_label, minlength=len(xyz) * n_labels)
    instance = votes.reshape(len(xyz), n_labels).argmax(axis=1) + BACKGROUND_LABEL
    class_lut = np.full(n_labels, BACKGROUND_CLASS, dtype=np.int16)
    for obj_id, cls in obj_class.items():
        class_lut[obj_id - BACKGROUND_LABEL] = cls
    normal = np.asarray(world.table_normal, dtype=np.float64)
    return {
        "xyz": xyz.astype(np.float32),
        "rgb": np.rint(rgb).astype(np.uint8),
        "semantic": class_lut[instance - BACKGROUND_LABEL],
        "instance": np.where(instance == BACKGROUND_LABEL, BACKGROUND_INSTANCE, instance).astype(np.int32),
        "table_normal": normal,
        "table_offset": np.array(normal @ world.table_point, dtype=np.float64),
        "seed": np.array(seed, dtype=np.int64),
        "scenario": np.array(world.scenario, dtype=np.int64),
    }


def set_scene(rig: CaptureRig, kind: DatasetKind, camera_pose_jitter: bool, realism: Realism,
              world_seed: int) -> dict[str, np.ndarray]:
    """The scene of world seed `world_seed` in a generated set (a task of generate_dataset:
    module-level, so that worker processes can run it)."""
    world = world_of(kind, world_seed, realism, split="train")
    pose = jittered_pose(rig.T_base_cam, world_seed) if camera_pose_jitter else None
    return render_scene(world, rig, world_seed, pose)


def generate_dataset(rig: CaptureRig, system: str, kind: DatasetKind, n_scenes: int, seed: int,
                     out_dir: str | Path, camera_pose_jitter: bool = False,
                     realism: Realism = Realism.OFF,
                     map_scenes: Callable[[Callable, list[int]], Iterable[dict]] = map) -> Path:
    """Write a cdrgp-boxes-v1 set of `n_scenes` scenes to `out_dir` (created; refused
    when it already holds a set) and return it. Scene i is world seed `seed + i` of
    `kind` ("boxes" or scenario 1–6) with the effects of `realism` (library objects from
    the library's "train" split: the "eval" one is held out), seen by the system's
    camera twin. `map_scenes(fn, seeds)` yields fn(seed) for each seed in turn (default
    the builtin map; the CLI passes cell.fanout.map_ordered: worker processes or Ray, and
    a progress bar); the scenes are written here, as they come. meta.json is written
    last; `system` names the system file the rig came from (recorded in meta.json; the
    realism is not: the format's meta keys are fixed)."""
    if n_scenes < 1:
        raise ValueError(f"n_scenes must be >= 1, got {n_scenes}")
    name = kind_name(kind)  # refuses a bad kind before anything is written
    out = Path(out_dir)
    if out.exists() and (any(out.glob("scene_*.npz")) or (out / "meta.json").exists()):
        raise FileExistsError(f"{out} already holds a dataset; choose an empty folder")
    out.mkdir(parents=True, exist_ok=True)
    seeds = [seed + i for i in range(n_scenes)]
    scenes = map_scenes(partial(set_scene, rig, kind, camera_pose_jitter, realism), seeds)
    for i, scene in enumerate(scenes):
        save_scene(scene_path(out, i), scene)
    save_meta(out, {
        "format": FORMAT, "camera": rig.camera.model, "system": str(system),
        "voxel_size_m": rig.voxel_size_m, "classes": list(CLASSES),
        "kind": name,
        "seeds": seeds, "n_scenes": n_scenes, "camera_pose_jitter": camera_pose_jitter,
    })
    return out
