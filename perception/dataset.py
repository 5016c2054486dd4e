"""The `cdrgp-boxes-v1` dataset on disk (docs/PERCEPTION_CONTRACTS.md): classes, reading,
writing and validation. Pure numpy, so training and evaluation need no simulators import.

A set is a folder with meta.json and scene_00000.npz, ...; meta.json is written last, so a
folder without it is an incomplete set and is refused.
"""

from __future__ import annotations

import json
import re
import zipfile
from itertools import combinations
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from perception.errors import PerceptionError

FORMAT = "cdrgp-boxes-v1"
# 0 = background (table, static structure), then the seen block kinds in
# simulators.shapes.SEEN_BLOCK_SIZES_M order (tests/test_dataset.py keeps the two in step).
CLASSES: tuple[str, ...] = ("background", "block_25x25x25", "block_50x25x25", "block_75x25x25",
                            "block_50x50x25", "block_50x25x50")
BACKGROUND_CLASS = 0
# The semantic outputs of a class-agnostic network (training's `data.class_agnostic`): every
# labelled object, seen or unseen, is "object".
AGNOSTIC_CLASSES: tuple[str, ...] = ("background", "object")


def class_sizes_m(classes: tuple[str, ...] = CLASSES) -> np.ndarray:
    """(S, 3) dimensions in metres of the seen block classes, read from their names
    ("block_<x>x<y>x<z>" in mm; the background and other names carry none)."""
    sizes = []
    for name in classes:
        kind, _, dims = name.partition("_")
        if kind == "block" and dims:
            sizes.append([float(d) / 1000.0 for d in dims.split("x")])
    return np.array(sizes, dtype=float).reshape(-1, 3)


UNSEEN_LABEL = 255  # semantic label of objects of no training class (evaluation sets)
BACKGROUND_INSTANCE = -1
META_FILE = "meta.json"
BOXES_KIND = "boxes"
# An "open" set mixes the scenarios: each scene's is drawn from its world seed (open_scenario).
OPEN_KIND = "open"
# simulators.scenarios.SCENARIOS' numbers (tests/test_open_model.py keeps the two in step).
OPEN_SCENARIOS: tuple[int, ...] = (1, 2, 3, 4, 5, 6)
# Random stream of the draw, apart from the worlds' (seed, 0..6), the camera jitter's
# (seed, 1000) and the realism effects' (seed, scenario, 7100, effect).
_OPEN_STREAM = 7200

# name -> (dtype, shape); None stands for the scene's number of points N.
SCENE_ARRAYS: dict[str, tuple[np.dtype, tuple[int | None, ...]]] = {
    "xyz": (np.dtype(np.float32), (None, 3)),
    "rgb": (np.dtype(np.uint8), (None, 3)),
    "semantic": (np.dtype(np.int16), (None,)),
    "instance": (np.dtype(np.int32), (None,)),
    "table_normal": (np.dtype(np.float64), (3,)),
    "table_offset": (np.dtype(np.float64), ()),
    "seed": (np.dtype(np.int64), ()),
    "scenario": (np.dtype(np.int64), ()),
}
# key -> (accepted JSON types, their name in errors)
_META_REQUIRED: dict[str, tuple[tuple[type, ...], str]] = {
    "format": ((str,), "a string"), "camera": ((str,), "a string"), "system": ((str,), "a string"),
    "voxel_size_m": ((int, float), "a number"), "classes": ((list,), "a list"),
    "kind": ((str,), "a string"), "seeds": ((list,), "a list"), "n_scenes": ((int,), "an integer"),
}
_META_OPTIONAL = {"camera_pose_jitter": ((bool,), "true or false")}
_KIND_RE = re.compile(r"boxes|open|scenario([1-9][0-9]*)")


class DatasetError(PerceptionError):
    """A dataset folder or file does not hold the cdrgp-boxes-v1 format, or sets overlap."""


def scene_path(directory: str | Path, index: int) -> Path:
    return Path(directory) / f"scene_{index:05d}.npz"


def open_scenario(seed: int) -> int:
    """The scenario of world seed `seed` in an "open" set: uniform over OPEN_SCENARIOS,
    drawn from the generator seeded (seed, 7200), so a scene depends on its seed only."""
    return OPEN_SCENARIOS[int(np.random.default_rng([seed, _OPEN_STREAM])
                              .integers(len(OPEN_SCENARIOS)))]


def scenario_of(kind: str, seed: int) -> int:
    """The `scenario` value of the scene of world seed `seed` in a set of `kind`: 0 for
    "boxes", N for "scenarioN", open_scenario(seed) for "open"."""
    m = _KIND_RE.fullmatch(kind) if isinstance(kind, str) else None
    if m is None:
        raise DatasetError(f"kind must be 'boxes', 'open' or 'scenario<N>', got {kind!r}")
    if kind == OPEN_KIND:
        return open_scenario(seed)
    return int(m.group(1)) if m.group(1) else 0


# ---------------------------------------------------------------- validation
def validate_meta(meta: Any, where: str = "meta.json") -> None:
    """Raise DatasetError naming the first problem of a meta.json document."""
    if not isinstance(meta, dict):
        raise DatasetError(f"{where}: expected a JSON object, found {type(meta).__name__}")
    if meta.get("format") != FORMAT:
        raise DatasetError(f"{where}: unknown format {meta.get('format')!r}; "
                           f"this reader knows {FORMAT!r}")
    missing = sorted(set(_META_REQUIRED) - set(meta))
    if missing:
        raise DatasetError(f"{where}: missing key(s) {', '.join(missing)}")
    unknown = sorted(set(meta) - set(_META_REQUIRED) - set(_META_OPTIONAL))
    if unknown:
        raise DatasetError(f"{where}: unknown key(s) {', '.join(unknown)}")
    for key, (types, name) in {**_META_REQUIRED, **_META_OPTIONAL}.items():
        value = meta.get(key)
        # bool is an int in Python; it is only valid where a bool is asked for.
        wrong_bool = isinstance(value, bool) and bool not in types
        if key in meta and (not isinstance(value, types) or wrong_bool):
            raise DatasetError(f"{where}: {key} must be {name}, found {value!r}")
    if not meta["voxel_size_m"] > 0:
        raise DatasetError(f"{where}: voxel_size_m must be > 0, found {meta['voxel_size_m']!r}")
    if meta["classes"] != list(CLASSES):
        raise DatasetError(f"{where}: classes {meta['classes']} differ from this build's "
                           f"{list(CLASSES)}")
    try:
        scenario_of(meta["kind"], 0)  # the kind's check; the seed does not matter here
    except DatasetError as exc:
        raise DatasetError(f"{where}: {exc}") from None
    seeds = meta["seeds"]
    if not all(isinstance(s, int) and not isinstance(s, bool) for s in seeds):
        raise DatasetError(f"{where}: seeds must be integers")
    if len(seeds) != meta["n_scenes"] or len(set(seeds)) != len(seeds):
        raise DatasetError(f"{where}: need n_scenes = {meta['n_scenes']} distinct seeds, "
                           f"found {len(seeds)} ({len(set(seeds))} distinct)")


def validate_scene(scene: Mapping[str, np.ndarray], where: str = "scene") -> None:
    """Raise DatasetError naming the first problem of one scene's arrays: keys, dtypes,
    shapes, label ranges, and background/instance/semantic consistency."""
    missing = sorted(set(SCENE_ARRAYS) - set(scene))
    if missing:
        raise DatasetError(f"{where}: missing array(s) {', '.join(missing)}")
    unknown = sorted(set(scene) - set(SCENE_ARRAYS))
    if unknown:
        raise DatasetError(f"{where}: unknown array(s) {', '.join(unknown)}")
    n = len(scene["xyz"]) if np.ndim(scene["xyz"]) else -1
    for name, (dtype, shape) in SCENE_ARRAYS.items():
        arr = scene[name]
        expected = tuple(n if d is None else d for d in shape)
        if not isinstance(arr, np.ndarray):
            raise DatasetError(f"{where}: {name} must be {dtype} of shape {expected}, "
                               f"found {type(arr).__name__} (not an array)")
        if arr.dtype != dtype or arr.shape != expected:
            found = f"{arr.dtype} {arr.shape}"
            raise DatasetError(f"{where}: {name} must be {dtype} of shape {expected}, found {found}")
    if not np.isfinite(scene["xyz"]).all():
        raise DatasetError(f"{where}: xyz holds NaN/inf")
    if abs(np.linalg.norm(scene["table_normal"]) - 1.0) > 1e-6:
        raise DatasetError(f"{where}: table_normal is not a unit vector: {scene['table_normal']}")
    sem, inst = scene["semantic"], scene["instance"]
    valid_sem = ((sem >= 0) & (sem < len(CLASSES))) | (sem == UNSEEN_LABEL)
    if not valid_sem.all():
        raise DatasetError(f"{where}: semantic labels {np.unique(sem[~valid_sem]).tolist()} are "
                           f"neither 0..{len(CLASSES) - 1} nor UNSEEN_LABEL {UNSEEN_LABEL}")
    if inst.size and inst.min() < BACKGROUND_INSTANCE:
        raise DatasetError(f"{where}: instance ids below {BACKGROUND_INSTANCE}")
    if np.any((inst == BACKGROUND_INSTANCE) != (sem == BACKGROUND_CLASS)):
        raise DatasetError(f"{where}: background points (semantic {BACKGROUND_CLASS}) and points of "
                           f"instance {BACKGROUND_INSTANCE} differ")
    pairs = np.unique(np.stack([inst, sem.astype(np.int32)], axis=1), axis=0)
    if len(pairs) != len(np.unique(inst)):
        raise DatasetError(f"{where}: an instance carries more than one semantic class")


# ---------------------------------------------------------------- reading and writing
def load_meta(directory: str | Path) -> dict:
    """meta.json of a set, validated."""
    path = Path(directory) / META_FILE
    if not path.is_file():
        raise DatasetError(f"{path}: not found (not a dataset folder, or its generation did not finish)")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: not valid JSON ({exc})") from None
    validate_meta(meta, str(path))
    return meta


def load_scene(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of one scene file, validated."""
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: scene file not found")
    try:
        with np.load(path, allow_pickle=False) as npz:
            scene = {k: npz[k] for k in npz.files}
    except (OSError, ValueError) as exc:
        raise DatasetError(f"{path}: not a readable .npz file ({exc})") from None
    validate_scene(scene, str(path))
    return scene


def iter_scenes(directory: str | Path) -> Iterator[dict[str, np.ndarray]]:
    """The scenes of a set in order, each checked against the seed and kind in meta.json."""
    meta = load_meta(directory)
    for i, seed in enumerate(meta["seeds"]):
        path = scene_path(directory, i)
        scene = load_scene(path)
        if int(scene["seed"]) != seed or int(scene["scenario"]) != scenario_of(meta["kind"], seed):
            raise DatasetError(f"{path}: seed {int(scene['seed'])}, scenario {int(scene['scenario'])} "
                               f"but meta.json says seed {seed}, kind {meta['kind']!r}")
        yield scene


def save_scene(path: str | Path, scene: Mapping[str, np.ndarray]) -> None:
    """Validate and write one scene file: an npz (np.load reads it) whose bytes depend on
    the arrays only; np.savez stamps each member with the time of writing, so a set
    generated twice would differ."""
    validate_scene(scene, str(path))
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for name, value in scene.items():
            member = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            member.compress_type = zipfile.ZIP_DEFLATED
            with z.open(member, "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=False)


def save_meta(directory: str | Path, meta: dict) -> None:
    """Validate and write meta.json (last, once every scene file is written)."""
    path = Path(directory) / META_FILE
    validate_meta(meta, str(path))
    path.write_text(json.dumps(meta, indent=1) + "\n")


def check_disjoint_seeds(*directories: str | Path) -> None:
    """Raise DatasetError when two sets hold the same world: the same kind and world seed
    (a boxes world and a scenario world of one seed are different scenes; an open set's
    scene is the world of its drawn scenario)."""
    def world(kind: str, seed: int) -> tuple[str, int]:
        return (f"scenario{open_scenario(seed)}" if kind == OPEN_KIND else kind), seed

    worlds = {}
    for d in directories:
        meta = load_meta(d)
        worlds[Path(d)] = {world(meta["kind"], seed) for seed in meta["seeds"]}
    for (a, wa), (b, wb) in combinations(worlds.items(), 2):
        shared = sorted(wa & wb)
        if shared:
            listed = ", ".join(f"{kind} seed {seed}" for kind, seed in shared[:5])
            more = f" and {len(shared) - 5} more" if len(shared) > 5 else ""
            raise DatasetError(f"{a} and {b} share {len(shared)} world(s): {listed}{more}; "
                               f"generate them with non-overlapping --seed ranges")
