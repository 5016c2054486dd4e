"""Depth-camera twin: raycasts the simulated world through the real camera's pinhole
model and hand-eye pose, then applies that camera's depth-noise model.

Depth is z in the camera frame (each ray's direction has unit camera-frame z, so the hit
parameter is the depth). Per-capture noise is seeded from (sim.seed, capture number), so
a run is reproducible capture by capture.

The arm (SimContext.arm_model at arm_q_rad, set by the arm twin) is rendered too: its link
and gripper capsules (RobotModel.capsule_arrays) as meshes in a small second raycasting
scene, cast only for the pixels its silhouette can cover; the nearer hit wins, and arm
pixels get ARM_LABEL. The world's noise is drawn exactly as without an arm, so a frame
in which the arm is out of the image is the frame of an arm-less capture; the arm's
pixels and their neighbours are noised from a second stream (sim.seed, capture number,
1). A capture does not advance the simulated clock: the cell controller accounts the
camera's capture_time_s (it may capture while the arm moves, whose twin owns the clock).

Realism (simulators/realism.py): an object or the table with a `surface` is painted with
its colour function at each ray's hit point (object frame); when the world's realism has
`sensor` on (`world.realism.sensor`, set by make_world), the camera's `artefacts` (its file's
`artefacts:` section) are added from a third stream (sim.seed, capture number, 2): flying
pixels before the noise model, lost returns (occlusion shadow, speckle, dark and
glossy surfaces) after it. The arm is drawn without them.
"""

from __future__ import annotations

import dataclasses
import threading
from dataclasses import dataclass

import numpy as np
import open3d as o3d
from scipy import ndimage

from hal.base import Camera, Frame
from hal.errors import DeviceTimeout
from hal.options import Text, TwinOptions, parse_options
from hal.registry import register
from hal.specs import CameraSpec, DepthNoise
from simulators import realism
from simulators.context import SimContext
from simulators.realism import Surface
from simulators.world import SimObject

BACKGROUND_LABEL = -1  # static structure or no hit
ARM_LABEL = -2  # the robot arm or its gripper
# Painted cobot links (light grey-white) and an anodised gripper (dark grey), RGB 0..255.
_ARM_RGB = (214, 217, 220)
_GRIPPER_RGB = (72, 74, 78)
_CAPSULE_SEGMENTS = 16  # mesh vertices around a capsule
_CAPSULE_RINGS = 4  # rings per hemispherical cap, the equator included
_LIGHT_DIR_BASE = np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0])  # towards the lamp
_AMBIENT = 0.35  # share of the colour a surface keeps when facing away from the light
CAMERA_FAULTS = ("timeout", "negative", "nan", "cropped")  # SimCamera.inject_fault kinds


@dataclass(frozen=True)
class _Scene:
    """Raycasting scene of one world version; lookup tables indexed by geometry id, with
    one extra last entry for rays that hit nothing."""

    raycaster: o3d.t.geometry.RaycastingScene
    labels: np.ndarray  # (G + 1,) int32
    colors: np.ndarray  # (G + 1, 3) float32, 0..255
    gloss: np.ndarray  # (G + 1,) float32
    # (geometry id, colour function, T_base_obj) of every surface painted by a function
    surfaces: tuple[tuple[int, Surface, np.ndarray], ...]


def _corrupted(frame: Frame, kind: str) -> Frame:
    """`frame` with its depth spoilt as SimCamera.inject_fault describes."""
    depth = frame.depth_m[:-1].copy() if kind == "cropped" else frame.depth_m.copy()
    if kind != "cropped":
        depth[:16, :16] = -0.5 if kind == "negative" else np.nan
    color = frame.color[:-1] if kind == "cropped" and frame.color is not None else frame.color
    return dataclasses.replace(frame, depth_m=depth, color=color)


def _build_scene(items: list[tuple[SimObject, int]]) -> _Scene:
    raycaster = o3d.t.geometry.RaycastingScene()
    labels, colors, gloss, surfaces = [], [], [], []
    for obj, label in items:
        geometry = raycaster.add_triangles(o3d.core.Tensor(obj.vertices_base().astype(np.float32)),
                                           o3d.core.Tensor(obj.triangles.astype(np.uint32)))
        labels.append(label)
        colors.append(obj.color_rgb)
        gloss.append(obj.gloss)
        if obj.surface is not None:
            surfaces.append((geometry, obj.surface, obj.T_base_obj.copy()))
    labels.append(BACKGROUND_LABEL)
    colors.append((0, 0, 0))
    gloss.append(0.0)
    return _Scene(raycaster, np.array(labels, np.int32), np.array(colors, np.float32),
                  np.array(gloss, np.float32), tuple(surfaces))


def _capsule_template() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Unit capsule mesh: vertices (V, 3) on the unit sphere, whether each belongs to the
    p1 end (V,) and triangles (T, 3). The sphere is split at the equator (a ring for each
    end), so moving the p1 half to p1 and scaling by r gives the capsule."""
    n, m = _CAPSULE_SEGMENTS, _CAPSULE_RINGS
    lon = 2 * np.pi * np.arange(n) / n
    lat = np.concatenate([-np.pi / 2 + (np.pi / 2) * np.arange(1, m + 1) / m,  # p0 cap
                          (np.pi / 2) * np.arange(0, m) / m])  # p1 cap, from its equator
    rings = np.stack([np.cos(lat)[:, None] * np.cos(lon), np.cos(lat)[:, None] * np.sin(lon),
                      np.broadcast_to(np.sin(lat)[:, None], (len(lat), n))], axis=-1)
    verts = np.vstack([[0.0, 0.0, -1.0], rings.reshape(-1, 3), [0.0, 0.0, 1.0]])
    upper = np.zeros(len(verts), dtype=bool)
    upper[1 + m * n:] = True
    ring = lambda k: 1 + k * n + np.arange(n)  # noqa: E731 - vertex ids of ring k
    tris = [np.stack([np.zeros(n, int), np.roll(ring(0), -1), ring(0)], axis=1)]
    for k in range(2 * m - 1):
        a, b = ring(k), ring(k + 1)
        tris += [np.stack([a, np.roll(a, -1), b], 1), np.stack([np.roll(a, -1), np.roll(b, -1), b], 1)]
    top = len(verts) - 1
    tris.append(np.stack([np.full(n, top), ring(2 * m - 1), np.roll(ring(2 * m - 1), -1)], axis=1))
    return verts, upper, np.vstack(tris)


_CAPSULE = _capsule_template()


def capsule_meshes(p0: np.ndarray, p1: np.ndarray, radius: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Triangle meshes of capsules (segments p0–p1 (n, 3), radii (n,)): vertices
    (n, V, 3) on the capsules' surfaces (the facets lie just inside) and triangles
    (n, T, 3) indexing each capsule's own vertices."""
    verts, upper, tris = _CAPSULE
    axis = p1 - p0
    length = np.linalg.norm(axis, axis=1)
    w = np.where(length[:, None] > 1e-9, axis / np.maximum(length, 1e-12)[:, None], [0.0, 0.0, 1.0])
    helper = np.where(np.abs(w[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    e1 = np.cross(w, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(w, e1)
    basis = np.stack([e1, e2, w], axis=1)  # (n, 3, 3): rows are the local axes in base
    local = np.einsum("vj,nji->nvi", verts, basis) * radius[:, None, None]
    ends = np.where(upper[None, :, None], p1[:, None, :], p0[:, None, :])
    return local + ends, np.broadcast_to(tris, (len(p0),) + tris.shape)


@dataclass(frozen=True)
class _ArmScene:
    """Raycasting scene of the arm at one joint vector, the image rectangle its
    silhouette can cover (rows v0:v1, columns u0:u1; empty: not in the image) and a
    colour per capsule."""

    raycaster: o3d.t.geometry.RaycastingScene | None
    rect: tuple[int, int, int, int]
    colors: np.ndarray  # (n_capsules, 3) float32


def camera_rays(spec: CameraSpec, T_base_cam: np.ndarray) -> np.ndarray:
    """(H, W, 6) float32 rays in the base frame: origin, direction with camera z = 1
    through each pixel centre (u, v) = (column, row)."""
    K = spec.intrinsics
    u = (np.arange(K.width_px) - K.cx) / K.fx
    v = (np.arange(K.height_px) - K.cy) / K.fy
    d_cam = np.stack(np.broadcast_arrays(u[None, :], v[:, None], 1.0), axis=-1)
    d_base = d_cam @ T_base_cam[:3, :3].T
    origin = np.broadcast_to(T_base_cam[:3, 3], d_base.shape)
    return np.concatenate([origin, d_base], axis=-1).astype(np.float32)


def edge_pixels(depth_m: np.ndarray, jump_m: float) -> np.ndarray:
    """Pixels whose depth differs from a 4-neighbour by more than jump_m (a no-return
    neighbour, depth 0, counts as a jump): where real sensors lose the return."""
    edge = np.zeros(depth_m.shape, dtype=bool)
    jump_x = np.abs(np.diff(depth_m, axis=1)) > jump_m
    jump_y = np.abs(np.diff(depth_m, axis=0)) > jump_m
    edge[:, :-1] |= jump_x
    edge[:, 1:] |= jump_x
    edge[:-1, :] |= jump_y
    edge[1:, :] |= jump_y
    return edge


def _disc(radius_px: int) -> np.ndarray:
    r = np.arange(-radius_px, radius_px + 1)
    return r[:, None] ** 2 + r[None, :] ** 2 <= radius_px**2


def hole_mask(shape: tuple[int, int], noise: DepthNoise, rng: np.random.Generator) -> np.ndarray:
    """Random disc-shaped holes covering noise.hole_fraction of the image on average.

    Discs dropped at random overlap, so covering a fraction f needs
    -ln(1 - f) / (disc area) centres per pixel (Poisson coverage)."""
    mask = np.zeros(shape, dtype=bool)
    if noise.hole_fraction <= 0.0:
        return mask
    disc = _disc(noise.hole_radius_px)
    n_centres = rng.poisson(-np.log1p(-noise.hole_fraction) * mask.size / disc.sum())
    mask[rng.integers(0, shape[0], n_centres), rng.integers(0, shape[1], n_centres)] = True
    return ndimage.binary_dilation(mask, structure=disc)


def apply_depth_noise(depth_m: np.ndarray, noise: DepthNoise, depth_min_m: float,
                      depth_max_m: float, rng: np.random.Generator) -> np.ndarray:
    """Noisy float32 depth from clean depth (0 = no return): Gaussian sigma(z), then
    quantisation, range limits, edge dropout and holes."""
    valid = depth_m > 0.0
    z = depth_m[valid].astype(np.float32)  # float32 throughout: noise is far above its eps
    sigma = np.float32(noise.relative_sigma) * z + np.float32(noise.quadratic_sigma_per_m) * z**2
    z += sigma * rng.standard_normal(z.size, dtype=np.float32)
    if noise.quantum_m > 0.0:
        q = np.float32(noise.quantum_m)
        z = np.round(z / q) * q
    z[(z < depth_min_m) | (z > depth_max_m)] = 0.0
    out = np.zeros(depth_m.shape, dtype=np.float32)
    out[valid] = z
    if noise.edge_dropout_prob > 0.0:
        edge = np.flatnonzero(edge_pixels(depth_m, noise.edge_jump_m))
        out.reshape(-1)[edge[rng.random(edge.size) < noise.edge_dropout_prob]] = 0.0
    out[hole_mask(depth_m.shape, noise, rng)] = 0.0
    return out


@register("camera", "sim")
class SimCamera(Camera):
    """Camera twin for any camera spec; options may carry "serial"."""

    class Options(TwinOptions):
        serial: Text = ""

    def __init__(self, spec: CameraSpec, T_base_cam: np.ndarray, options: dict,
                 sim: SimContext) -> None:
        super().__init__()
        self.spec = spec
        self.T_base_cam = np.array(T_base_cam, dtype=float)
        self._sim = sim
        serial = parse_options(self.Options, options, "camera twin").serial
        self._serial = spec.serial or serial or f"sim-{spec.model}"
        self._rays = o3d.core.Tensor(camera_rays(spec, self.T_base_cam))
        self._rays_np = self._rays.numpy().reshape(-1, 6)  # a view: painting's hit points
        self._scene: _Scene | None = None
        self._scene_key: tuple[int, int, int | None] | None = None
        self._arm_scene: _ArmScene | None = None
        self._arm_key: tuple[int, bytes] | None = None
        self._n_captures = 0
        self._fault_lock = threading.Lock()
        self.injected_fault: str | None = None  # spoils the next capture (inject_fault)

    def _connect(self, timeout_s: float) -> None:
        """Nothing to open: the twin renders in-process."""

    def _close(self) -> None:
        self._scene = self._scene_key = None
        self._arm_scene = self._arm_key = None

    @property
    def serial(self) -> str:
        return self._serial

    def _current_scene(self) -> _Scene:
        """The raycasting scene for the world as it is; rebuilt only when the world's
        version or the held object changed."""
        world = self._sim.world
        key = (id(world), world.version, self._sim.held_obj_id)
        if key != self._scene_key:
            items = [(s, BACKGROUND_LABEL) for s in world.static]
            items += [(o, o.obj_id) for o in world.objects
                      if o.on_table or o.obj_id == self._sim.held_obj_id]
            self._scene, self._scene_key = _build_scene(items), key
        return self._scene

    def _current_arm_scene(self, model, q: np.ndarray) -> _ArmScene:
        """The arm's raycasting scene at joints q; rebuilt only when q (or the model)
        changed, so captures of an arm at rest reuse it."""
        q = np.asarray(q, dtype=float)
        key = (id(model), q.tobytes())
        if key != self._arm_key:
            self._arm_scene, self._arm_key = self._build_arm_scene(model, q), key
        return self._arm_scene

    def _build_arm_scene(self, model, q: np.ndarray) -> _ArmScene:
        p0, p1, radius = model.capsule_arrays(q)
        verts, tris = capsule_meshes(p0, p1, radius)
        colors = np.array([_GRIPPER_RGB if name.startswith("gripper") else _ARM_RGB
                           for name in model.capsule_names], np.float32)
        # The pixels the silhouette can cover: the bounding box of the projected mesh
        # vertices (the mesh is convex per capsule), a pixel of margin; the whole image
        # when a vertex is at or behind the camera plane.
        K = self.spec.intrinsics
        T = self.T_base_cam
        p_cam = (verts.reshape(-1, 3) - T[:3, 3]) @ T[:3, :3]
        if np.any(p_cam[:, 2] <= 1e-3):
            rect = (0, K.height_px, 0, K.width_px)
        else:
            u = K.fx * p_cam[:, 0] / p_cam[:, 2] + K.cx
            v = K.fy * p_cam[:, 1] / p_cam[:, 2] + K.cy
            rect = (max(int(np.floor(v.min())) - 1, 0), min(int(np.ceil(v.max())) + 2, K.height_px),
                    max(int(np.floor(u.min())) - 1, 0), min(int(np.ceil(u.max())) + 2, K.width_px))
        if rect[0] >= rect[1] or rect[2] >= rect[3]:
            return _ArmScene(None, rect, colors)
        raycaster = o3d.t.geometry.RaycastingScene()
        for v, t in zip(verts, tris):  # geometry id = capsule index
            raycaster.add_triangles(o3d.core.Tensor(v.astype(np.float32)),
                                    o3d.core.Tensor(np.ascontiguousarray(t, dtype=np.uint32)))
        return _ArmScene(raycaster, rect, colors)

    def inject_fault(self, kind: str) -> None:
        """Test hook: the next capture fails (`timeout`: DeviceTimeout, a camera that stops
        answering) or returns a corrupt frame (`negative` or `nan`: such depths in a
        patch, `cropped`: one row fewer than its intrinsics say). `injected_fault` is
        None again once that capture has run."""
        if kind not in CAMERA_FAULTS:
            raise ValueError(f"camera fault must be one of {', '.join(CAMERA_FAULTS)}, "
                             f"got {kind!r}")
        with self._fault_lock:
            self.injected_fault = kind

    def capture(self, timeout_s: float = 2.0) -> Frame:
        with self._fault_lock:
            fault, self.injected_fault = self.injected_fault, None
        if fault == "timeout":
            raise DeviceTimeout(f"camera {self._serial} sent no frame within {timeout_s:.1f} s "
                                f"(injected fault)")
        frame = self.capture_with_labels(timeout_s)[0]
        return frame if fault is None else _corrupted(frame, fault)

    def capture_with_labels(self, timeout_s: float = 2.0) -> tuple[Frame, np.ndarray]:
        """A frame plus the H×W int32 id of the object each pixel's ray hits (-1: static
        structure or nothing, ARM_LABEL: the arm or its gripper). Labels ignore dropout
        and holes (mask with depth_m > 0); a flying pixel keeps its ray's label."""
        self._require_connected()
        with self._sim.lock:
            scene = self._current_scene()
            stamp_s = self._sim.sim_time_s
            seed = self._sim.seed
            artefacts = self._sim.world.realism.sensor
            arm_model, arm_q = self._sim.arm_model, self._sim.arm_q_rad
            arm = None if arm_model is None or arm_q is None else \
                self._current_arm_scene(arm_model, arm_q)
        hit = scene.raycaster.cast_rays(self._rays)
        t_hit = hit["t_hit"].numpy()
        geometry = hit["geometry_ids"].numpy()
        index = np.where(geometry == o3d.t.geometry.RaycastingScene.INVALID_ID,
                         len(scene.labels) - 1, geometry).astype(np.int64)
        clean = np.where(np.isfinite(t_hit), t_hit, 0.0).astype(np.float32)
        capture = self._n_captures
        rng = np.random.default_rng([seed, capture])
        self._n_captures += 1
        spec = self.spec
        normals = hit["primitive_normals"].numpy()
        albedo = self._albedo(scene, index, clean, normals)
        art_rng = np.random.default_rng([seed, capture, 2]) if artefacts else None
        measured = realism.flying_pixels(clean, spec.artefacts, art_rng) if artefacts else clean
        depth = apply_depth_noise(measured, spec.noise, spec.depth_min_m, spec.depth_max_m, rng)
        if artefacts:
            depth[self._lost_returns(scene, index, clean, normals, albedo, art_rng)] = 0.0
        color = _shade(albedo, normals) if spec.has_color else None
        labels = np.take(scene.labels, index)
        if arm is not None and arm.raycaster is not None:
            self._overlay_arm(arm, t_hit, clean, depth, color, labels,
                              np.random.default_rng([seed, capture, 1]))
        frame = Frame(depth_m=depth, intrinsics=spec.intrinsics, T_base_cam=self.T_base_cam.copy(),
                      stamp_s=stamp_s, serial=self._serial, color=color)
        return frame, labels

    def _rays_in(self, rect: tuple[int, int, int, int]) -> np.ndarray:
        """camera_rays of the pixels in rect (v0, v1, u0, u1), computed in float32 (the
        arm's rays: ~4× faster than slicing the stored tensor)."""
        K = self.spec.intrinsics
        v0, v1, u0, u1 = rect
        R = self.T_base_cam[:3, :3].astype(np.float32)
        u = ((np.arange(u0, u1) - K.cx) / K.fx).astype(np.float32)
        v = ((np.arange(v0, v1) - K.cy) / K.fy).astype(np.float32)
        rays = np.empty((v1 - v0, u1 - u0, 6), dtype=np.float32)
        rays[..., :3] = self.T_base_cam[:3, 3]
        rays[..., 3:] = R[:, 2]
        rays[..., 3:] += u[None, :, None] * R[:, 0]
        rays[..., 3:] += v[:, None, None] * R[:, 1]
        return rays

    def _overlay_arm(self, arm: _ArmScene, t_world: np.ndarray, clean: np.ndarray,
                     depth: np.ndarray, color: np.ndarray | None, labels: np.ndarray,
                     rng: np.random.Generator) -> None:
        """Draw the arm into the frame arrays (in place) where it is nearer than the
        world: its depth, noised with its neighbours from `rng` on the combined clean
        depth, its shaded colour and ARM_LABEL."""
        v0, v1, u0, u1 = arm.rect
        hit = arm.raycaster.cast_rays(o3d.core.Tensor(self._rays_in(arm.rect)))
        t_arm = hit["t_hit"].numpy()
        wins = np.isfinite(t_arm) & ~(t_world[v0:v1, u0:u1] <= t_arm)
        if not wins.any():
            return
        # Noise on a window two pixels wider than the arm's box, so that every pasted
        # pixel (the arm's, and its 4-neighbours: edges the arm makes) sees its neighbours.
        H, W = clean.shape
        w0, w1, x0, x1 = max(v0 - 2, 0), min(v1 + 2, H), max(u0 - 2, 0), min(u1 + 2, W)
        inner = (slice(v0 - w0, v1 - w0), slice(u0 - x0, u1 - x0))
        arm_px = np.zeros((w1 - w0, x1 - x0), dtype=bool)
        arm_px[inner] = wins
        window = clean[w0:w1, x0:x1].copy()
        window[arm_px] = t_arm[wins]
        spec = self.spec
        noisy = apply_depth_noise(window, spec.noise, spec.depth_min_m, spec.depth_max_m, rng)
        paste = ndimage.binary_dilation(arm_px)  # the arm and its 4-neighbours
        depth[w0:w1, x0:x1][paste] = noisy[paste]
        labels[v0:v1, u0:u1][wins] = ARM_LABEL
        if color is not None:
            ids = hit["geometry_ids"].numpy()[wins].astype(np.int64)
            rgb = np.take(arm.colors, ids, axis=0)
            rgb *= _gain(hit["primitive_normals"].numpy()[wins])[:, None]
            color[v0:v1, u0:u1][wins] = rgb.astype(np.uint8)

    def _points(self, pixels: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """Base-frame points (N, 3) float32 seen at flat pixel indices `pixels` at depth_m (N,)."""
        rays = self._rays_np[pixels]
        return rays[:, :3] + rays[:, 3:] * depth_m[:, None]

    def _albedo(self, scene: _Scene, index: np.ndarray, clean: np.ndarray,
                normals_base: np.ndarray) -> np.ndarray:
        """(H, W, 3) float32 surface colour at each pixel before shading: the surface's
        colour, or its colour function (print, table texture) at the hit point."""
        rgb = np.take(scene.colors, index, axis=0)  # np.take: ~4× faster than fancy indexing
        flat_index, flat_rgb = index.reshape(-1), rgb.reshape(-1, 3)
        for geometry, surface, T in scene.surfaces:
            px = np.flatnonzero(flat_index == geometry)
            if px.size == 0:
                continue
            R = T[:3, :3].astype(np.float32)  # einsum: (N, 3) @ (3, 3) ~10× faster than matmul here
            p_base = self._points(px, clean.reshape(-1)[px])
            p_obj = np.einsum("ij,jk->ik", p_base - T[:3, 3].astype(np.float32), R)
            n_obj = np.einsum("ij,jk->ik", normals_base.reshape(-1, 3)[px], R)
            flat_rgb[px] = surface.rgb_at(p_obj, n_obj)
        return rgb

    def _lost_returns(self, scene: _Scene, index: np.ndarray, clean: np.ndarray,
                      normals_base: np.ndarray, albedo: np.ndarray,
                      rng: np.random.Generator) -> np.ndarray:
        """Where the camera's artefacts lose the return (H×W bool): the second imager's
        occlusion shadow and speckle (stereo), dark and glossy surfaces (structured light)."""
        art = self.spec.artefacts
        lost = realism.occlusion_shadow(clean, self.spec.intrinsics.fx, art.stereo_baseline_m)
        lost |= realism.speckle(clean.shape, art, rng)
        if art.dark_albedo <= 0.0 and art.specular_exponent <= 0.0:
            return lost
        px = np.flatnonzero(clean > 0.0)
        p = self._points(px, clean.reshape(-1)[px])
        n = normals_base.reshape(-1, 3)[px]
        camera = self.T_base_cam[:3, 3].astype(np.float32)
        projector = (self.T_base_cam[:3, :3] @ np.asarray(art.projector_offset_m)).astype(np.float32) + camera
        luma = albedo.reshape(-1, 3)[px] @ np.array([0.2126, 0.7152, 0.0722], np.float32) / 255.0
        cos_incidence = np.abs(np.einsum("ij,ij->i", n, realism.unit_rows(projector - p)))
        gloss = scene.gloss[index.reshape(-1)[px]]
        on_surface = np.zeros(lost.size, dtype=bool)
        on_surface[px] = (realism.dark_surface_loss(luma, cos_incidence, art, rng)
                          | realism.specular_loss(p, n, camera, projector, gloss, art))
        return lost | on_surface.reshape(lost.shape)


def _shade(albedo: np.ndarray, normals_base: np.ndarray) -> np.ndarray:
    """Lambertian shading of the surface colours under one distant light."""
    albedo *= _gain(normals_base)[..., None]
    return albedo.astype(np.uint8)


def _gain(normals_base: np.ndarray) -> np.ndarray:
    """Lambertian gain of surfaces with these normals under the one distant light."""
    lambert = np.clip(normals_base @ _LIGHT_DIR_BASE.astype(np.float32), 0.0, 1.0)
    return np.float32(_AMBIENT) + np.float32(1.0 - _AMBIENT) * lambert
