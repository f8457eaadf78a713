"""Synthetic tabletop scenes with exact ground truth, rendered by Open3D ray casting.

World frame = table frame (GraspNet-like): z up, table top at z = 0, table centre at the origin.
A scene is a textured table, 5-10 textured primitives resting on it (boxes, upright and lying cylinders,
spheres, cones, tori) and a textured room around it (floor, walls, ceiling) so every pixel has a
finite depth. Cameras sit on an arc / hemisphere 0.4-0.8 m from the table centre looking at it, as
GraspNet's arm-mounted RealSense does, with GraspNet's RealSense D435 intrinsics rescaled from
1280x720 to MASt3R's working resolution 512x288.

Everything is derived from one integer seed (numpy ``default_rng``) and is deterministic.

Rendering: one ``o3d.t.geometry.RaycastingScene`` holds all meshes; rays through pixel centres are
``R_world_cam @ K^-1 [u, v, 1]`` (z = 1 in the camera frame), so Open3D's ``t_hit`` (in units of the
ray direction's length) *is* the z-depth. Colour = procedural texture evaluated at the 3D hit point
(in the object's own frame, so it is glued to the surface and identical in every view) times
Lambertian shading with a directional light and cast shadows (view independent, as stereo assumes).
Instance ids map Open3D geometry ids to 0 (table and room) or k > 0 (object k).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import open3d as o3d

from mg_factor.errors import InputError
from mg_factor.geometry import look_at, pixel_rays
from mg_factor.types import Scene, View, pixel_grid

# GraspNet-1Billion RealSense D435 colour intrinsics at 1280 x 720 (camK.npy of the realsense folder).
REALSENSE_FX, REALSENSE_FY = 927.16973877, 927.36688232
REALSENSE_CX, REALSENSE_CY = 651.31506348, 349.62133789
REALSENSE_WH = (1280, 720)

OBJECT_KINDS = ("box", "cylinder", "lying_cylinder", "sphere", "cone", "torus")


@dataclass(frozen=True)
class SyntheticSceneConfig:
    """Scene generator settings. Lengths in metres, angles in degrees, ranges are (min, max) inclusive."""

    n_views: int = 5
    """Number of rendered views (paper: N = 5). Default 5."""
    width: int = 512
    """Image width in pixels. Default 512 (MASt3R working resolution, 1280 / 2.5)."""
    height: int = 288
    """Image height in pixels. Default 288 (720 / 2.5)."""
    source_intrinsics: tuple[float, float, float, float] = (REALSENSE_FX, REALSENSE_FY, REALSENSE_CX, REALSENSE_CY)
    """(fx, fy, cx, cy) in pixels at ``source_size_wh``; rescaled to (width, height) with the pixel-centre
    convention cx' = (cx + 0.5) * s - 0.5. Default: GraspNet RealSense D435 at 1280x720."""
    source_size_wh: tuple[int, int] = REALSENSE_WH
    """(width, height) in pixels at which ``source_intrinsics`` hold. Default (1280, 720)."""
    distance_range_m: tuple[float, float] = (0.4, 0.8)
    """Camera distance from the look-at point, metres, uniform per view. Default (0.4, 0.8)."""
    elevation_range_deg: tuple[float, float] = (30.0, 70.0)
    """Camera elevation above the table plane, degrees, uniform per view. Default (30, 70)."""
    azimuth_spread_deg: float = 150.0
    """Views are spread evenly over an azimuth arc of this width (random arc centre), degrees. Default 150."""
    azimuth_jitter_deg: float = 10.0
    """Uniform +- jitter added to each view's azimuth, degrees. Default 10."""
    lookat_jitter_m: float = 0.03
    """Uniform +- jitter (x, y; z at half) of each view's look-at point around the table centre, m. Default 0.03."""
    roll_jitter_deg: float = 3.0
    """Uniform +- camera roll about its optical axis (0 = world +z exactly 'up' in the image), deg. Default 3."""
    n_objects_range: tuple[int, int] = (5, 10)
    """Number of objects, uniform integer in the inclusive range. Default (5, 10)."""
    object_size_range_m: tuple[float, float] = (0.03, 0.12)
    """Largest dimension of each object, metres, uniform. Default (0.03, 0.12)."""
    object_kinds: tuple[str, ...] = OBJECT_KINDS
    """Primitive kinds drawn uniformly. Default all of ``OBJECT_KINDS``."""
    placement_half_extent_m: tuple[float, float] = (0.2, 0.15)
    """Objects' centres lie in [-hx, hx] x [-hy, hy] on the table, metres. Default (0.2, 0.15)."""
    min_gap_m: float = 0.005
    """Minimum gap between objects' bounding footprint circles (so they never intersect), m. Default 0.005."""
    table_size_m: tuple[float, float] = (1.4, 1.0)
    """Table top size along world x and y, metres. Default (1.4, 1.0)."""
    table_thickness_m: float = 0.04
    """Table top thickness (the slab spans z in [-thickness, 0]), metres. Default 0.04."""
    room_half_size_m: float = 2.0
    """The room's walls are at x, y = +- this, metres. Default 2.0."""
    floor_z_m: float = -0.75
    """Room floor height, metres. Default -0.75."""
    ceiling_z_m: float = 1.75
    """Room ceiling height, metres. Default 1.75."""
    texture_min_wavelength_m: float = 0.004
    """Shortest wavelength of the objects' / table's procedural textures, metres (about 2.5 px at 0.6 m and
    512x288). Default 0.004."""
    light_dir_world: tuple[float, float, float] = (0.3, -0.4, 1.0)
    """Direction *towards* the directional light in world coordinates (normalised). Default (0.3, -0.4, 1)."""
    ambient: float = 0.35
    """Ambient share of the shading in [0, 1] (shadowed surfaces get only this). Default 0.35."""
    shadows: bool = True
    """Cast shadows of the table and objects (one extra ray per pixel). Default True."""
    mesh_resolution: int = 48
    """Tessellation of curved primitives (segments around the axis). Default 48."""

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsics at (width, height)."""
        fx, fy, cx, cy = self.source_intrinsics
        return rescale_intrinsics(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), self.source_size_wh,
                                  (self.width, self.height))


@dataclass(frozen=True)
class SyntheticScene:
    """A rendered synthetic scene and its ground truth.

    Attributes:
        scene: the views (rgb, K, T_world_cam, exact z-depth with ``depth_is_exact=True``, instance ids:
            0 = table / room, k > 0 = object k).
        mesh: table + objects in the world frame (legacy TriangleMesh; the room is left out so that
            ground-truth clouds sampled from it are the tabletop).
        background_mesh: the room (floor, walls, ceiling) in the world frame.
        object_meshes: each object's mesh in the world frame (same order as ``object_ids``).
        object_ids: instance ids of the objects, (1, ..., n).
        object_kinds: kind of each object (same order as ``object_ids``).
        seed: the generator seed.
        config: the generator settings.
    """

    scene: Scene
    mesh: o3d.geometry.TriangleMesh
    background_mesh: o3d.geometry.TriangleMesh
    object_meshes: tuple[o3d.geometry.TriangleMesh, ...]
    object_ids: tuple[int, ...]
    object_kinds: tuple[str, ...]
    seed: int
    config: SyntheticSceneConfig


# --------------------------------------------------------------------------- intrinsics
def rescale_intrinsics(K: np.ndarray, from_wh: tuple[int, int], to_wh: tuple[int, int]) -> np.ndarray:
    """Intrinsics for an image resized from ``from_wh`` to ``to_wh`` (pixel centres at integers).

    The continuous image coordinate x + 0.5 scales by s, so cx' = (cx + 0.5) s - 0.5 and fx' = fx s.
    """
    sx, sy = to_wh[0] / from_wh[0], to_wh[1] / from_wh[1]
    K = np.asarray(K, dtype=np.float64)
    out = K.copy()
    out[0, 0], out[0, 1], out[0, 2] = K[0, 0] * sx, K[0, 1] * sx, (K[0, 2] + 0.5) * sx - 0.5
    out[1, 1], out[1, 2] = K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
    return out


# --------------------------------------------------------------------------- cameras
def sample_camera_poses(rng: np.random.Generator, config: SyntheticSceneConfig) -> list[np.ndarray]:
    """T_world_cam of each view: evenly spread azimuths on an arc, random distance/elevation/look-at/roll."""
    n = config.n_views
    az0 = rng.uniform(0, 2 * np.pi)
    frac = (np.arange(n) / (n - 1) - 0.5) if n > 1 else np.zeros(1)
    out = []
    for k in range(n):
        az = az0 + np.deg2rad(config.azimuth_spread_deg * frac[k]
                              + rng.uniform(-config.azimuth_jitter_deg, config.azimuth_jitter_deg))
        el = np.deg2rad(rng.uniform(*config.elevation_range_deg))
        dist = rng.uniform(*config.distance_range_m)
        j = config.lookat_jitter_m
        target = np.array([rng.uniform(-j, j), rng.uniform(-j, j), rng.uniform(0, j / 2)])
        center = target + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        roll = np.deg2rad(rng.uniform(-config.roll_jitter_deg, config.roll_jitter_deg))
        out.append(look_at(center, target, roll_rad=roll))
    return out


# --------------------------------------------------------------------------- textures
@dataclass(frozen=True)
class _Texture:
    """Procedural albedo glued to a surface: evaluated at points in the owner's local frame."""

    kind: str                    # "noise", "checker", "stripes", "wood", "room"
    colors: np.ndarray           # 2 x 3 albedo in [0, 1]
    dirs: np.ndarray             # M x 3 wave vectors (rad / m) of the noise sum
    phases: np.ndarray           # M
    amps: np.ndarray             # M
    param: float                 # checker cell (m) / stripe wavelength (m)
    stripe_dir: np.ndarray       # 3
    T_local_world: np.ndarray    # 4 x 4

    def __call__(self, p_world: np.ndarray) -> np.ndarray:
        p = _rigid(self.T_local_world, p_world)
        # sum of plane waves, written out (float32, no tall-skinny BLAS): roughly N(0, 1)
        p32, d = p.astype(np.float32), self.dirs.astype(np.float32)
        arg = p32[:, :1] * d[:, 0] + p32[:, 1:2] * d[:, 1] + p32[:, 2:] * d[:, 2] + self.phases.astype(np.float32)
        noise = (np.sin(arg, out=arg) * self.amps.astype(np.float32)).sum(axis=1).astype(np.float64)
        if self.kind == "checker":
            c = np.floor(p / self.param).astype(np.int64).sum(axis=1) % 2
            t = 0.15 + 0.7 * c + 0.12 * noise
        elif self.kind == "stripes":
            t = 0.5 + 0.4 * np.sin(2 * np.pi * (p @ self.stripe_dir) / self.param) + 0.12 * noise
        elif self.kind == "wood":
            t = 0.5 + 0.3 * np.sin(2 * np.pi * (p @ self.stripe_dir + 0.004 * noise) / self.param) + 0.15 * noise
        else:  # noise, room
            t = 0.5 + 0.5 * np.tanh(0.9 * noise)
        t = np.clip(t, 0.0, 1.0)[:, None]
        return (1 - t) * self.colors[0] + t * self.colors[1]


def _rigid(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to N x 3 points, written out per row (tall-skinny BLAS is slow here)."""
    out = np.empty(p.shape, dtype=np.float64)
    for r in range(3):
        out[:, r] = p[:, 0] * T[r, 0] + p[:, 1] * T[r, 1] + p[:, 2] * T[r, 2] + T[r, 3]
    return out


def _random_texture(rng: np.random.Generator, kind: str, T_local_world: np.ndarray, min_wl: float,
                    max_wl: float, n_waves: int = 24) -> _Texture:
    # Sum of random plane waves with log-uniform wavelengths: band-limited 3D "colour noise".
    wl = np.exp(rng.uniform(np.log(min_wl), np.log(max_wl), n_waves))
    d = rng.normal(size=(n_waves, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    amps = rng.uniform(0.5, 1.0, n_waves)
    amps *= np.sqrt(2.0) / np.linalg.norm(amps)  # unit variance of the sum
    hue = rng.uniform(0, 1, 2)
    colors = np.stack([_hsv(hue[0], rng.uniform(0.3, 0.9), rng.uniform(0.15, 0.45)),
                       _hsv(hue[1], rng.uniform(0.2, 0.8), rng.uniform(0.65, 1.0))])
    sd = rng.normal(size=3)
    sd /= np.linalg.norm(sd)
    param = rng.uniform(0.008, 0.025) if kind == "checker" else rng.uniform(0.006, 0.02)
    return _Texture(kind, colors, d * (2 * np.pi / wl)[:, None], rng.uniform(0, 2 * np.pi, n_waves), amps,
                    param, sd, T_local_world)


def _hsv(h: float, s: float, v: float) -> np.ndarray:
    k = (np.array([5.0, 3.0, 1.0]) + h * 6) % 6
    return v - v * s * np.clip(np.minimum(k, 4 - k), 0, 1)


# --------------------------------------------------------------------------- geometry
@dataclass(frozen=True)
class _Part:
    mesh: o3d.geometry.TriangleMesh
    instance_id: int
    texture: _Texture
    kind: str


def _place_objects(rng: np.random.Generator, config: SyntheticSceneConfig) -> list[_Part]:
    lo, hi = config.n_objects_range
    n = int(rng.integers(lo, hi + 1))
    hx, hy = config.placement_half_extent_m
    placed: list[tuple[float, float, float]] = []  # x, y, footprint radius
    parts = []
    res = config.mesh_resolution
    for k in range(n):
        kind = config.object_kinds[int(rng.integers(len(config.object_kinds)))]
        size = rng.uniform(*config.object_size_range_m)
        for attempt in range(200):
            if attempt and attempt % 50 == 0:
                size = max(config.object_size_range_m[0], 0.8 * size)  # crowded table: shrink
            mesh, radius = _make_primitive(rng, kind, size, res)
            x, y = rng.uniform(-hx, hx), rng.uniform(-hy, hy)
            if all(np.hypot(x - px, y - py) >= radius + pr + config.min_gap_m for px, py, pr in placed):
                break
        else:
            continue  # no room left for this one
        yaw = rng.uniform(0, 2 * np.pi)
        T = np.eye(4)
        T[:3, :3] = o3d.geometry.get_rotation_matrix_from_xyz((0.0, 0.0, yaw))
        T[:3, 3] = (x, y, 0.0)
        mesh.transform(T)
        placed.append((x, y, radius))
        tex_kind = ("noise", "checker", "stripes")[int(rng.integers(3))]
        tex = _random_texture(rng, tex_kind, np.linalg.inv(T), config.texture_min_wavelength_m, 0.06)
        parts.append(_Part(mesh, len(parts) + 1, tex, kind))
    return parts


def _make_primitive(rng: np.random.Generator, kind: str, size: float, res: int):
    """Mesh in its local frame resting on z = 0 (centred on the z axis) and its footprint radius."""
    G = o3d.geometry.TriangleMesh
    if kind == "box":
        e = np.array([size, rng.uniform(0.3, 1.0) * size, rng.uniform(0.3, 1.0) * size])
        e = rng.permutation(e)
        m = G.create_box(*e)
        m.translate((-e[0] / 2, -e[1] / 2, 0.0))
        return m, 0.5 * float(np.hypot(e[0], e[1]))
    if kind == "cylinder":
        h, r = (size, rng.uniform(0.25, 0.5) * size) if rng.uniform() < 0.5 else (rng.uniform(0.4, 1) * size, size / 2)
        m = G.create_cylinder(r, h, res, 2)
        m.translate((0.0, 0.0, h / 2))
        return m, r
    if kind == "lying_cylinder":
        h, r = size, rng.uniform(0.2, 0.45) * size
        m = G.create_cylinder(r, h, res, 2)
        m.rotate(o3d.geometry.get_rotation_matrix_from_xyz((np.pi / 2, 0.0, 0.0)), center=(0, 0, 0))
        m.translate((0.0, 0.0, r))
        return m, float(np.hypot(r, h / 2))
    if kind == "sphere":
        r = size / 2
        m = G.create_sphere(r, res // 2)
        m.translate((0.0, 0.0, r))
        return m, r
    if kind == "cone":
        r, h = rng.uniform(0.3, 0.5) * size, size
        if rng.uniform() < 0.5:
            r, h = size / 2, rng.uniform(0.5, 1.0) * size
        return G.create_cone(r, h, res, 2), r
    if kind == "torus":
        tube = rng.uniform(0.12, 0.22) * size
        m = G.create_torus(size / 2 - tube, tube, res, res // 2)
        m.translate((0.0, 0.0, tube))
        return m, size / 2
    raise InputError(f"SyntheticSceneConfig: field 'object_kinds' has unknown kind '{kind}', "
                     f"choose from {OBJECT_KINDS}")


def _table_and_room(rng: np.random.Generator, config: SyntheticSceneConfig) -> tuple[_Part, _Part]:
    G = o3d.geometry.TriangleMesh
    tx, ty = config.table_size_m
    th = config.table_thickness_m
    table = G.create_box(tx, ty, th)
    table.translate((-tx / 2, -ty / 2, -th))
    wood = _random_texture(rng, "wood", np.eye(4), config.texture_min_wavelength_m, 0.05)
    R = config.room_half_size_m
    room = G.create_box(2 * R, 2 * R, config.ceiling_z_m - config.floor_z_m)
    room.translate((-R, -R, config.floor_z_m))
    walls = _random_texture(rng, "room", np.eye(4), 0.02, 0.4)
    return _Part(table, 0, wood, "table"), _Part(room, 0, walls, "room")


# --------------------------------------------------------------------------- rendering
class _Renderer:
    """Open3D ray caster over a list of parts, with per-part texture and instance id."""

    def __init__(self, parts: list[_Part], config: SyntheticSceneConfig):
        self.rc = o3d.t.geometry.RaycastingScene()
        gids = [self.rc.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(p.mesh)) for p in parts]
        self.parts = {g: p for g, p in zip(gids, parts)}
        self.room_gid = next(g for g, p in self.parts.items() if p.kind == "room")
        self.light = np.asarray(config.light_dir_world, float) / np.linalg.norm(config.light_dir_world)
        self.config = config

    def render(self, K: np.ndarray, T_world_cam: np.ndarray, hw: tuple[int, int]):
        H, W = hw
        rays_cam = pixel_rays(pixel_grid(H, W), K).reshape(-1, 3)
        R = np.eye(4)
        R[:3, :3] = T_world_cam[:3, :3]
        d_world = _rigid(R, rays_cam)  # z = 1 in camera: t_hit is the z-depth
        o = np.broadcast_to(T_world_cam[:3, 3], d_world.shape)
        hit = self.rc.cast_rays(o3d.core.Tensor(np.hstack([o, d_world]).astype(np.float32)))
        t = hit["t_hit"].numpy().astype(np.float64)
        gid = hit["geometry_ids"].numpy().astype(np.int64)
        normal = hit["primitive_normals"].numpy().astype(np.float64)
        if not np.all(np.isfinite(t)):
            raise InputError(f"synthetic render: {int(np.sum(~np.isfinite(t)))} rays left the room; "
                             "increase room_half_size_m or move the cameras inside")
        p = o + t[:, None] * d_world
        normal /= np.linalg.norm(normal, axis=1, keepdims=True)
        flip = np.sum(normal * d_world, axis=1) > 0
        normal[flip] *= -1
        albedo = np.zeros((len(t), 3))
        inst = np.zeros(len(t), dtype=np.int32)
        for g, part in self.parts.items():
            sel = gid == g
            if np.any(sel):
                albedo[sel] = part.texture(p[sel])
                inst[sel] = part.instance_id
        lam = np.clip(normal @ self.light, 0.0, 1.0)
        if self.config.shadows:
            lit = lam > 0
            so = p[lit] + 1e-4 * normal[lit]
            sh = self.rc.cast_rays(o3d.core.Tensor(
                np.hstack([so, np.broadcast_to(self.light, so.shape)]).astype(np.float32)))
            sg = sh["geometry_ids"].numpy().astype(np.int64)
            blocked = np.isfinite(sh["t_hit"].numpy()) & (sg != self.room_gid)
            lam_lit = lam[lit]
            lam_lit[blocked] = 0.0
            lam[lit] = lam_lit
        a = self.config.ambient
        rgb = np.clip(albedo * (a + (1 - a) * lam)[:, None] * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return rgb.reshape(H, W, 3), t.reshape(H, W).astype(np.float32), inst.reshape(H, W)


# --------------------------------------------------------------------------- public entry
def make_tabletop_scene(seed: int = 0, config: SyntheticSceneConfig = SyntheticSceneConfig()) -> SyntheticScene:
    """Generate and render a seeded synthetic tabletop scene (deterministic for a given seed and config)."""
    _check_config(config)
    rng = np.random.default_rng([int(seed), 0x5CE4E])
    table, room = _table_and_room(rng, config)
    objects = _place_objects(rng, config)
    poses = sample_camera_poses(rng, config)
    renderer = _Renderer([table, room, *objects], config)
    K = config.K
    views = []
    for k, T in enumerate(poses):
        rgb, depth, inst = renderer.render(K, T, (config.height, config.width))
        views.append(View(f"{k:04d}", rgb, K, T, depth=depth, instance_ids=inst, depth_is_exact=True))
    mesh = o3d.geometry.TriangleMesh()
    for part in [table, *objects]:
        mesh += part.mesh
    scene = Scene(f"synthetic_{seed}", tuple(views), f"synthetic(seed={seed})")
    return SyntheticScene(scene, mesh, room.mesh, tuple(p.mesh for p in objects), tuple(p.instance_id for p in objects),
                          tuple(p.kind for p in objects), int(seed), config)


def _check_config(c: SyntheticSceneConfig) -> None:
    def bad(name, why):
        raise InputError(f"SyntheticSceneConfig: field '{name}' {why}")
    if c.n_views < 1:
        bad("n_views", f"must be >= 1, got {c.n_views}")
    if c.width < 8 or c.height < 8:
        bad("width/height", f"must be >= 8 px, got {c.width}x{c.height}")
    for name in ("distance_range_m", "elevation_range_deg", "n_objects_range", "object_size_range_m"):
        lo, hi = getattr(c, name)
        if lo > hi or lo < 0:
            bad(name, f"must be (min, max) with 0 <= min <= max, got {(lo, hi)}")
    if c.elevation_range_deg[1] >= 90:
        bad("elevation_range_deg", "must stay below 90 deg (camera 'up' is world +z)")
    if c.distance_range_m[1] * 1.05 >= c.room_half_size_m or c.distance_range_m[1] >= c.ceiling_z_m:
        bad("distance_range_m", "puts cameras outside the room; raise room_half_size_m / ceiling_z_m")
    for k in c.object_kinds:
        if k not in OBJECT_KINDS:
            bad("object_kinds", f"has unknown kind '{k}', choose from {OBJECT_KINDS}")
