"""The realism knob: what makes the twins' scenes and frames harder, as real tabletop frames are.

The twins are easier than the real world: each object has one saturated hue, nothing is
printed, the table is one colour, nothing but the table lies in the pick area, and the depth
noise has no mixed-depth pixels, shadows or material-dependent losses, and the unseen
objects are a few dozen shapes. `Realism` switches six effects, each on its own (all off
by default, which leaves every world and frame exactly as without the knob):

- `print`: objects get product-like base colours (any hue, some grey, black or white) and
  print in several inks: patches, a band of stripes and rows of text-like dark marks
  (`PrintedSurface`, a colour function of the object-frame surface point);
- `one_colour`: one scene in ONE_COLOUR_SHARE has all objects in one colour (or two
  near-identical ones), as a bin of one product;
- `table`: a random table colour and texture: wood grain or speckled laminate (`TableSurface`);
- `background`: structure inside and around the pick area: a base plate over the edge of the
  objects' area, cables lying on the table, a storage box and a wall behind the table
  (simulators/scenarios.py; static structure, so labelled background and an obstacle to
  physics);
- `sensor`: the camera's own artefacts (`DepthArtefacts` from the camera file's `artefacts:`
  section): stereo flying pixels, occlusion shadows and speckle (D455), no return on dark
  and on mirror-like glossy surfaces (AiNSTEC structured light); the surfaces' gloss is set
  with the scene (`assign_gloss`);
- `library`: in scenarios 2–5, unseen objects are replaced by objects of a wide library
  (simulators/library.py: pybullet's procedural objects, with a held-out split), laid out
  by the same rules; this one changes the layout, as the objects themselves change.

make_world(scenario, seed, realism) applies the scene effects and keeps the realism in
World.realism; the camera twin reads `world.realism.sensor` to apply the artefacts. Every
effect draws from its own random stream of the world seed (`effect_rng`), so switching one
effect never changes what another one draws.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass, fields
from typing import ClassVar, Protocol

import numpy as np
from scipy import ndimage

from hal.specs import DepthArtefacts

# New effects go last: an effect's index numbers its random stream.
EFFECTS = ("print", "one_colour", "table", "background", "sensor", "library")
_REALISM_STREAM = 7100  # random streams of the effects: (seed, scenario, this, effect index)
ONE_COLOUR_SHARE = 1 / 3  # scenes whose objects share one colour (with one_colour on)
NEAR_IDENTICAL_SHARE = 0.5  # of those, scenes with two near-identical colours instead of one
GLOSSY_KINDS = ("soda_can", "long_can", "bottle", "mug", "bowl", "ball")  # metal, glass, glaze
GLOSSY_PAINT_SHARE = 0.2  # other objects with a glossy paint or film
_TEXT_BLANK_SHARE = 0.3  # text cells left blank (word gaps, short lines)
_SPECKLE_FILL = 0.6  # share of the pixels of a speckle cluster's disc that drop out


@dataclass(frozen=True)
class Realism:
    """Which realism effects are on (see the module docstring); Realism.OFF is the twins as
    they were, Realism.ON every effect."""

    print: bool = False
    one_colour: bool = False
    table: bool = False
    background: bool = False
    sensor: bool = False
    library: bool = False

    OFF: ClassVar[Realism]
    ON: ClassVar[Realism]

    @classmethod
    def parse(cls, text: str) -> Realism:
        """"on", "off" or a comma list of effect names (e.g. "print,sensor")."""
        words = [w.strip() for w in str(text).strip().lower().split(",")]
        if words == ["on"]:
            return cls.ON
        if words == ["off"]:
            return cls.OFF
        for w in words:
            if w not in EFFECTS:
                raise ValueError(f"unknown realism effect {w!r}: expected on, off or a comma "
                                 f"list of {', '.join(EFFECTS)}")
        return cls(**{w: True for w in words})

    def __str__(self) -> str:
        on = [f.name for f in fields(self) if getattr(self, f.name)]
        return "off" if not on else "on" if len(on) == len(EFFECTS) else ",".join(on)


Realism.OFF = Realism()
Realism.ON = Realism(**{name: True for name in EFFECTS})


def effect_rng(seed: int, scenario: int, effect: str) -> np.random.Generator:
    """The random stream of one effect in the world of (seed, scenario)."""
    return np.random.default_rng([seed, scenario, _REALISM_STREAM, EFFECTS.index(effect)])


class Surface(Protocol):
    """A colour function of the surface: rgb (N, 3) float32 0..255 at object-frame points
    (N, 3) with object-frame normals (N, 3)."""

    def rgb_at(self, p_obj: np.ndarray, n_obj: np.ndarray) -> np.ndarray: ...


# ---------------------------------------------------------------- colours
def hsv_rgb(h: float, s: float, v: float) -> tuple[int, int, int]:
    return tuple(int(round(255 * c)) for c in colorsys.hsv_to_rgb(h % 1.0, s, v))


def product_colour(rng: np.random.Generator) -> tuple[int, int, int]:
    """A base colour as products have them: mostly coloured, some grey, black or white."""
    kind = rng.random()
    if kind < 0.15:
        return hsv_rgb(0.0, 0.0, rng.uniform(0.08, 0.2))  # black
    if kind < 0.3:
        return hsv_rgb(0.0, 0.0, rng.uniform(0.5, 0.95))  # grey to white
    return hsv_rgb(rng.random(), rng.uniform(0.3, 0.9), rng.uniform(0.35, 0.95))


def _ink(rng: np.random.Generator, base: tuple[int, int, int]) -> tuple[int, int, int]:
    """A printing ink that stands out from `base` (at least 80 apart in RGB)."""
    while True:
        ink = hsv_rgb(rng.random(), rng.uniform(0.0, 1.0), rng.uniform(0.2, 1.0))
        if np.linalg.norm(np.subtract(ink, base)) >= 80.0:
            return ink


def print_inks(rng: np.random.Generator, base: tuple[int, int, int]) -> tuple[tuple[int, int, int], ...]:
    """Two inks for patches and stripes, and a dark text ink, for a print on `base`."""
    return _ink(rng, base), _ink(rng, base), hsv_rgb(rng.random(), rng.uniform(0, 0.5),
                                                     rng.uniform(0.04, 0.15))


def one_colour_palette(rng: np.random.Generator, n: int) -> list[tuple[int, int, int]] | None:
    """Models a bin of one product: with probability ONE_COLOUR_SHARE, the colours of n
    objects that all share one colour, or (half of those scenes) alternate between two
    near-identical ones (hue within 0.02, value within 0.06); None for the other scenes."""
    if rng.random() >= ONE_COLOUR_SHARE:
        return None
    base = product_colour(rng)
    if rng.random() >= NEAR_IDENTICAL_SHARE:
        return [base] * n
    h, s, v = colorsys.rgb_to_hsv(*(c / 255 for c in base))
    twin = hsv_rgb(h + rng.uniform(-0.02, 0.02), s, float(np.clip(v + rng.uniform(-0.06, 0.06), 0, 1)))
    return [base if i % 2 == 0 else twin for i in range(n)]


# ---------------------------------------------------------------- print on objects
def _face_uv(p: np.ndarray, n: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Print coordinates on a face (metres): the two object axes across the normal's
    dominant axis (a box's faces get their own plane; curved sides the nearest one)."""
    axis = np.argmax(np.abs(n), axis=1)
    u = np.where(axis == 0, p[:, 1], p[:, 0])
    v = np.where(axis == 2, p[:, 1], p[:, 2])
    return u, v, axis


def _hash01(*ints: np.ndarray) -> np.ndarray:
    """A deterministic pseudo-random value in [0, 1) per integer tuple (a 64-bit mix)."""
    h = np.uint64(0x9E3779B97F4A7C15)
    for k, x in enumerate(ints):
        h = h ^ (np.asarray(x).astype(np.int64).astype(np.uint64) * np.uint64(0xBF58476D1CE4E5B9 + 2 * k))
        h = (h ^ (h >> np.uint64(31))) * np.uint64(0x94D049BB133111EB)
    return ((h >> np.uint64(11)).astype(np.float64) / float(1 << 53)).astype(np.float32)


@dataclass(frozen=True, eq=False)
class TextBlock:
    """Rows of small dark rectangles (text-like marks) on faces whose normal is mostly
    along object axis `axis`, in the face coordinates of _face_uv."""

    axis: int
    origin_uv: tuple[float, float]  # lower corner of the block
    size_uv: tuple[float, float]
    row_pitch_m: float
    char_pitch_m: float
    ink: tuple[int, int, int]
    key: int  # which cells are blank

    def marks(self, u: np.ndarray, v: np.ndarray, axis: np.ndarray) -> np.ndarray:
        du, dv = u - self.origin_uv[0], v - self.origin_uv[1]
        inside = (axis == self.axis) & (du >= 0) & (du < self.size_uv[0]) & (dv >= 0) & (dv < self.size_uv[1])
        row, fv = np.divmod(dv / self.row_pitch_m, 1.0)
        col, fu = np.divmod(du / self.char_pitch_m, 1.0)
        glyph = (fv < 0.6) & (fu < 0.7)  # a mark, then the gap to the next one and line
        return inside & glyph & (_hash01(row, col, np.full(u.shape, self.key)) >= _TEXT_BLANK_SHARE)


@dataclass(frozen=True, eq=False)
class PrintedSurface:
    """An object printed in several inks over its base colour: box-shaped patches (a label
    or a print block wrapping over edges), a band of stripes and a text block."""

    base_rgb: tuple[int, int, int]
    patch_centres: np.ndarray  # (k, 3) object frame
    patch_halves: np.ndarray  # (k, 3)
    patch_inks: np.ndarray  # (k, 3)
    stripe_dir: np.ndarray  # (3,) unit: stripes run across it
    stripe_period_m: float
    stripe_duty: float
    stripe_band: tuple[float, float]  # the band's extent along stripe_dir (m)
    stripe_ink: tuple[int, int, int]
    text: TextBlock

    def rgb_at(self, p_obj: np.ndarray, n_obj: np.ndarray) -> np.ndarray:
        rgb = np.empty((len(p_obj), 3), np.float32)
        rgb[:] = self.base_rgb
        for c, h, ink in zip(self.patch_centres, self.patch_halves, self.patch_inks):
            rgb[np.all(np.abs(p_obj - c) <= h, axis=1)] = ink
        s = p_obj @ self.stripe_dir
        stripe = (s >= self.stripe_band[0]) & (s <= self.stripe_band[1]) & \
            (np.mod(s / self.stripe_period_m, 1.0) < self.stripe_duty)
        rgb[stripe] = self.stripe_ink
        rgb[self.text.marks(*_face_uv(p_obj, n_obj))] = self.text.ink
        return rgb


def printed_surface(rng: np.random.Generator, base: tuple[int, int, int], lo: np.ndarray,
                    hi: np.ndarray, inks: tuple[tuple[int, int, int], ...]) -> PrintedSurface:
    """Models a printed product: a random print (2–3 patches, a striped band, a text block
    of 2–4 lines) over the object's bounding box lo..hi (object frame), in the two colour
    inks and the dark text ink of `inks` (print_inks)."""
    size = np.maximum(hi - lo, 1e-3)
    k = int(rng.integers(2, 4))
    patch_inks = np.array([inks[int(i)] for i in rng.integers(0, 2, k)], np.float32)
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    span = np.abs(direction) @ size  # the box's extent along the stripes' direction
    start = (lo + hi) / 2 @ direction + rng.uniform(-0.3, 0.1) * span
    axis = 2 if rng.random() < 0.5 else int(rng.integers(0, 2))
    u_axis, v_axis = {0: (1, 2), 1: (0, 2), 2: (0, 1)}[axis]
    row_pitch = rng.uniform(0.004, 0.007)
    width = rng.uniform(0.5, 0.85) * size[u_axis]
    height = min(int(rng.integers(2, 5)) * row_pitch, 0.9 * size[v_axis])
    origin = (lo[u_axis] + rng.uniform(0, size[u_axis] - width),
              lo[v_axis] + rng.uniform(0, size[v_axis] - height))
    text = TextBlock(axis, origin, (width, height), row_pitch, rng.uniform(0.002, 0.0035), inks[2],
                     int(rng.integers(1 << 30)))
    return PrintedSurface(
        base_rgb=base,
        patch_centres=lo + rng.uniform(0.1, 0.9, (k, 3)) * size,
        patch_halves=rng.uniform(0.15, 0.35, (k, 3)) * size,
        patch_inks=patch_inks,
        stripe_dir=direction,
        stripe_period_m=rng.uniform(0.006, 0.016),
        stripe_duty=rng.uniform(0.3, 0.5),
        stripe_band=(start, start + rng.uniform(0.2, 0.4) * span),
        stripe_ink=inks[int(rng.integers(0, 2))],
        text=text,
    )


# ---------------------------------------------------------------- table
_LATTICE = 256  # value-noise lattice size (it repeats after this many features)


def value_noise(x: np.ndarray, y: np.ndarray, lattice: np.ndarray) -> np.ndarray:
    """Smooth noise in [0, 1) with features about one unit across: the random values of a
    periodic lattice (_LATTICE², float32), smoothly interpolated."""
    ix, iy = np.floor(x), np.floor(y)
    sx, sy = x - ix, y - iy
    sx, sy = sx * sx * (3 - 2 * sx), sy * sy * (3 - 2 * sy)
    i0, j0 = ix.astype(np.int64) % _LATTICE, iy.astype(np.int64) % _LATTICE
    i1, j1 = (i0 + 1) % _LATTICE, (j0 + 1) % _LATTICE
    return ((lattice[i0, j0] * (1 - sx) + lattice[i1, j0] * sx) * (1 - sy)
            + (lattice[i0, j1] * (1 - sx) + lattice[i1, j1] * sx) * sy)


@dataclass(frozen=True, eq=False)
class TableSurface:
    """A table top's colour and texture: wood grain (stripes along `grain_dir`, warped by
    noise) or a speckled laminate, with fine noise; coordinates are the slab's x, y."""

    base_rgb: tuple[int, int, int]
    wood: bool
    grain_dir: tuple[float, float]
    grain_period_m: float
    contrast: float  # grain or speckle strength, share of the base colour
    coarse: np.ndarray  # value-noise lattices: the grain's warp or the laminate's blotches
    fine: np.ndarray  # 2 mm noise on every table

    def rgb_at(self, p_obj: np.ndarray, n_obj: np.ndarray) -> np.ndarray:
        x, y = p_obj[:, 0], p_obj[:, 1]
        fine = value_noise(x / 0.002, y / 0.002, self.fine) - 0.5
        if self.wood:
            along = x * self.grain_dir[0] + y * self.grain_dir[1]
            across = -x * self.grain_dir[1] + y * self.grain_dir[0]
            warp = 2.0 * value_noise(along / 0.15, across / 0.03, self.coarse)
            grain = 0.5 + 0.5 * np.sin(2 * np.pi * (across / self.grain_period_m + warp))
            gain = 1.0 - self.contrast * grain ** 3 + 0.05 * fine
        else:
            blotch = value_noise(x / 0.01, y / 0.01, self.coarse) - 0.5
            gain = 1.0 + self.contrast * blotch + 0.15 * fine
        return np.clip(np.asarray(self.base_rgb, np.float32) * gain[:, None], 0.0, 255.0)


def table_surface(rng: np.random.Generator) -> TableSurface:
    """Models the tables cells stand on: wood (light to dark), grey, white or black
    laminate, or a green or blue work mat, textured (TableSurface)."""
    style = int(rng.integers(5))
    if style == 0:
        base = hsv_rgb(rng.uniform(0.06, 0.11), rng.uniform(0.35, 0.6), rng.uniform(0.45, 0.85))
    elif style == 1:
        base = hsv_rgb(0.0, 0.0, rng.uniform(0.35, 0.75))
    elif style == 2:
        base = hsv_rgb(0.0, 0.0, rng.uniform(0.85, 0.95))
    elif style == 3:
        base = hsv_rgb(0.0, 0.0, rng.uniform(0.22, 0.3))
    else:
        base = hsv_rgb(rng.choice([rng.uniform(0.3, 0.4), rng.uniform(0.55, 0.62)]),
                       rng.uniform(0.3, 0.6), rng.uniform(0.3, 0.55))
    angle = rng.uniform(-np.pi, np.pi)
    return TableSurface(base, wood=style == 0, grain_dir=(float(np.cos(angle)), float(np.sin(angle))),
                        grain_period_m=rng.uniform(0.004, 0.012), contrast=rng.uniform(0.15, 0.35),
                        coarse=rng.random((_LATTICE, _LATTICE), dtype=np.float32),
                        fine=rng.random((_LATTICE, _LATTICE), dtype=np.float32))


def assign_gloss(kind: str, rng: np.random.Generator) -> float:
    """The specular reflectance of an object's surface (0 matte .. 1 mirror-like): cans,
    bottles, mugs, bowls and balls are metal, glass or glazed; others are matte unless
    painted glossy (GLOSSY_PAINT_SHARE)."""
    if kind in GLOSSY_KINDS:
        return float(rng.uniform(0.5, 1.0))
    return float(rng.uniform(0.4, 0.8)) if rng.random() < GLOSSY_PAINT_SHARE else float(rng.uniform(0.0, 0.3))


# ---------------------------------------------------------------- sensor artefacts
def _disc(radius_px: int) -> np.ndarray:
    r = np.arange(-radius_px, radius_px + 1)
    return r[:, None] ** 2 + r[None, :] ** 2 <= radius_px**2


def flying_pixels(depth_m: np.ndarray, art: DepthArtefacts, rng: np.random.Generator) -> np.ndarray:
    """Models stereo matching windows that straddle a depth edge: they return a depth
    between the two surfaces ("flying" or mixed pixels). Within art.flying_width_px of an
    edge (nearest and farthest return there more than art.flying_jump_m apart), a share
    art.flying_prob of the pixels take a depth drawn between that nearest and farthest."""
    if art.flying_prob <= 0.0:
        return depth_m
    valid = depth_m > 0.0
    size = 2 * art.flying_width_px + 1
    near = ndimage.minimum_filter(np.where(valid, depth_m, np.inf), size=size)
    far = ndimage.maximum_filter(depth_m, size=size)  # no return (0) never wins a maximum
    edge = np.flatnonzero(valid & (far - near > art.flying_jump_m))
    mixed = edge[rng.random(edge.size) < art.flying_prob]
    w = rng.uniform(0.15, 0.85, mixed.size).astype(np.float32)
    out = depth_m.copy()
    n, f = near.reshape(-1)[mixed], far.reshape(-1)[mixed]
    out.reshape(-1)[mixed] = n + w * (f - n)
    return out


def occlusion_shadow(depth_m: np.ndarray, fx_px: float, baseline_m: float) -> np.ndarray:
    """Models the stereo occlusion ("IR shadow", RealSense's invalid depth band): depth is
    referenced to the first imager; the second one, baseline_m along the camera x axis,
    sees a point at column u and depth z at u - fx·b/z. A point is lost where a nearer
    point beside it lands at or beyond it there (the band beside a tall object, as wide as
    the disparity jump fx·b·(1/z_near - 1/z_far)), or where it falls outside the second
    image (the band along the image edge)."""
    if baseline_m == 0.0:
        return np.zeros(depth_m.shape, dtype=bool)
    flip = baseline_m < 0.0  # second imager to the left: the mirror image of the right case
    z = depth_m[:, ::-1] if flip else depth_m
    valid = z > 0.0
    u = np.arange(z.shape[1], dtype=np.float64)
    x2 = np.where(valid, u - fx_px * abs(baseline_m) / np.where(valid, z, 1.0), np.inf)
    right_min = np.full(z.shape, np.inf)
    right_min[:, :-1] = np.minimum.accumulate(x2[:, ::-1], axis=1)[:, ::-1][:, 1:]
    lost = valid & ((x2 >= right_min) | (x2 < -0.5))
    return lost[:, ::-1] if flip else lost


def speckle(shape: tuple[int, int], art: DepthArtefacts, rng: np.random.Generator) -> np.ndarray:
    """Models stereo matching failing in small patches (weak or repeated texture, IR
    speckle): clusters centred at random (art.speckle_density per pixel), each dropping
    _SPECKLE_FILL of the pixels within art.speckle_radius_px."""
    mask = np.zeros(shape, dtype=bool)
    if art.speckle_density <= 0.0:
        return mask
    n = rng.poisson(art.speckle_density * mask.size)
    mask[rng.integers(0, shape[0], n), rng.integers(0, shape[1], n)] = True
    grown = np.flatnonzero(ndimage.binary_dilation(mask, structure=_disc(art.speckle_radius_px)))
    out = np.zeros(mask.size, dtype=bool)
    out[grown[rng.random(grown.size) < _SPECKLE_FILL]] = True
    return out.reshape(shape)


def dark_surface_loss(albedo: np.ndarray, cos_incidence: np.ndarray, art: DepthArtefacts,
                      rng: np.random.Generator) -> np.ndarray:
    """Models a structured-light camera losing its pattern on dark surfaces: the light a
    surface sends back (its albedo, luma 0..1, times the cosine of the projector's
    incidence) below art.dark_albedo (±20 % per pixel: sensor noise) gives no return."""
    if art.dark_albedo <= 0.0:
        return np.zeros(albedo.shape, dtype=bool)
    threshold = art.dark_albedo * rng.uniform(0.8, 1.2, albedo.shape)
    return albedo * cos_incidence < threshold


def unit_rows(v: np.ndarray) -> np.ndarray:
    """The rows of v (N, 3) scaled to unit length."""
    return v / np.sqrt(np.einsum("ij,ij->i", v, v))[:, None]


def specular_loss(points: np.ndarray, normals: np.ndarray, camera: np.ndarray,
                  projector: np.ndarray, gloss: np.ndarray, art: DepthArtefacts) -> np.ndarray:
    """Models a glossy surface mirroring the projector into the camera: the highlight
    (Phong lobe: gloss · cos(normal, half-vector)^art.specular_exponent, the half-vector
    between the directions to camera and projector) saturates the image above
    art.specular_saturation, and the pattern is lost there. Points and unit normals (N, 3)
    in the frame of the camera and projector positions (3,)."""
    lost = np.zeros(len(gloss), dtype=bool)
    glossy = np.flatnonzero(gloss > art.specular_saturation)  # the lobe's peak is the gloss
    if art.specular_exponent <= 0.0 or glossy.size == 0:
        return lost
    p = points[glossy]
    half = unit_rows(unit_rows(camera - p) + unit_rows(projector - p))
    cos = np.clip(np.einsum("ij,ij->i", normals[glossy], half), 0.0, 1.0)
    lost[glossy] = gloss[glossy] * cos ** art.specular_exponent > art.specular_saturation
    return lost
