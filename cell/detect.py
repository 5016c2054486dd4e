"""`cell detect`: the cell's perception and grasp choice on recorded frames, with no arm or
gripper connected.

Frames come from any recording `hal.cameras.recording.read_recording` reads (a `cell
record` folder, a hand-made `cdrgp-frames-v1` folder, a RealSense `.db3`), posed by the
system file's `T_base_cam`. Per frame it writes into `--out`:

    frame_NNNNNN_instances.png   16-bit labels aligned with the depth image (0: none, k: instance k)
    frame_NNNNNN_overlay.png     the colour image (or shaded depth) with instances, SC, the grasp
    frame_NNNNNN_top.png         top view of the pick area (as `cell run` draws per cycle)
    detections.jsonl             one JSON object per frame (`detect_frame`)

Instance ids count from 1 in SC order (the label value of its pixels). The grasp is
the one the cell would take: the grasp planner's ranking on the whole observed scene
(as `cell run` plans it), first candidate whose pre-grasp and grasp poses pass IK and
the safety limits from the robot's home.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from cell.config import SystemConfig
from cell.controller import pregrasp_pose
from cell.report import PALETTE, jaw_marks, top_view_png
from cell.viz import VizTarget, recording
from cell.wiring import (T_base_cam_of, build_detector, gripper_geometry_of, pick_area_of,
                         workspace_of)
from hal import registry
from hal.base import Frame
from hal.cameras.recording import read_recording
from motion.errors import MotionError
from motion.ik import solve_ik
from motion.robot import RobotModel, robot_spec_from_dict
from motion.safety import SafetyLimits
from perception.deproject import frame_to_cloud
from perception.errors import PerceptionError
from perception.grasp_planner import GraspPlan, observed_scene, plan_grasps
from perception.scoring import grasp_order, nothing_to_grasp
from perception.types import GraspCandidate, Instance, PerceptionParams, PointCloud


def parse_index(text: str | None) -> tuple[int, int | None]:
    """`--index I` or `--index I-J` (inclusive) as (first, last); None: every frame.
    ValueError with the reason."""
    if text is None:
        return 0, None
    first, sep, last = text.partition("-")
    try:
        lo = int(first)
        hi = int(last) if sep else lo
    except ValueError:
        raise ValueError(f"--index takes I or I-J (frame numbers from 0), got {text!r}") from None
    if lo < 0 or hi < lo:
        raise ValueError(f"--index {text!r}: need 0 <= I <= J")
    return lo, hi


@dataclasses.dataclass
class Detection:
    """One frame's result: its JSON row, the base-frame cloud, the instances (ids from 1),
    the grasp plan (None: nothing scored above C_θ) and choice, H×W uint16 labels."""

    row: dict
    cloud: PointCloud
    instances: list[Instance]
    plan: GraspPlan | None
    grasp: GraspCandidate | None
    labels: np.ndarray


class FrameDetector:
    """Perception → grasp planning → reachability for one system, frame by frame."""

    def __init__(self, cfg: SystemConfig, params: PerceptionParams, method: str | None = None,
                 checkpoint: str | None = None) -> None:
        self.cfg, self.params = cfg, params
        self.method = method or cfg.system.perception.method
        self.detector = build_detector(cfg, self.method, checkpoint, params=params)
        self.T_base_cam = T_base_cam_of(cfg)
        self.area = pick_area_of(cfg)
        gripper_cls = registry.driver_class("gripper", cfg.system.gripper.driver)
        self.geometry = gripper_geometry_of(cfg, gripper_cls.PRESHAPE)
        self.model = RobotModel(robot_spec_from_dict(cfg.robot.model_dump()))
        self.safety = SafetyLimits(self.model, workspace_of(cfg))

    def detect_frame(self, frame: Frame) -> Detection:
        k = frame.intrinsics
        t0 = time.perf_counter()
        cloud = frame_to_cloud(frame.depth_m, frame.K, self.T_base_cam, frame.color,
                               size_px=(k.width_px, k.height_px),
                               veil_angle_deg=self.params.veil_angle_deg,
                               veil_min_jump_m=self.params.veil_min_jump_m)
        t1 = time.perf_counter()
        found = self.detector.detect(cloud, self.area.min_m, self.area.max_m)
        # ids from 1 (SC order): the label of the instance's pixels
        instances = [dataclasses.replace(inst, instance_id=n + 1) for n, inst in enumerate(found)]
        t2 = time.perf_counter()
        grasp, why_not, plan = self._choose(cloud, found, instances)
        t3 = time.perf_counter()
        labels = np.zeros(frame.depth_m.shape, dtype=np.uint16)
        for inst in instances:
            labels.flat[cloud.pixel_index[inst.point_idx]] = inst.instance_id
        row = {
            "stamp_s": frame.stamp_s, "method": self.method,
            "timings_ms": {"deproject": round((t1 - t0) * 1e3, 1),
                           **{s: round(v, 1) for s, v in
                              getattr(self.detector, "last_timings_ms", {}).items() if s != "total"},
                           "grasp": round((t3 - t2) * 1e3, 1), "total": round((t3 - t0) * 1e3, 1)},
            "instances": [{"id": i.instance_id, "center_m": np.round(i.center_base, 4).tolist(),
                           "sc": round(float(i.score), 4), "s_f": round(float(i.s_f), 4),
                           "h_m": round(float(i.h_m), 4), "n_points": int(i.n_points),
                           "cut_by_side": bool(i.cut_by_side)}
                          for i in instances],
            "grasp": None if grasp is None else _grasp_json(grasp),
        }
        if grasp is None:
            row["no_grasp"] = why_not
        if plan is not None:
            row["rejected"] = plan.rejected()
        return Detection(row, cloud, instances, plan, grasp, labels)

    def _choose(self, cloud, found: list[Instance], instances: list[Instance]
                ) -> tuple[GraspCandidate | None, str, GraspPlan | None]:
        """The cell's choice (cell.controller `_select`): SC ≥ C_θ, planned on the whole
        scene, first candidate IK and the safety limits accept. `found`: the detector's
        instances, `instances`: the same renumbered from 1."""
        c_theta = self.cfg.system.perception.c_theta
        ranked = grasp_order(instances, c_theta)
        if not ranked:
            return None, nothing_to_grasp(instances, c_theta), None
        scene = observed_scene(self.detector, cloud.p_base, found, self.area.min_m, self.area.max_m,
                               self.params.voxel_size_m)
        # labelled with the detector's ids (from 0): renumbered as the instances are
        scene = dataclasses.replace(scene, label=np.where(scene.label >= 0, scene.label + 1, -1))
        plan = plan_grasps(scene, ranked, self.detector.table_plane(), self.geometry, self.params,
                           stop_at_first=False)
        refused = []
        for grasp in plan.choices:
            problem = self._unreachable(grasp)
            if problem is None:
                return grasp, "", plan
            refused.append(f"instance {grasp.instance_id}: {problem}")
        if not plan.choices:
            return None, (f"none of the {len(ranked)} instance(s) with SC >= C_theta={c_theta} "
                          f"has a feasible grasp (see `rejected`)"), plan
        return None, (f"every feasible grasp is out of the arm's reach: {refused[0]}"
                      + (f" (and {len(refused) - 1} more)" if len(refused) > 1 else "")), plan

    def _unreachable(self, grasp: GraspCandidate) -> str | None:
        """Why the arm could not take `grasp` from home (None: it could): the pre-grasp
        above the object and the grasp itself, as the cell plans its approach."""
        T_pre = pregrasp_pose(grasp, self.cfg.system.motion.approach_height_m)
        for T in (T_pre, grasp.T_base_tcp):
            problem = self.safety.check_pose(T)
            if problem:
                return problem
        try:
            q_pre = solve_ik(self.model, T_pre, self.model.spec.home_rad)
            solve_ik(self.model, grasp.T_base_tcp, q_pre)
        except MotionError as exc:
            return str(exc)
        return None


def _grasp_json(g: GraspCandidate) -> dict:
    return {"instance": g.instance_id, "tcp_m": np.round(g.T_base_tcp[:3, 3], 4).tolist(),
            "yaw_rad": round(float(g.yaw_rad), 4), "width_m": round(float(g.width_m), 4),
            "quality": round(float(g.quality), 4),
            "preshape_width_m": None if g.preshape_width_m is None else round(g.preshape_width_m, 4)}


def _project(p_base: np.ndarray, T_base_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Base-frame points (N, 3) → pixel (u, v) (N, 2) through the pinhole model."""
    T_cam_base = np.linalg.inv(T_base_cam)
    p_cam = np.atleast_2d(p_base) @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]
    z = np.maximum(p_cam[:, 2], 1e-6)
    return np.stack([K[0, 0] * p_cam[:, 0] / z + K[0, 2], K[1, 1] * p_cam[:, 1] / z + K[1, 2]], 1)


def overlay_png(path: Path, frame: Frame, labels: np.ndarray, instances: list[Instance],
                grasp: GraspCandidate | None, T_base_cam: np.ndarray) -> None:
    """The colour image (shaded depth without colour) with each instance tinted in its
    colour and labelled with its id and SC, the chosen grasp's jaws in white."""
    if frame.color is not None:
        img = np.asarray(frame.color, dtype=float).copy()
    else:
        d = np.nan_to_num(frame.depth_m.astype(float))
        valid = d > 0
        lo, hi = (np.percentile(d[valid], [2, 98]) if valid.any() else (0.0, 1.0))
        grey = np.where(valid, 230 - 180 * np.clip((d - lo) / max(hi - lo, 1e-6), 0, 1), 0)
        img = np.repeat(grey[..., None], 3, axis=2)
    for inst in instances:
        mask = labels == inst.instance_id
        img[mask] = 0.45 * img[mask] + 0.55 * np.asarray(PALETTE[(inst.instance_id - 1) % len(PALETTE)])
    im = Image.fromarray(img.clip(0, 255).astype(np.uint8))
    draw = ImageDraw.Draw(im)
    for inst in instances:
        v, u = np.nonzero(labels == inst.instance_id)
        if len(u):
            draw.text((float(np.median(u)), float(np.median(v))), f"{inst.instance_id}:{inst.score:.2f}",
                      fill=(255, 255, 255), stroke_width=2, stroke_fill=(0, 0, 0))
    if grasp is not None:
        for ends in jaw_marks(grasp):
            a, b = _project(ends, T_base_cam, frame.K)
            draw.line([tuple(a), tuple(b)], fill=(255, 255, 255), width=4)
    im.save(path)


def detect_recording(cfg: SystemConfig, frames_path: Path, out: Path, params: PerceptionParams,
                     index: tuple[int, int | None] = (0, None), method: str | None = None,
                     checkpoint: str | None = None,
                     on_frame: Callable[[int, Frame, FrameDetector, Detection], None] | None = None,
                     ) -> Iterator[dict]:
    """Run `FrameDetector` on frames index[0]..index[1] of the recording (all when
    index[1] is None), writing the files above; yields each frame's JSON row. A frame that
    perception refuses (no table found, a bad depth image) gets a row with `error` and
    the next frame goes on. Raises ValueError when the range lies past the recording's end.
    `on_frame` sees each frame perception accepted (cell.viz)."""
    first, last = index
    fd = FrameDetector(cfg, params, method, checkpoint)
    out.mkdir(parents=True, exist_ok=True)
    frames = read_recording(frames_path, fd.T_base_cam)
    n_seen = 0
    try:
        with open(out / "detections.jsonl", "w", encoding="utf-8") as jsonl:
            for i, frame in enumerate(frames):
                n_seen = i + 1
                if i < first:
                    continue
                if last is not None and i > last:
                    break
                row = {"frame": i}
                stem = out / f"frame_{i:06d}"
                try:
                    d = fd.detect_frame(frame)
                except PerceptionError as exc:
                    row["error"] = f"{type(exc).__name__}: {exc}"
                else:
                    row.update(d.row)
                    Image.fromarray(d.labels).save(f"{stem}_instances.png")
                    overlay_png(Path(f"{stem}_overlay.png"), frame, d.labels, d.instances, d.grasp,
                                fd.T_base_cam)
                    top_view_png(Path(f"{stem}_top.png"), d.cloud.p_base, d.instances,
                                 None if d.grasp is None else d.grasp.instance_id, d.grasp,
                                 fd.area.min_m, fd.area.max_m,
                                 f"frame {i}: {len(d.instances)} instance(s)")
                    if on_frame is not None:
                        on_frame(i, frame, fd, d)
                jsonl.write(json.dumps(row) + "\n")
                jsonl.flush()
                yield row
    finally:
        frames.close()
    if n_seen <= first:
        raise ValueError(f"{frames_path} holds {n_seen} frame(s); --index starts at {first}")


def summary_line(row: dict) -> str:
    """One human line per frame."""
    if "error" in row:
        return f"frame {row['frame']}: {row['error']}"
    ok = [i for i in row["instances"] if i["sc"] >= 0]
    g = row["grasp"]
    chosen = (f"grasp instance {g['instance']} at {g['tcp_m']} yaw {g['yaw_rad']:+.2f} rad"
              if g else f"no grasp: {row['no_grasp']}")
    return (f"frame {row['frame']}: {len(row['instances'])} instance(s) ({len(ok)} with SC >= 0), "
            f"{row['timings_ms']['total']:.0f} ms; {chosen}")


def run_detect(cfg: SystemConfig, args, params: PerceptionParams,
               echo: Callable[[str], None], viz: VizTarget | None = None) -> int:
    """Frames → files and lines (and a Rerun recording to `viz`); the number of frames
    perception refused."""
    failed = 0
    with recording(viz, f"detect {Path(args.frames).name}", timeline="frame") as rec:
        for row in detect_recording(cfg, Path(args.frames), Path(args.out), params,
                                    parse_index(args.index), args.method, args.checkpoint,
                                    on_frame=None if rec is None else rec.on_frame):
            failed += "error" in row
            echo(json.dumps(row) if args.json else summary_line(row))
    return failed
