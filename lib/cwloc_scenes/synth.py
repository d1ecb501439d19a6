"""Deterministic synthetic street scene with exact ground truth (OpenCV renderer, pycolmap model).

Facades are textured planar rectangles along a street; images are rendered by intersecting
each pixel ray with every plane (the inverse of the texture->image homography), sampling a
mip-mapped texture and keeping the nearest surface. The COLMAP model is triangulated from
the known poses, so it lives in the ground-truth world frame (metres, z up).
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np

from cwloc_scenes import textures

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
CAMERA_HEIGHT = 1.6
STREET_HALF_WIDTH = 14.0
FACADE_PPM = 64.0
GROUND_PPM = 16.0
SUPERSAMPLE = 2
NEGATIVE_SEED_OFFSET = 1_000_003
Progress = Callable[[str, float], None]


@dataclass(frozen=True)
class SceneSpec:
    """Parameters of a generated scene; equal specs give identical scenes."""

    seed: int = 0
    num_facades: int = 6
    reused_facades: int = 2
    motif_repeats: bool = True
    num_model_images: int = 36
    num_queries: int = 6
    num_negatives: int = 2
    width: int = 640
    height: int = 480
    focal: float = 520.0
    name: str = "street"

    def __post_init__(self) -> None:
        if not 0 <= self.reused_facades <= self.num_facades // 2:
            raise ValueError("reused_facades must be within 0..num_facades // 2")
        if self.num_facades < 2 or self.num_model_images < 2:
            raise ValueError("need at least 2 facades and 2 model images")

    def key(self) -> str:
        """Short stable hash of the spec (and of the generator's format version)."""
        text = json.dumps({"v": FORMAT_VERSION, **asdict(self)}, sort_keys=True)
        return hashlib.sha1(text.encode()).hexdigest()[:10]


@dataclass
class Scene:
    """A generated workspace; poses are COLMAP cam_from_world (x_cam = R x_world + t)."""

    root: Path
    images_dir: Path
    database: Path
    sparse: Path
    queries: list[Path]
    negatives: list[Path]
    gt_poses: dict[str, tuple[np.ndarray, np.ndarray]]
    intrinsics_file: Path
    gt_file: Path
    spec: SceneSpec = field(default_factory=SceneSpec)
    stats: dict = field(default_factory=dict)

    def gt_pose(self, name: str) -> np.ndarray:
        """The 3×4 cam_from_world of a query by file name."""
        rot, t = self.gt_poses[name]
        return np.hstack([rot, t[:, None]])


@dataclass(frozen=True)
class Pose:
    """cam_from_world rotation and translation."""

    R: np.ndarray
    t: np.ndarray

    @property
    def centre(self) -> np.ndarray:
        return -self.R.T @ self.t


@dataclass(frozen=True)
class Surface:
    """A textured rectangle: origin = top-left corner, u/v = texture column/row directions."""

    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    size: tuple[float, float]  # (width along u, height along v) in metres
    texture: int  # index into World.pyramids
    ppm: float
    shade: float = 1.0

    @property
    def normal(self) -> np.ndarray:
        """Front normal (towards the viewer)."""
        return np.cross(self.v, self.u)

    def corners(self) -> np.ndarray:
        w, h = self.size
        o, u, v = self.origin, self.u, self.v
        return np.stack([o, o + w * u, o + w * u + h * v, o + h * v])


@dataclass
class World:
    """Surfaces (index 0 is the ground), their texture pyramids and facade bookkeeping."""

    surfaces: list[Surface]
    pyramids: list[list[np.ndarray]]
    reused_from: dict[int, int]  # facade index -> facade index whose texture it copies

    @property
    def facades(self) -> list[Surface]:
        return self.surfaces[1:]


# ----------------------------------------------------------------------------- geometry


def intrinsics(spec: SceneSpec) -> np.ndarray:
    """Pinhole K with the principal point at the image centre (COLMAP pixel convention)."""
    return np.array([[spec.focal, 0, spec.width / 2], [0, spec.focal, spec.height / 2], [0, 0, 1]])


def look_at(centre: np.ndarray, target: np.ndarray, roll_deg: float = 0.0) -> Pose:
    """Camera at `centre` looking at `target`, world z up, optional roll about the axis."""
    f = target - centre
    f = f / np.linalg.norm(f)
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    R = np.stack([r, d, f])
    c, s = np.cos(np.radians(roll_deg)), np.sin(np.radians(roll_deg))
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ R
    return Pose(R, -R @ centre)


def _rot_z(v: np.ndarray, deg: float) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])


def _facade(centre_x: float, north: bool, setback: float, yaw: float, w: float, h: float):
    """Origin and axes of a facade on the north (facing -y) or south (facing +y) side."""
    y = (STREET_HALF_WIDTH + setback) * (1 if north else -1)
    u = _rot_z(np.array([1.0, 0.0, 0.0]) * (1 if north else -1), yaw)
    bottom_centre = np.array([centre_x, y, 0.0])
    origin = bottom_centre - u * w / 2 + np.array([0.0, 0.0, h])
    return origin, u, np.array([0.0, 0.0, -1.0])


def _reuse_pairs(n: int, reused: int) -> dict[int, int]:
    """Map each copying facade to a source facade as far away as possible (other row)."""
    dst = list(range(n - reused, n))
    free = [i for i in range(n - reused)]
    pairs = {}
    for j in dst:
        src = max(free, key=lambda i: (abs(i // 2 - j // 2), (i % 2) != (j % 2)))
        pairs[j] = src
        free.remove(src)
    return pairs


def _layout(spec: SceneSpec, seed: int) -> tuple[list[dict], dict[int, int]]:
    """Facade parameters (row, position, size) and the reuse map."""
    rng = np.random.default_rng([seed, 0])
    n = spec.num_facades
    pairs = _reuse_pairs(n, spec.reused_facades)
    dims = [(rng.uniform(10, 20), rng.uniform(12, 18)) for _ in range(n)]
    for j, src in pairs.items():
        dims[j] = dims[src]
    cursor = {True: 0.0, False: rng.uniform(-6, 6)}
    out = []
    for i in range(n):
        north = i % 2 == 0
        w, h = dims[i]
        cx = cursor[north] + w / 2
        cursor[north] += w + rng.uniform(0.5, 2.5)
        setback, yaw = rng.uniform(0, 3), rng.uniform(-8, 8)
        out.append(dict(cx=cx, north=north, setback=setback, yaw=yaw, w=w, h=h))
    return out, pairs


def _pyramid(tex: np.ndarray) -> list[np.ndarray]:
    """Box-filtered mip levels (exact 2x2 averages keep texel centres aligned)."""
    levels = [tex]
    while min(levels[-1].shape[:2]) >= 16:
        t = levels[-1]
        h, w = t.shape[0] // 2 * 2, t.shape[1] // 2 * 2
        levels.append(cv2.resize(t[:h, :w], (w // 2, h // 2), interpolation=cv2.INTER_AREA))
    return levels


def build_world(spec: SceneSpec, seed: int | None = None) -> World:
    """Facades, ground and textures of the scene for `seed` (default: spec.seed)."""
    seed = spec.seed if seed is None else seed
    params, pairs = _layout(spec, seed)
    light = np.array([0.5, -0.6, 0.6])
    xs = [p["cx"] for p in params]
    x0, x1 = min(xs) - 70, max(xs) + 70
    gw, gh = x1 - x0, 2 * STREET_HALF_WIDTH + 30
    gtex = textures.ground_texture(
        np.random.default_rng([seed, 1, 999]),
        int(gh * GROUND_PPM),
        int(gw * GROUND_PPM),
        GROUND_PPM,
    )
    ground_origin = np.array([x0, gh / 2, 0.0])
    ground = Surface(
        ground_origin, np.array([1.0, 0, 0]), np.array([0, -1.0, 0]), (gw, gh), 0, GROUND_PPM
    )
    surfaces, pyramids = [ground], [_pyramid(gtex)]
    tex_index: dict[int, int] = {}
    for i, p in enumerate(params):
        origin, u, v = _facade(p["cx"], p["north"], p["setback"], p["yaw"], p["w"], p["h"])
        src = pairs.get(i, i)
        if src not in tex_index:
            rng = np.random.default_rng([seed, 1, src])
            tex = textures.facade_texture(rng, p["w"], p["h"], FACADE_PPM, spec.motif_repeats)
            tex_index[src] = len(pyramids)
            pyramids.append(_pyramid(tex))
        shade = 0.8 + 0.25 * float(np.dot(np.cross(v, u), light) / np.linalg.norm(light))
        surfaces.append(Surface(origin, u, v, (p["w"], p["h"]), tex_index[src], FACADE_PPM, shade))
    return World(surfaces, pyramids, pairs)


# ----------------------------------------------------------------------------- rendering


def _pixel_grid(spec: SceneSpec, ss: int, step: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Normalized coordinates of the centres of every `step`-th supersampled pixel."""
    f, cx, cy = spec.focal, spec.width / 2, spec.height / 2
    cols = (np.arange(0, spec.width * ss, step, dtype=np.float32) + 0.5) / ss
    rows = (np.arange(0, spec.height * ss, step, dtype=np.float32) + 0.5) / ss
    return ((cols - cx) / f)[None, :], ((rows - cy) / f)[:, None]


def _intersect(surf: Surface, pose: Pose, xn: np.ndarray, yn: np.ndarray):
    """Depth, plane coordinates (a, b in metres) and validity of pixel rays on a surface."""
    R, C = pose.R, pose.centre
    n_c, u_c, v_c = R @ surf.normal, R @ surf.u, R @ surf.v
    o_c = R @ (surf.origin - C)
    on, ou, ov = float(o_c @ n_c), float(o_c @ u_c), float(o_c @ v_c)
    denom = (n_c[0] * xn + n_c[1] * yn + n_c[2]).astype(np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = on / denom
    a = s * (u_c[0] * xn + u_c[1] * yn + u_c[2]) - ou
    b = s * (v_c[0] * xn + v_c[1] * yn + v_c[2]) - ov
    w, h = surf.size
    valid = (s > 0.05) & (a >= 0) & (a < w) & (b >= 0) & (b < h)
    return s, a, b, valid


def _crop_box(surf: Surface, pose: Pose, spec: SceneSpec, ss: int, step: int = 8):
    """Bounding box (r0, r1, c0, c1) of a surface in the supersampled image, or None."""
    if float((pose.centre - surf.origin) @ surf.normal) <= 0:
        return None  # seen from behind
    xn, yn = _pixel_grid(spec, ss, step)
    valid = _intersect(surf, pose, xn, yn)[3]
    if not valid.any():
        return None
    rows, cols = np.flatnonzero(valid.any(1)), np.flatnonzero(valid.any(0))
    r0, r1 = max(0, (rows[0] - 1) * step), min(spec.height * ss, (rows[-1] + 2) * step)
    c0, c1 = max(0, (cols[0] - 1) * step), min(spec.width * ss, (cols[-1] + 2) * step)
    return r0, r1, c0, c1


def _mip_levels(a: np.ndarray, b: np.ndarray, ppm: float, nlev: int) -> np.ndarray:
    """Per-pixel mip level from the texel footprint of one pixel."""
    da_x, db_x = np.diff(a, axis=1, append=a[:, -1:]), np.diff(b, axis=1, append=b[:, -1:])
    da_y, db_y = np.diff(a, axis=0, append=a[-1:]), np.diff(b, axis=0, append=b[-1:])
    fp = ppm * np.sqrt(np.maximum(da_x**2 + db_x**2, da_y**2 + db_y**2))
    fp = np.nan_to_num(fp, nan=1.0, posinf=1e6)
    return np.clip(np.log2(np.maximum(fp, 1.0)), 0, nlev - 1).astype(np.float32)


def _sample(pyr: list[np.ndarray], a, b, ppm: float, valid: np.ndarray) -> np.ndarray:
    """Trilinear (mip-mapped) texture lookup at plane coordinates a, b (float32 BGR)."""
    level = _mip_levels(a, b, ppm, len(pyr))
    lv_valid = level[valid]
    lo, hi = int(np.floor(lv_valid.min())), int(np.ceil(lv_valid.max()))
    out = np.zeros(a.shape + (3,), np.float32)
    ax, bx = np.where(valid, a, 0) * ppm, np.where(valid, b, 0) * ppm
    for lv in range(lo, hi + 1):
        wgt = np.clip(1 - np.abs(level - lv), 0, 1)
        scale = 0.5**lv
        mx, my = (ax * scale - 0.5).astype(np.float32), (bx * scale - 0.5).astype(np.float32)
        img = cv2.remap(pyr[lv], mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
        out += wgt[..., None] * img.astype(np.float32)
    return out


def _sky(pose: Pose, xn: np.ndarray, yn: np.ndarray) -> np.ndarray:
    """A smooth, featureless sky gradient by ray elevation."""
    r = pose.R[:, 2].astype(np.float32)  # world z expressed in camera coordinates
    up = (r[0] * xn + r[1] * yn + r[2]) / np.sqrt(xn**2 + yn**2 + 1)
    t = np.clip(up * 2.0, 0, 1)[..., None]
    horizon, zenith = np.float32([228, 218, 210]), np.float32([205, 170, 135])
    return (1 - t) * horizon + t * zenith


def render(
    world: World, pose: Pose, spec: SceneSpec, ss: int = SUPERSAMPLE
) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free render: float32 BGR image (0..255) and depth (inf on sky) at spec size."""
    xn, yn = _pixel_grid(spec, ss)
    img = _sky(pose, xn, yn).astype(np.float32)
    zbuf = np.full(img.shape[:2], np.inf, np.float32)
    for surf in world.surfaces:
        box = _crop_box(surf, pose, spec, ss)
        if box is None:
            continue
        r0, r1, c0, c1 = box
        s, a, b, valid = _intersect(surf, pose, xn[:, c0:c1], yn[r0:r1])
        zc = zbuf[r0:r1, c0:c1]
        valid &= s < zc
        if not valid.any():
            continue
        col = _sample(world.pyramids[surf.texture], a, b, surf.ppm, valid) * surf.shade
        np.copyto(img[r0:r1, c0:c1], col, where=valid[..., None])
        np.copyto(zc, s, where=valid)
    out = cv2.resize(img, (spec.width, spec.height), interpolation=cv2.INTER_AREA)
    depth = zbuf.reshape(spec.height, ss, spec.width, ss).min(axis=(1, 3))
    return out, depth


def photometric(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per-image gain/bias and mild gaussian noise, rounded to uint8."""
    gain, bias = rng.uniform(0.9, 1.1), rng.uniform(-6, 6)
    noisy = img * gain + bias + rng.normal(0, 1.5, img.shape).astype(np.float32)
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)


def _nearest_hits(world: World, pose: Pose, xn: np.ndarray, yn: np.ndarray):
    """A z-buffer over the surfaces facing the camera, in order, on the rays (xn, yn): yields
    (surface index k, its plane coordinates a, b, the rays where k is the nearest so far)."""
    zbuf = np.full((yn.shape[0], xn.shape[1]), np.inf, np.float32)
    for k, surf in enumerate(world.surfaces):
        if float((pose.centre - surf.origin) @ surf.normal) <= 0:
            continue
        s, a, b, valid = _intersect(surf, pose, xn, yn)
        valid &= s < zbuf
        zbuf[valid] = s[valid]
        yield k, a, b, valid


def coverage(world: World, pose: Pose, spec: SceneSpec, step: int = 8) -> np.ndarray:
    """Fraction of the image showing each surface (coarse grid, index 0 = ground)."""
    xn, yn = _pixel_grid(spec, 1, step)
    label = np.full((yn.shape[0], xn.shape[1]), -1, np.int64)
    for k, _, _, nearest in _nearest_hits(world, pose, xn, yn):
        label[nearest] = k
    return np.bincount(label[label >= 0], minlength=len(world.surfaces)) / label.size


def facade_coverage(world: World, pose: Pose, spec: SceneSpec) -> float:
    """Fraction of the image covered by facades."""
    return float(coverage(world, pose, spec)[1:].sum())


# ----------------------------------------------------------------------------- cameras


def _view_of(world: World, k: int, rng, dist, yaw, look_h) -> Pose | None:
    """A camera at 1.6 m looking at facade k from distance/yaw, or None if off the street."""
    f = world.facades[k]
    w, h = f.size
    foot = f.origin + f.u * w * rng.uniform(0.25, 0.75) + f.v * h  # on the ground line
    n = f.normal
    d = rng.uniform(*dist)
    ang = np.radians(rng.uniform(*yaw))
    centre = foot + d * (np.cos(ang) * n + np.sin(ang) * f.u)
    centre[2] = CAMERA_HEIGHT + rng.normal(0, 0.05)
    if abs(centre[1]) > STREET_HALF_WIDTH - 1.0:
        return None
    target = foot + np.array([0, 0, rng.uniform(*look_h)])
    return look_at(centre, target, rng.normal(0, 1.0))


def _sample_views(world, spec, rng, count, min_cover, **kw) -> list[Pose]:
    """`count` views cycling over facades, each covering at least `min_cover` with facades."""
    poses: list[Pose] = []
    order = rng.permutation(len(world.facades))
    attempts = 0
    while len(poses) < count:
        k = int(order[len(poses) % len(order)])
        attempts += 1
        pose = _view_of(world, k, rng, **kw)
        if pose is not None and facade_coverage(world, pose, spec) >= min_cover:
            poses.append(pose)
        if attempts > 200 * count:
            raise RuntimeError("could not place cameras; check the spec")
    return poses


def model_views(world: World, spec: SceneSpec, seed: int) -> list[Pose]:
    """Model cameras: 8-25 m from their facade, yaw within ±35°."""
    rng = np.random.default_rng([seed, 2])
    return _sample_views(
        world, spec, rng, spec.num_model_images, 0.5, dist=(8, 25), yaw=(-35, 35), look_h=(3, 6)
    )


def _between(model: list[Pose], rng) -> tuple[np.ndarray, np.ndarray] | None:
    """Centre and look direction between two nearby model views."""
    i, j = rng.choice(len(model), size=2, replace=False)
    a, b = model[i], model[j]
    if np.linalg.norm(a.centre - b.centre) > 10 or a.R[2] @ b.R[2] < np.cos(np.radians(40)):
        return None
    w = rng.uniform(0.3, 0.7)
    centre = w * a.centre + (1 - w) * b.centre + np.append(rng.normal(0, 0.7, 2), 0)
    fwd = w * a.R[2] + (1 - w) * b.R[2]
    return centre, fwd / np.linalg.norm(fwd)


def unique_coverage(world: World, facade_cov: np.ndarray) -> float:
    """Image fraction showing facades whose texture appears only once in the scene."""
    copied = set(world.reused_from) | set(world.reused_from.values())
    return float(sum(c for k, c in enumerate(facade_cov) if k not in copied))


def _context_view(world: World, k: int, spec: SceneSpec, rng) -> Pose | None:
    """A view of reused facade k that also shows unique facades beside it."""
    w = world.facades[k].size[0]
    half_fov = np.arctan(spec.width / 2 / spec.focal)
    d = (w + 8) / 2 / np.tan(half_fov)
    pose = _view_of(world, k, rng, dist=(d - 2, d + 2), yaw=(-15, 15), look_h=(5, 7))
    if pose is None:
        return None
    cov = coverage(world, pose, spec)[1:]
    ok = cov[k] >= 0.25 and unique_coverage(world, cov) >= 0.12 and cov.sum() >= 0.55
    return pose if ok else None


def query_views(world: World, model: list[Pose], spec: SceneSpec, seed: int) -> list[Pose]:
    """Held-out views: first one per reused facade (context beside it), then in-between views."""
    rng = np.random.default_rng([seed, 3])
    poses: list[Pose] = []
    for k in list(world.reused_from)[: spec.num_queries]:
        for _ in range(500):
            p = _context_view(world, k, spec, rng)
            if p is not None:
                poses.append(p)
                break
    for _ in range(500 * max(1, spec.num_queries)):
        if len(poses) >= spec.num_queries:
            break
        mid = _between(model, rng)
        if mid is None:
            continue
        centre, fwd = mid
        centre[2] = CAMERA_HEIGHT
        pose = look_at(centre, centre + fwd, rng.normal(0, 1.0))
        near = min(np.linalg.norm(m.centre - centre) for m in model)
        cov = coverage(world, pose, spec)[1:]
        if near > 1.0 and cov.sum() >= 0.65 and unique_coverage(world, cov) >= 0.15:
            poses.append(pose)
    if len(poses) < spec.num_queries:
        raise RuntimeError("could not place query cameras")
    return poses


# ----------------------------------------------------------------------------- images


def final_image(world: World, pose: Pose, spec: SceneSpec, stream: int, index: int) -> np.ndarray:
    """The uint8 image as written: render plus photometric variation seeded per image."""
    img, _ = render(world, pose, spec)
    return photometric(img, np.random.default_rng([spec.seed, 4, stream, index]))


def write_png(path: Path, bgr: np.ndarray) -> None:
    """Write a BGR uint8 image as PNG through pycolmap.

    cv2.imwrite(PNG) and Python's zlib crash (double free) when pycolmap was imported before
    them; pycolmap's own writer works whatever the import order.
    """
    import pycolmap

    pycolmap.Bitmap.from_array(np.ascontiguousarray(bgr[..., ::-1])).write(str(path))


def _write_renders(world, poses, names, out_dir: Path, spec: SceneSpec, stream: int, report):
    """Render all views of one kind (stream 0 model, 1 queries, 2 negatives) to PNG files."""
    out_dir.mkdir(parents=True, exist_ok=True)
    for i, (pose, name) in enumerate(zip(poses, names, strict=True)):
        write_png(out_dir / name, final_image(world, pose, spec, stream, i))
        report((i + 1) / len(poses))


def rerender(spec: SceneSpec, name: str) -> tuple[np.ndarray, Pose, np.ndarray]:
    """Re-create one generated image by file name: (uint8 image, pose, noise-free depth)."""
    world, model, queries, neg_world, negatives = _plan(spec)
    kinds = (model, queries, negatives), (world, world, neg_world)
    groups = zip(image_names(spec), *kinds, strict=True)
    for stream, (names, poses, w) in enumerate(groups):
        if name in names:
            i = names.index(name)
            return final_image(w, poses[i], spec, stream, i), poses[i], render(w, poses[i], spec)[1]
    raise KeyError(name)


def _visible_cells(world: World, pose: Pose, spec: SceneSpec, cell: float = 1.5) -> set[int]:
    """Ids of the facade cells (cell x cell metres) visible in a view."""
    xn, yn = _pixel_grid(spec, 1, 8)
    ids = np.full((yn.shape[0], xn.shape[1]), -1, np.int64)
    for k, a, b, nearest in _nearest_hits(world, pose, xn, yn):
        cid = k * 1_000_000 + (a // cell).astype(np.int64) * 1000 + (b // cell).astype(np.int64)
        ids[nearest] = np.where(k > 0, cid, -1)[nearest]
    return set(np.unique(ids[ids >= 0]).tolist())


def overlap_pairs(world, poses, names, spec, min_overlap: float = 0.1) -> list[tuple[str, str]]:
    """Image pairs that see a common part of some facade (ground truth 'spatial' pairing)."""
    cells = [_visible_cells(world, p, spec) for p in poses]
    pairs = []
    for i in range(len(poses)):
        for j in range(i + 1, len(poses)):
            common = len(cells[i] & cells[j])
            if common >= max(4, min_overlap * min(len(cells[i]), len(cells[j]))):
                pairs.append((names[i], names[j]))
    return pairs


# ----------------------------------------------------------------------------- COLMAP model


def camera_params(spec: SceneSpec) -> list[float]:
    """PINHOLE fx, fy, cx, cy."""
    return [spec.focal, spec.focal, spec.width / 2, spec.height / 2]


def extract_and_match(database: Path, images_dir: Path, pairs_file: Path, spec: SceneSpec):
    """Default SIFT (first_octave -1, L1_ROOT) on CPU, one PINHOLE camera; match given pairs.

    The images are entered in the database first, in name order: COLMAP's extraction numbers
    them as its threads finish, and the triangulation's tracks depend on the numbering, so two
    builds of one scene differed by a few points (same SIFT, same matches)."""
    import pycolmap

    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = ",".join(repr(p) for p in camera_params(spec))
    with pycolmap.Database.open(database):
        pass  # created, for import_images
    names = sorted(p.name for p in Path(images_dir).iterdir() if p.is_file())
    pycolmap.import_images(database, images_dir, pycolmap.CameraMode.SINGLE, names, reader)
    pycolmap.extract_features(
        database,
        images_dir,
        camera_mode=pycolmap.CameraMode.SINGLE,
        reader_options=reader,
        extraction_options=pycolmap.FeatureExtractionOptions(),
        device=pycolmap.Device.cpu,
    )
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(pairs_file)
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = spec.seed
    pycolmap.match_image_pairs(
        database,
        pairing_options=pairing,
        verification_options=verification,
        device=pycolmap.Device.cpu,
    )


def _known_pose_reconstruction(database: Path, poses: dict[str, Pose]):
    """A Reconstruction with the database's cameras and images at their known poses."""
    import pycolmap

    rec = pycolmap.Reconstruction()
    with pycolmap.Database.open(database) as db:
        cameras, images = db.read_all_cameras(), db.read_all_images()
    for cam in cameras:
        rec.add_camera_with_trivial_rig(cam)
    for im in images:
        pose = poses[im.name]
        image = pycolmap.Image(name=im.name, camera_id=im.camera_id, image_id=im.image_id)
        cam_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(pose.R), pose.t)
        rec.add_image_with_trivial_frame(image, cam_from_world)
    return rec


def off_surface_points(world: World, xyz: np.ndarray, tol: float) -> np.ndarray:
    """Mask of points farther than `tol` metres from every surface (e.g. repeated-motif ghosts)."""
    best = np.full(len(xyz), np.inf)
    for s in world.surfaces:
        rel = xyz - s.origin
        a, b = rel @ s.u, rel @ s.v
        inside = (a >= -tol) & (a <= s.size[0] + tol) & (b >= -tol) & (b <= s.size[1] + tol)
        best = np.minimum(best, np.where(inside, np.abs(rel @ s.normal), np.inf))
    return best > tol


def triangulate(database, images_dir, out_dir: Path, poses: dict[str, Pose], world: World):
    """Triangulate from known poses, drop off-surface points, write the binary model."""
    import pycolmap

    out_dir.mkdir(parents=True, exist_ok=True)
    rec = _known_pose_reconstruction(database, poses)
    options = pycolmap.IncrementalPipelineOptions()
    options.random_seed = options.mapper.random_seed = options.triangulation.random_seed = 0
    rec = pycolmap.triangulate_points(rec, database, images_dir, out_dir, options=options)
    ids = np.array(list(rec.point3D_ids()), np.uint64)
    xyz = np.array([rec.points3D[int(i)].xyz for i in ids]).reshape(-1, 3)
    bad = ids[off_surface_points(world, xyz, tol=0.25)]
    for pid in bad:
        rec.delete_point3D(int(pid))
    rec.write_binary(str(out_dir))
    return rec, len(bad)


def model_stats(rec) -> dict:
    """Images, points, observations, track lengths and reprojection error of a model."""
    lengths = np.array([p.track.length() for p in rec.points3D.values()])
    return {
        "images": rec.num_reg_images(),
        "points": rec.num_points3D(),
        "observations": rec.compute_num_observations(),
        "mean_track_length": rec.compute_mean_track_length(),
        "frac_points_3plus_views": float((lengths >= 3).mean()) if len(lengths) else 0.0,
        "mean_reprojection_error": rec.compute_mean_reprojection_error(),
    }


# ----------------------------------------------------------------------------- files


def write_poses(path: Path, poses: dict[str, Pose]) -> None:
    """hloc pose file: 'name qw qx qy qz tx ty tz' (cam_from_world)."""
    import pycolmap

    lines = []
    for name, p in poses.items():
        x, y, z, w = pycolmap.Rotation3d(p.R).quat
        vals = [w, x, y, z, *p.t]
        lines.append(" ".join([name, *(repr(float(v)) for v in vals)]))
    path.write_text("\n".join(lines) + "\n")


def read_poses(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Read an hloc pose file into name -> (R, t)."""
    import pycolmap

    out = {}
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        name, *vals = line.split()
        qw, qx, qy, qz, tx, ty, tz = map(float, vals)
        R = pycolmap.Rotation3d(np.array([qx, qy, qz, qw])).matrix()
        out[name] = (np.asarray(R), np.array([tx, ty, tz]))
    return out


def write_intrinsics(path: Path, names: list[str], spec: SceneSpec) -> None:
    """hloc query list with intrinsics: 'name PINHOLE w h fx fy cx cy'."""
    params = " ".join(repr(float(p)) for p in camera_params(spec))
    lines = [f"{n} PINHOLE {spec.width} {spec.height} {params}" for n in names]
    path.write_text("\n".join(lines) + "\n")


def load_scene(root: Path | str) -> Scene:
    """Read back a completely generated scene (raises if scene.json is missing/incomplete)."""
    root = Path(root)
    meta = json.loads((root / "scene.json").read_text())
    if not meta.get("complete"):
        raise FileNotFoundError(f"{root} holds no complete scene")
    gt_file = root / "queries_gt.txt"
    return Scene(
        root=root,
        images_dir=root / "images",
        database=root / "database.db",
        sparse=root / "sparse" / "0",
        queries=[root / "queries" / n for n in meta["queries"]],
        negatives=[root / "negatives" / n for n in meta["negatives"]],
        gt_poses=read_poses(gt_file),
        intrinsics_file=root / "queries_intrinsics.txt",
        gt_file=gt_file,
        spec=SceneSpec(**meta["spec"]),
        stats=meta.get("stats", {}),
    )


def _is_complete(root: Path, spec: SceneSpec) -> bool:
    try:
        meta = json.loads((root / "scene.json").read_text())
    except (OSError, ValueError):
        return False
    return bool(meta.get("complete")) and meta.get("key") == spec.key()


def _looks_like_scene(root: Path) -> bool:
    """Only folders we could have made (or empty ones) may be replaced."""
    return (
        not any(root.iterdir())
        or (root / "scene.json").exists()
        or ((root / "database.db").exists() and (root / "images").is_dir())
    )


def _clean_stale_partials(root: Path) -> None:
    """Remove temp folders left by killed runs (their pid no longer exists)."""
    for p in root.parent.glob(f".{root.name}.partial-*"):
        try:
            os.kill(int(p.name.rsplit("-", 1)[1]), 0)
        except (ValueError, ProcessLookupError):
            shutil.rmtree(p, ignore_errors=True)
        except PermissionError:
            pass


# ----------------------------------------------------------------------------- generation


@functools.lru_cache(maxsize=2)
def _plan(spec: SceneSpec):
    """Worlds and poses of everything to render (pure function of the spec; cached)."""
    world = build_world(spec)
    model = model_views(world, spec, spec.seed)
    queries = query_views(world, model, spec, spec.seed)
    neg_seed = spec.seed + NEGATIVE_SEED_OFFSET
    neg_world = build_world(spec, seed=neg_seed)
    rng = np.random.default_rng([neg_seed, 5])
    negatives = _sample_views(
        neg_world, spec, rng, spec.num_negatives, 0.6, dist=(8, 22), yaw=(-30, 30), look_h=(3, 6)
    )
    return world, model, queries, neg_world, negatives


def image_names(spec: SceneSpec) -> tuple[list[str], list[str], list[str]]:
    """File names of model images, queries and negatives."""
    return (
        [f"img_{i:03d}.png" for i in range(spec.num_model_images)],
        [f"q{i}.png" for i in range(spec.num_queries)],
        [f"neg{i}.png" for i in range(spec.num_negatives)],
    )


def _generate_into(tmp: Path, spec: SceneSpec, progress: Progress) -> dict:
    """All generation steps into folder `tmp`; returns the stats."""
    times: dict[str, float] = {}
    t0 = time.perf_counter()
    progress("textures", 0.0)
    world, model, queries, neg_world, negatives = _plan(spec)
    m_names, q_names, n_names = image_names(spec)
    times["plan"] = time.perf_counter() - t0
    n_render = len(model) + len(queries) + len(negatives)

    def stage(name, lo, hi):
        return lambda f: progress(name, lo + f * (hi - lo))

    _write_renders(world, model, m_names, tmp / "images", spec, 0, stage("render", 0.05, 0.25))
    _write_renders(world, queries, q_names, tmp / "queries", spec, 1, stage("render", 0.25, 0.28))
    _write_renders(neg_world, negatives, n_names, tmp / "negatives", spec, 2, lambda f: None)
    times["render"] = time.perf_counter() - t0 - times["plan"]
    log.info("rendered %d images in %.1f s", n_render, times["render"])

    pairs = overlap_pairs(world, model, m_names, spec)
    (tmp / "pairs.txt").write_text("".join(f"{a} {b}\n" for a, b in pairs))
    progress("features", 0.3)
    t1 = time.perf_counter()
    extract_and_match(tmp / "database.db", tmp / "images", tmp / "pairs.txt", spec)
    times["features_matching"] = time.perf_counter() - t1
    log.info("features + %d pairs matched in %.1f s", len(pairs), times["features_matching"])

    progress("triangulation", 0.9)
    t1 = time.perf_counter()
    poses = dict(zip(m_names, model, strict=True))
    rec, removed = triangulate(
        tmp / "database.db", tmp / "images", tmp / "sparse" / "0", poses, world
    )
    times["triangulation"] = time.perf_counter() - t1

    write_poses(tmp / "queries_gt.txt", dict(zip(q_names, queries, strict=True)))
    write_poses(tmp / "model_gt.txt", poses)
    write_intrinsics(tmp / "queries_intrinsics.txt", q_names, spec)
    write_intrinsics(tmp / "negatives_intrinsics.txt", n_names, spec)
    stats = model_stats(rec)
    stats.update(pairs=len(pairs), removed_off_surface=removed, seconds=times)
    stats["seconds"]["total"] = time.perf_counter() - t0
    return stats


def generate_scene(
    root: Path | str, spec: SceneSpec = SceneSpec(), progress: Progress | None = None
) -> Scene:
    """Generate (or reuse, if complete with the same spec) the scene in `root`.

    progress(stage, fraction) gets the overall fraction done in [0, 1].
    """
    import pycolmap

    root = Path(root).expanduser().absolute()
    if _is_complete(root, spec):
        log.info("reusing scene %s", root)
        return load_scene(root)
    if root.exists() and not _looks_like_scene(root):
        raise FileExistsError(f"{root} exists and is not a cwloc scene folder; not replacing it")
    report = progress or (lambda stage, fraction: None)
    root.parent.mkdir(parents=True, exist_ok=True)
    _clean_stale_partials(root)
    tmp = root.parent / f".{root.name}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    level = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = max(level, 2)
    try:
        stats = _generate_into(tmp, spec, report)
        q_names, n_names = image_names(spec)[1:]
        meta = dict(
            format=FORMAT_VERSION,
            key=spec.key(),
            spec=asdict(spec),
            stats=stats,
            queries=q_names,
            negatives=n_names,
            complete=True,
        )
        (tmp / "scene.json").write_text(json.dumps(meta, indent=1))
        if root.exists():
            shutil.rmtree(root)
        tmp.rename(root)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    finally:
        pycolmap.logging.minloglevel = level
    log.info("scene %s: %s", root, {k: v for k, v in stats.items() if k != "seconds"})
    report("done", 1.0)
    return load_scene(root)


def default_cache_dir(spec: SceneSpec) -> Path:
    """$CWLOC_CACHE/scenes/<name>-<key> or ~/.cache/cwloc/scenes/<name>-<key>."""
    base = Path(os.environ.get("CWLOC_CACHE", Path.home() / ".cache" / "cwloc"))
    return base / "scenes" / f"{spec.name}-{spec.key()}"


def demo_scene(cache_root: Path | None = None, spec: SceneSpec = SceneSpec()) -> Scene:
    """The default scene, generated once and cached (cache_root/<name>-<key> if given)."""
    root = default_cache_dir(spec) if cache_root is None else Path(cache_root)
    if cache_root is not None:
        root = root / f"{spec.name}-{spec.key()}"
    return generate_scene(root, spec)


def facade_only_views(spec: SceneSpec, out_dir: Path, per_facade: int = 1, seed: int = 5):
    """Photos that see nothing but one reused facade (ambiguous by construction), for each
    facade whose texture appears twice: {file name: Pose}, images written to ``out_dir``."""
    world = _plan(spec)[0]
    copied = sorted(set(world.reused_from) | set(world.reused_from.values()))
    rng = np.random.default_rng([spec.seed, seed])
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    views: dict[str, Pose] = {}
    for k in copied:
        f = world.facades[k]
        w, h = f.size
        for _ in range(400):
            if sum(n.startswith(f"facade{k}_") for n in views) >= per_facade:
                break
            foot = f.origin + f.u * w * rng.uniform(0.35, 0.65) + f.v * h
            ang = np.radians(rng.uniform(-20, 20))
            centre = foot + rng.uniform(5, 8) * (np.cos(ang) * f.normal + np.sin(ang) * f.u)
            centre[2] = CAMERA_HEIGHT
            pose = look_at(centre, foot + np.array([0, 0, rng.uniform(4, 6)]))
            cov = coverage(world, pose, spec)[1:]
            if cov[k] > 0.85 and cov.sum() - cov[k] < 0.02:
                name = f"facade{k}_{len(views)}.png"
                write_png(out_dir / name, final_image(world, pose, spec, 7, len(views)))
                views[name] = pose
    return views
