"""Run outputs: cycles.jsonl (flushed per cycle), a top-view PNG per cycle, report.json."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

PALETTE = [(230, 25, 75), (60, 180, 75), (255, 225, 25), (0, 130, 200), (245, 130, 48),
           (145, 30, 180), (70, 240, 240), (240, 50, 230), (210, 245, 60), (250, 190, 212)]


class RunRecorder:
    def __init__(self, out_dir: Path):
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self._cycles = open(self.out / "cycles.jsonl", "w", encoding="utf-8")

    def write_cycle(self, record: dict) -> None:
        self._cycles.write(json.dumps(record) + "\n")
        self._cycles.flush()

    def write_report(self, report: dict) -> Path:
        path = self.out / "report.json"
        path.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
        return path

    def close(self) -> None:
        self._cycles.close()


def jaw_marks(grasp) -> np.ndarray:
    """(2, 2, 3): for each jaw, a 24 mm mark along it at the TCP's height (base frame),
    about the TCP (a rim grasp's is off the object's centre), 10 mm outside the object
    or at the rim grasp's pre-shape."""
    T = np.asarray(grasp.T_base_tcp, dtype=float)
    tcp, closing = T[:3, 3], T[:3, 0]  # tool x: the jaws close along it
    along = np.cross([0.0, 0.0, 1.0], closing)
    preshape = grasp.preshape_width_m
    half = grasp.width_m / 2 + 0.01 if preshape is None else preshape / 2
    return np.array([[tcp + sgn * half * closing - 0.012 * along,
                      tcp + sgn * half * closing + 0.012 * along] for sgn in (-1, 1)])


def top_view_png(path: Path, p_base: np.ndarray, instances, chosen_id: int | None, grasp,
                 ws_min: np.ndarray, ws_max: np.ndarray, title: str, px_per_m: float = 800.0) -> None:
    """Top view of the cloud in the base frame (x up the image, y to the left), each
    instance in its own colour with its score, the chosen grasp as jaw marks."""
    span = ws_max[:2] - ws_min[:2]
    W, H = int(span[1] * px_per_m), int(span[0] * px_per_m)

    def to_px(xy: np.ndarray) -> np.ndarray:
        u = (ws_max[1] - xy[..., 1]) * px_per_m
        v = (ws_max[0] - xy[..., 0]) * px_per_m
        return np.stack([u, v], axis=-1)

    img = np.full((H, W, 3), 24, dtype=np.uint8)
    inside = np.all((p_base[:, :2] >= ws_min[:2]) & (p_base[:, :2] <= ws_max[:2]), axis=1)
    pts = p_base[inside]
    if len(pts):
        uv = to_px(pts).astype(int).clip([0, 0], [W - 1, H - 1])
        z = np.clip((pts[:, 2] - ws_min[2]) / max(1e-6, 0.15), 0, 1)
        grey = (70 + 120 * z).astype(np.uint8)
        img[uv[:, 1], uv[:, 0]] = grey[:, None]
    for k, inst in enumerate(instances):
        sel = inst.point_idx
        if len(sel) == 0:
            continue
        uv = to_px(p_base[sel]).astype(int).clip([0, 0], [W - 1, H - 1])
        img[uv[:, 1], uv[:, 0]] = PALETTE[k % len(PALETTE)]
    im = Image.fromarray(img)
    draw = ImageDraw.Draw(im)
    for k, inst in enumerate(instances):
        u, v = to_px(np.asarray(inst.center_base))
        mark = "*" if inst.instance_id == chosen_id else ""
        draw.text((u + 6, v - 6), f"{mark}{inst.score:.2f}", fill=(255, 255, 255))
    if grasp is not None:
        c = np.asarray(grasp.center_base)
        for a, b in jaw_marks(grasp):
            draw.line([tuple(to_px(a[:2])), tuple(to_px(b[:2]))], fill=(255, 255, 255), width=4)
        u, v = to_px(c[:2])
        draw.ellipse([u - 4, v - 4, u + 4, v + 4], outline=(255, 255, 255), width=2)
    draw.text((6, 6), title, fill=(255, 255, 255))
    im.save(path)
