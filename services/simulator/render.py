"""The renderer: RGB and the CARLA 0.8 semantic map of one camera pose, from the same surfaces.

How it works (and why RGB and labels agree per pixel):
- Ground: for a pinhole camera at a fixed mount over flat ground, each pixel below the horizon
  always sees the ground at the same vehicle-frame point. Those points are computed once per
  camera; per frame they are moved by the ego pose and looked up in the town's material raster,
  which gives the label and the texture of the very cell the pixel shows.
- Standing things: every visible face of every box (and every tree-crown billboard) is filled,
  far to near, into a surface-id image with OpenCV; nearer surfaces overwrite farther ones, so
  each pixel ends with the id of the surface it shows. The label image and the RGB image are
  both looked up from that one id image; RGB then intersects each pixel's ray with its face's
  plane for depth (fog) and face coordinates (windows, bricks, slats).
- Weather only shades (sun, sky, clouds, shadows, wet road, rain, fog): labels never depend on it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property, lru_cache

import cv2
import numpy as np

from services.core.schemas import Camera
from services.simulator.town import RES_M, Material, Props, Town
from services.simulator.weather import Weather

NEAR_M = 0.15
MAX_GROUND_M = 400.0
PROP_RANGE_M = 90.0
TILE = 256  # texture tile, in raster cells (25.6 m)
GROUND_MATERIALS = (
    Material.GRASS,
    Material.ASPHALT,
    Material.GUTTER,
    Material.PAINT_YELLOW,
    Material.PAINT_WHITE,
    Material.SIDEWALK,
    Material.CURB,
)
ROAD_MATERIALS = np.array(
    [
        m in (Material.ASPHALT, Material.GUTTER, Material.PAINT_YELLOW, Material.PAINT_WHITE)
        for m in Material
    ]
)

# Box corners (footprint order, bottom then top) and the four sides and the top as quads.
FOOTPRINT = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float64)
SIDES = np.array([[0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7]])
TOP = np.array([4, 5, 6, 7])


def value_noise(rng: np.random.Generator, size: int, scales=(4, 16, 64), weights=(0.5, 0.3, 0.2)):
    """Tileable multi-scale noise in [0, 1], (size, size) float32."""
    out = np.zeros((size, size), np.float32)
    for scale, weight in zip(scales, weights, strict=True):
        small = rng.random((scale, scale)).astype(np.float32)
        tiled = np.tile(small, (3, 3))
        big = cv2.resize(tiled, (size * 3, size * 3), interpolation=cv2.INTER_CUBIC)
        out += weight * big[size : 2 * size, size : 2 * size]
    return np.clip(out, 0, 1)


@lru_cache(maxsize=4)
def ground_textures(seed: int = 0) -> np.ndarray:
    """(materials, TILE, TILE, 3) uint8 tiles of each ground material at raster resolution."""
    rng = np.random.default_rng(seed)
    tex = np.zeros((len(Material), TILE, TILE, 3), np.float32)
    fine = value_noise(rng, TILE, (32, 128, 256), (0.3, 0.4, 0.3))
    coarse = value_noise(rng, TILE, (3, 8, 24), (0.5, 0.3, 0.2))

    def fill(material, rgb, grain, patches):
        tex[material] = np.array(rgb, np.float32) * (
            1 + grain * (fine[..., None] - 0.5) + patches * (coarse[..., None] - 0.5)
        )

    fill(Material.GRASS, (95, 135, 55), 0.35, 0.45)
    fill(Material.ASPHALT, (88, 88, 92), 0.22, 0.18)
    fill(Material.GUTTER, (110, 108, 106), 0.2, 0.1)
    fill(Material.PAINT_YELLOW, (215, 185, 70), 0.12, 0.1)
    fill(Material.PAINT_WHITE, (225, 225, 222), 0.1, 0.08)
    fill(Material.SIDEWALK, (178, 172, 166), 0.15, 0.12)
    fill(Material.CURB, (200, 200, 196), 0.1, 0.05)
    joints = np.arange(TILE) % 10 == 0  # 1 m paving slabs
    tex[Material.SIDEWALK][joints, :] *= 0.78
    tex[Material.SIDEWALK][:, joints] *= 0.78
    return np.clip(tex, 0, 255).astype(np.uint8)


@dataclass
class CameraRays:
    """Per-camera tables: each pixel's ray in the vehicle frame and where it meets the ground."""

    camera: Camera

    def __post_init__(self) -> None:
        cam = self.camera
        w, h, f = cam.width, cam.height, cam.focal_px
        pitch = math.radians(cam.pitch_deg)
        u = (np.arange(w) + 0.5 - w / 2) / f
        v = (np.arange(h) + 0.5 - h / 2) / f
        fwd = np.array([math.cos(pitch), 0.0, math.sin(pitch)])
        right = np.array([0.0, -1.0, 0.0])
        down = np.array([math.sin(pitch), 0.0, -math.cos(pitch)])
        self.dirs = (fwd + u[None, :, None] * right + v[:, None, None] * down).astype(np.float64)
        norm = np.linalg.norm(self.dirs, axis=2)
        self.norm = norm
        dz = self.dirs[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(dz < -1e-6, -cam.z_m / dz, np.inf)
        self.ground_dist = t * norm
        self.ground = self.ground_dist < MAX_GROUND_M
        self.ground_x = np.where(self.ground, cam.x_m + t * self.dirs[..., 0], 0.0)
        self.ground_y = np.where(self.ground, t * self.dirs[..., 1], 0.0)
        self.elevation = np.arcsin(np.clip(dz / norm, -1, 1))
        self.azimuth = np.arctan2(self.dirs[..., 1], self.dirs[..., 0])
        self.gx = self.ground_x[self.ground]  # flat views of the ground pixels
        self.gy = self.ground_y[self.ground]
        self.gd = self.ground_dist[self.ground]

    def to_camera(self, points: np.ndarray, ego_x: float, ego_y: float, yaw: float) -> np.ndarray:
        """World points (..., 3) -> camera coordinates (..., 3): right, down, forward."""
        cam = self.camera
        c, s = math.cos(yaw), math.sin(yaw)
        ox, oy = ego_x + c * cam.x_m, ego_y + s * cam.x_m
        dx, dy, dz = points[..., 0] - ox, points[..., 1] - oy, points[..., 2] - cam.z_m
        X, Y = c * dx + s * dy, -s * dx + c * dy
        p = math.radians(cam.pitch_deg)
        forward = X * math.cos(p) + dz * math.sin(p)
        down_ = X * math.sin(p) - dz * math.cos(p)
        return np.stack([-Y, down_, forward], axis=-1)

    def project(self, cam_points: np.ndarray) -> np.ndarray:
        cam = self.camera
        f = cam.focal_px
        z = cam_points[..., 2]
        return np.stack(
            [
                cam.width / 2 + f * cam_points[..., 0] / z,
                cam.height / 2 + f * cam_points[..., 1] / z,
            ],
            axis=-1,
        )


def clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-space polygon (N, 3) to z >= NEAR_M."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        a_in, b_in = a[2] >= NEAR_M, b[2] >= NEAR_M
        if a_in:
            out.append(a)
        if a_in != b_in:
            t = (NEAR_M - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))


@dataclass
class Surfaces:
    """Per-frame table of the surfaces drawn into the id image (row 0 is 'nothing')."""

    label: np.ndarray
    material: np.ndarray
    color: np.ndarray  # (K, 3) float
    shade: np.ndarray  # (K,) light on the face
    normal: np.ndarray  # (K, 3) world
    offset: np.ndarray  # (K,) plane: normal . p = offset
    tangent: np.ndarray  # (K, 3) horizontal direction along the face
    origin_u: np.ndarray  # (K,) tangent . p at the face's left edge
    z0: np.ndarray  # (K,) bottom height
    size: np.ndarray  # (K, 2) face width and height


NO_SURFACE = Surfaces(
    label=np.zeros(1, np.uint8),
    material=np.zeros(1, np.uint8),
    color=np.zeros((1, 3), np.float32),
    shade=np.zeros(1, np.float32),
    normal=np.array([[0.0, 0.0, 1.0]]),
    offset=np.zeros(1),
    tangent=np.array([[1.0, 0.0, 0.0]]),
    origin_u=np.zeros(1),
    z0=np.zeros(1),
    size=np.ones((1, 2)),
)


def concat_surfaces(parts: list[Surfaces]) -> Surfaces:
    """One table, row 0 being 'no surface', then the parts in order."""
    fields = Surfaces.__dataclass_fields__
    return Surfaces(
        *(np.concatenate([getattr(NO_SURFACE, f)] + [getattr(p, f) for p in parts]) for f in fields)
    )


@dataclass
class Look:
    """A weather's per-camera constants: lit ground textures, per-pixel fog and reflection
    factors for the ground, the sky's colours, rain layers. Built once, reused every frame."""

    lit: np.ndarray  # (2, materials, TILE, TILE, 3) uint8: in sun / in shadow
    shadow: np.ndarray | None  # (rows, cols) uint8 raster, None without direct sun
    wet: bool
    ground_fog_a: np.ndarray  # (G,) for every ground pixel of the camera
    ground_fog_b: np.ndarray  # (G, 3)
    ground_a: np.ndarray  # wet road: fog and reflection folded together
    ground_b: np.ndarray
    ground_a_puddle: np.ndarray
    ground_b_puddle: np.ndarray
    sky: np.ndarray  # (S, 3) for every sky pixel
    cloud_delta: np.ndarray  # (S, 3) what full cloud cover adds
    sky_row: np.ndarray
    sky_col: np.ndarray
    cloud_cover: np.ndarray  # (256, 256)
    tint: np.ndarray
    fog_colour: np.ndarray
    rain_a: list[np.ndarray]
    rain_b: list[np.ndarray]

    @classmethod
    def build(cls, renderer: Renderer, weather: Weather) -> Look:
        rays = renderer.rays
        tint = weather.tint.astype(np.float32)
        sun_ground = weather.sun_light * max(0.0, weather.sun_direction[2])
        tex = renderer.textures.astype(np.float32)
        wet_dim = np.where(ROAD_MATERIALS, 1 - 0.35 * weather.wetness, 1.0)[:, None, None, None]
        lit = np.stack(
            [tex * (weather.ambient + sun_ground * k) * wet_dim * tint for k in (1.0, 0.25)]
        )
        shadow = renderer.shadow_mask(weather) if sun_ground > 0.05 else None
        fog_colour = (weather.fog_colour * tint).astype(np.float32)
        fog = (1 - np.exp(-weather.fog_per_m * rays.gd)).astype(np.float32)
        mirror = (weather.sky(np.full(len(rays.gd), 0.1)) * tint).astype(np.float32)

        def reflect(strength: float):
            r = (np.clip(0.15 + rays.gd / 60.0, 0, 0.85) * weather.wetness * strength).astype(
                np.float32
            )
            return (1 - r) * (1 - fog), (mirror * r[:, None]) * (1 - fog)[:, None] + (
                fog_colour * fog[:, None]
            )

        a, b = reflect(0.55)
        ap, bp = reflect(1.0)
        sky_mask = ~rays.ground
        elevation = rays.elevation[sky_mask]
        sky = weather.sky(elevation) * tint
        cloud_rgb = np.array([235.0, 235, 238]) * (0.75 + 0.25 * (1 - weather.rain)) * tint
        cover = np.clip((renderer.clouds - (0.75 - 0.6 * weather.cloudiness)) * 3, 0, 1) * 0.8
        rain_a, rain_b = [], []
        if weather.rain > 0:
            for layer in renderer.rain_layers:
                alpha = (layer * weather.rain)[..., None]
                rain_a.append((1 - alpha).astype(np.float32))
                rain_b.append((210.0 * alpha).astype(np.float32))
        return cls(
            lit=np.clip(lit, 0, 255).astype(np.uint8),
            shadow=shadow,
            wet=weather.wetness > 0,
            ground_fog_a=(1 - fog),
            ground_fog_b=fog_colour * fog[:, None],
            ground_a=a,
            ground_b=b,
            ground_a_puddle=ap,
            ground_b_puddle=bp,
            sky=sky.astype(np.float32),
            cloud_delta=(cloud_rgb - sky).astype(np.float32),
            sky_row=np.clip((elevation * 400).astype(int), 0, 255),
            sky_col=((rays.azimuth[sky_mask] / (2 * math.pi) * 1024).astype(int) % 256),
            cloud_cover=cover.astype(np.float32),
            tint=tint,
            fog_colour=fog_colour,
            rain_a=rain_a,
            rain_b=rain_b,
        )


class Renderer:
    def __init__(self, town: Town, camera: Camera, seed: int = 0):
        self.town = town
        self.camera = camera
        self.rays = CameraRays(camera)
        self.textures = ground_textures(seed)
        self.rng_seed = seed
        self._shadows: dict[tuple[float, float], np.ndarray] = {}
        self._looks: dict[int, Look] = {}
        self.static = town.props

    # ------------------------------------------------------------ shadows and sky

    def shadow_mask(self, weather: Weather) -> np.ndarray:
        """(rows, cols) uint8: 1 where props shade the ground from this weather's sun."""
        key = (weather.sun_elevation_deg, weather.sun_azimuth_deg)
        if key not in self._shadows:
            sun = weather.sun_direction
            along = -sun[:2] / max(1e-6, sun[2])  # ground shift per metre of height
            mask = np.zeros(self.town.material.shape, np.uint8)
            p = self.town.props
            for i in range(len(p)):
                c, s = math.cos(p.yaw[i]), math.sin(p.yaw[i])
                dx, dy = FOOTPRINT[:, 0] * p.half_length[i], FOOTPRINT[:, 1] * p.half_width[i]
                base = np.stack([p.x[i] + c * dx - s * dy, p.y[i] + s * dx + c * dy], 1)
                if p.billboard[i]:
                    base = base * 0.7 + np.array([p.x[i], p.y[i]]) * 0.3
                pts = np.concatenate(
                    [base + along * p.z0[i], base + along * (p.z0[i] + p.height[i])]
                )
                hull = cv2.convexHull(((pts - self.town.origin) / RES_M).astype(np.float32))
                cv2.fillConvexPoly(mask, np.round(hull[:, 0] * 16).astype(np.int32), 1, shift=4)
            self._shadows[key] = mask
        return self._shadows[key]

    @cached_property
    def clouds(self) -> np.ndarray:
        return value_noise(
            np.random.default_rng(self.rng_seed + 7), 256, (4, 12, 40), (0.5, 0.3, 0.2)
        )

    @cached_property
    def puddles(self) -> np.ndarray:
        """(TILE, TILE) bool: where water collects on a wet road."""
        return (
            value_noise(
                np.random.default_rng(self.rng_seed + 5), TILE, (6, 20, 64), (0.5, 0.3, 0.2)
            )
            > 0.6
        )

    @cached_property
    def rain_layers(self) -> list[np.ndarray]:
        """A few precomputed rain-streak alpha layers, (H, W) float32."""
        w, h = self.camera.width, self.camera.height
        layers = []
        rng = np.random.default_rng(self.rng_seed + 11)
        for _ in range(4):
            layer = np.zeros((h, w), np.float32)
            count = int(w * h / 60)
            xs, ys = rng.integers(0, w, count), rng.integers(0, h, count)
            length = max(2, h // 12)
            for x, y in zip(xs, ys, strict=True):
                cv2.line(
                    layer,
                    (int(x), int(y)),
                    (int(x) - length // 5, int(y) + length),
                    float(rng.uniform(0.15, 0.45)),
                    1,
                )
            layers.append(layer)
        return layers

    # ------------------------------------------------------------ surfaces

    def surfaces(
        self, props: Props, ego_x: float, ego_y: float, yaw: float, weather: Weather
    ) -> tuple[np.ndarray, Surfaces]:
        """Fill every visible prop face, far to near, into an id image (0 = no prop)."""
        cam = self.camera
        ids = np.zeros((cam.height, cam.width), np.int32)
        c, s = math.cos(yaw), math.sin(yaw)
        ox, oy = ego_x + c * cam.x_m, ego_y + s * cam.x_m
        cam_world = np.array([ox, oy, cam.z_m])
        dx, dy = props.x - ox, props.y - oy
        X, Y = c * dx + s * dy, -s * dx + c * dy
        radius = np.hypot(props.half_length, props.half_width)
        half_fov = math.radians(cam.fov_deg / 2 + 4)
        keep = (
            (np.hypot(dx, dy) - radius < PROP_RANGE_M)
            & (X + radius > 0.0)
            & (np.abs(Y) - radius < (X + radius) * math.tan(half_fov) + 1.0)
        )
        index = np.nonzero(keep)[0]
        # nearest distance from the camera to each footprint orders the painter, far first
        pc, ps = np.cos(props.yaw[index]), np.sin(props.yaw[index])
        lx = pc * (ox - props.x[index]) + ps * (oy - props.y[index])
        ly = -ps * (ox - props.x[index]) + pc * (oy - props.y[index])
        near = np.hypot(
            np.maximum(np.abs(lx) - props.half_length[index], 0),
            np.maximum(np.abs(ly) - props.half_width[index], 0),
        )
        boxes = index[~props.billboard[index]]
        crowns = index[props.billboard[index]]
        box_key = near[~props.billboard[index]]
        crown_key = near[props.billboard[index]]

        faces = self._box_faces(props, boxes, cam_world, ego_x, ego_y, yaw, weather)
        crowns_ = self._crowns(props, crowns, cam_world, ego_x, ego_y, yaw, weather)
        table = concat_surfaces([faces[0], crowns_[0]])
        face_box, face_pts, face_clip = faces[1], faces[2], faces[3]
        centres, axes, crown_ok = crowns_[1], crowns_[2], crowns_[3]
        keys = np.concatenate([box_key[face_box], crown_key])
        order = np.argsort(-keys, kind="stable")
        n_faces = len(face_box)
        for item in order:
            sid = item + 1
            if item < n_faces:
                pts = face_pts[item]
                if face_clip[item]:
                    pts = self._clipped(item, faces[4], ego_x, ego_y, yaw)
                    if pts is None:
                        continue
                cv2.fillConvexPoly(ids, pts, int(sid), cv2.LINE_8, 4)
            else:
                k = item - n_faces
                if crown_ok[k]:
                    cv2.ellipse(ids, centres[k], axes[k], 0, 0, 360, int(sid), -1, cv2.LINE_8, 4)
        return ids, table

    def _clipped(self, item: int, world_quads: np.ndarray, ego_x, ego_y, yaw):
        clipped = clip_near(self.rays.to_camera(world_quads[item], ego_x, ego_y, yaw))
        if len(clipped) < 3:
            return None
        return np.round(self.rays.project(clipped) * 16).astype(np.int32)

    def _box_faces(
        self, props: Props, boxes: np.ndarray, cam_world, ego_x, ego_y, yaw, weather: Weather
    ):
        """Surfaces of the camera-facing sides and tops of boxes, vectorised over boxes."""
        corners = self._corners(props, boxes)  # (B, 8, 3)
        quads = np.concatenate([corners[:, SIDES], corners[:, TOP][:, None]], 1)  # (B, 5, 4, 3)
        pc, ps = np.cos(props.yaw[boxes]), np.sin(props.yaw[boxes])
        zero, one = np.zeros_like(pc), np.ones_like(pc)
        normals = np.stack(
            [
                np.stack([pc, ps, zero], -1),
                np.stack([ps, -pc, zero], -1),
                np.stack([-pc, -ps, zero], -1),
                np.stack([-ps, pc, zero], -1),
                np.stack([zero, zero, one], -1),
            ],
            1,
        )  # (B, 5, 3)
        centre = quads.mean(2)
        facing = np.einsum("bfk,bfk->bf", normals, cam_world - centre) > 0
        face_box, face = np.nonzero(facing)
        world_quads = quads[face_box, face]  # (F, 4, 3)
        normal = normals[face_box, face]
        cam_pts = self.rays.to_camera(world_quads, ego_x, ego_y, yaw)
        clip = (cam_pts[..., 2] < NEAR_M).any(1)
        safe = np.where(cam_pts[..., 2:3] < NEAR_M, 1.0, cam_pts)
        pts = np.round(self.rays.project(safe) * 16).astype(np.int32)
        b = boxes[face_box]
        tangent = world_quads[:, 1] - world_quads[:, 0]
        width = np.linalg.norm(tangent, axis=1)
        tangent = tangent / np.maximum(width, 1e-9)[:, None]
        lambert = np.maximum(0.0, normal @ weather.sun_direction)
        height = np.where(face == 4, 2 * props.half_width[b], props.height[b])
        table = Surfaces(
            label=props.label[b],
            material=props.material[b],
            color=props.color[b].astype(np.float32),
            shade=(weather.ambient + weather.sun_light * (0.25 + 0.75 * lambert)).astype(
                np.float32
            ),
            normal=normal,
            offset=np.einsum("fk,fk->f", normal, world_quads[:, 0]),
            tangent=tangent,
            origin_u=np.einsum("fk,fk->f", tangent, world_quads[:, 0]),
            z0=props.z0[b],
            size=np.stack([width, height], 1),
        )
        return table, face_box, pts, clip, world_quads

    def _crowns(
        self, props: Props, crowns: np.ndarray, cam_world, ego_x, ego_y, yaw, weather: Weather
    ):
        """Camera-facing discs for tree crowns."""
        centre = np.stack(
            [props.x[crowns], props.y[crowns], props.z0[crowns] + props.height[crowns] / 2], 1
        )
        cc = self.rays.to_camera(centre, ego_x, ego_y, yaw)
        ok = cc[:, 2] > NEAR_M + props.half_length[crowns]
        z = np.where(ok, cc[:, 2], 1.0)
        uv = self.rays.project(np.where(ok[:, None], cc, 1.0))
        f = self.camera.focal_px
        axes = np.stack(
            [
                np.maximum(1, np.round(f * props.half_length[crowns] / z * 16)),
                np.maximum(1, np.round(f * props.height[crowns] / 2 / z * 16)),
            ],
            1,
        )
        to_cam = cam_world[None, :2] - centre[:, :2]
        flat = to_cam / np.maximum(np.linalg.norm(to_cam, axis=1), 1e-9)[:, None]
        normal = np.concatenate([flat, np.zeros((len(crowns), 1))], 1)
        tangent = np.stack([normal[:, 1], -normal[:, 0], np.zeros(len(crowns))], 1)
        left = centre - tangent * props.half_length[crowns][:, None]
        shade = weather.ambient + weather.sun_light * (
            0.45 + 0.3 * max(0.0, weather.sun_direction[2])
        )
        table = Surfaces(
            label=props.label[crowns],
            material=props.material[crowns],
            color=props.color[crowns].astype(np.float32),
            shade=np.full(len(crowns), shade, np.float32),
            normal=normal,
            offset=np.einsum("fk,fk->f", normal, centre),
            tangent=tangent,
            origin_u=np.einsum("fk,fk->f", tangent, left),
            z0=props.z0[crowns],
            size=np.stack([2 * props.half_length[crowns], props.height[crowns]], 1),
        )
        centres = [(int(a), int(b)) for a, b in np.round(uv * 16).astype(np.int64)]
        axes_ = [(int(a), int(b)) for a, b in axes.astype(np.int64)]
        return table, centres, axes_, ok

    @staticmethod
    def _corners(props: Props, index: np.ndarray) -> np.ndarray:
        c, s = np.cos(props.yaw[index])[:, None], np.sin(props.yaw[index])[:, None]
        dx = FOOTPRINT[:, 0][None] * props.half_length[index][:, None]
        dy = FOOTPRINT[:, 1][None] * props.half_width[index][:, None]
        x = props.x[index][:, None] + c * dx - s * dy
        y = props.y[index][:, None] + s * dx + c * dy
        z0 = np.repeat(props.z0[index][:, None], 4, 1)
        z1 = z0 + props.height[index][:, None]
        return np.stack(
            [np.concatenate([x, x], 1), np.concatenate([y, y], 1), np.concatenate([z0, z1], 1)],
            axis=-1,
        )

    # ------------------------------------------------------------ the frame

    def look(self, weather: Weather) -> Look:
        """Everything about a weather that does not change from frame to frame, cached."""
        if weather.id not in self._looks:
            self._looks[weather.id] = Look.build(self, weather)
        return self._looks[weather.id]

    def render(
        self,
        ego_x: float,
        ego_y: float,
        yaw: float,
        weather: Weather,
        dynamic: Props | None = None,
        frame_index: int = 0,
    ) -> tuple[np.ndarray, np.ndarray]:
        """(rgb (H, W, 3) uint8, semantic (H, W) uint8 CARLA ids) at an ego pose."""
        cam, rays, town = self.camera, self.rays, self.town
        look = self.look(weather)
        props = self.static if dynamic is None or len(dynamic) == 0 else self.static.concat(dynamic)
        ids, surf = self.surfaces(props, ego_x, ego_y, yaw, weather)
        h, w = cam.height, cam.width
        semantic = np.zeros((h, w), np.uint8)
        rgb = np.empty((h, w, 3), np.float32)
        free = ids == 0

        # ground, where no prop stands in front of it: one gather of the lit texture
        c, s = math.cos(yaw), math.sin(yaw)
        ground = rays.ground & free
        gsel = free[rays.ground]
        gx = ego_x + c * rays.gx[gsel] - s * rays.gy[gsel]
        gy = ego_y + s * rays.gx[gsel] + c * rays.gy[gsel]
        row, col = town.cell(gx, gy)
        material = town.material[row, col]
        semantic[ground] = town.ground_label[material]
        tr, tc = row % TILE, col % TILE
        shaded = look.shadow[row, col] if look.shadow is not None else 0
        base = look.lit[shaded, material, tr, tc].astype(np.float32)
        if look.wet:
            puddle = self.puddles[tr, tc] & ROAD_MATERIALS[material]
            a = np.where(puddle, look.ground_a_puddle[gsel], look.ground_a[gsel])
            b = np.where(puddle[:, None], look.ground_b_puddle[gsel], look.ground_b[gsel])
            road = ROAD_MATERIALS[material][:, None]
            rgb[ground] = np.where(
                road,
                base * a[:, None] + b,
                base * look.ground_fog_a[gsel, None] + look.ground_fog_b[gsel],
            )
        else:
            rgb[ground] = base * look.ground_fog_a[gsel, None] + look.ground_fog_b[gsel]

        # sky, clouds drifting over the azimuth as the car turns
        sky = ~rays.ground & free
        if sky.any():
            ssel = free[~rays.ground]
            shift = int(yaw / (2 * math.pi) * 1024)
            cover = look.cloud_cover[look.sky_row[ssel], (look.sky_col[ssel] + shift) % 256]
            rgb[sky] = look.sky[ssel] + cover[:, None] * look.cloud_delta[ssel]

        # props: each pixel's ray meets its face's plane: depth for fog, face coordinates
        obj = ~free
        if obj.any():
            sid = ids[obj]
            semantic[obj] = surf.label[sid]
            dirs = rays.dirs[obj]
            wdir = np.stack(
                [c * dirs[:, 0] - s * dirs[:, 1], s * dirs[:, 0] + c * dirs[:, 1], dirs[:, 2]], 1
            )
            origin = np.array([ego_x + c * cam.x_m, ego_y + s * cam.x_m, cam.z_m])
            n = surf.normal[sid]
            denom = np.einsum("ij,ij->i", n, wdir)
            t = (surf.offset[sid] - n @ origin) / np.where(np.abs(denom) < 1e-6, 1e-6, denom)
            t = np.clip(t, NEAR_M, MAX_GROUND_M)
            hit = origin + t[:, None] * wdir
            depth = t * rays.norm[obj]
            u = np.einsum("ij,ij->i", hit, surf.tangent[sid]) - surf.origin_u[sid]
            v = hit[:, 2] - surf.z0[sid]
            fog = (1.0 - np.exp(-weather.fog_per_m * depth))[:, None]
            colour = self._shade_props(surf, sid, u, v, weather) * look.tint
            rgb[obj] = colour * (1 - fog) + look.fog_colour * fog

        if look.rain_a:
            k = frame_index % len(look.rain_a)
            rgb *= look.rain_a[k]
            rgb += look.rain_b[k]
        return cv2.convertScaleAbs(rgb), semantic

    def _shade_props(
        self, surf: Surfaces, sid: np.ndarray, u: np.ndarray, v: np.ndarray, weather: Weather
    ) -> np.ndarray:
        material = surf.material[sid]
        colour = surf.color[sid].copy()
        width, height = surf.size[sid, 0], surf.size[sid, 1]
        top = surf.normal[sid, 2] > 0.5
        pattern = np.ones(len(sid), np.float32)
        m = material == Material.FACADE
        if m.any():  # windows on floors of 3 m, bays of 2.5 m, none on the roof
            window = (
                (v[m] % 3.0 > 0.9)
                & (v[m] % 3.0 < 2.2)
                & (u[m] % 2.5 > 0.6)
                & (u[m] % 2.5 < 1.9)
                & (v[m] > 1.0)
                & ~top[m]
            )
            facade = colour[m]
            facade[window] = weather.sky(np.full(int(window.sum()), 0.3)) * 0.55
            colour[m] = facade
            pattern[m] = np.where(top[m], 0.7, 1.0)
        m = material == Material.WALL
        if m.any():  # brick courses with mortar
            course = (v[m] / 0.25).astype(int)
            joint = ((v[m] % 0.25) < 0.03) | (((u[m] + 0.2 * (course % 2)) % 0.4) < 0.03)
            pattern[m] = np.where(joint, 0.75, 1.0)
        m = material == Material.FENCE
        if m.any():  # vertical slats and a top rail
            pattern[m] = np.where(((u[m] % 0.18) < 0.04) | (v[m] > height[m] - 0.1), 0.6, 1.0)
        m = (material == Material.FOLIAGE) | (material == Material.BARK)
        if m.any():
            leaf = self.clouds[(v[m] * 12).astype(int) % 256, (u[m] * 12).astype(int) % 256]
            pattern[m] = 0.7 + 0.6 * leaf
        m = material == Material.CAR
        if m.any():  # glass band, dark wheels and sills
            glass = (v[m] > 0.95) & (v[m] < 1.35) & (u[m] > 0.15) & (u[m] < width[m] - 0.15)
            low = v[m] < 0.3
            colour[m] = np.where(
                glass[:, None],
                np.array([45.0, 55, 65]),
                np.where(low[:, None], np.array([25.0, 25, 25]), colour[m]),
            )
            pattern[m] = np.where(top[m], 1.1, 1.0)
        m = material == Material.PERSON
        if m.any():  # trousers, shirt, head
            skin = np.array([210.0, 170, 140])
            legs = v[m] < 0.85
            head = v[m] > height[m] - 0.25
            shirt = colour[m]
            colour[m] = np.where(
                head[:, None], skin, np.where(legs[:, None], shirt * 0.45 + 20, shirt)
            )
        m = material == Material.SIGN
        if m.any():  # a red ring on a white disc, grey back and edges
            r = np.hypot(u[m] - width[m] / 2, v[m] - height[m] / 2) / np.maximum(width[m], 1e-3)
            face = width[m] > 0.3
            colour[m] = np.where(
                (face & (r < 0.3))[:, None],
                np.array([235.0, 235, 235]),
                np.where(face[:, None], np.array([200.0, 30, 30]), np.array([150.0, 150, 150])),
            )
        return colour * (surf.shade[sid] * pattern)[:, None]
