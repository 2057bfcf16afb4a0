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

from services.core.camera import Camera
from services.simulator.ground import RES_M, Material
from services.simulator.kernels import build_faces, composite, empty_images, fill_polygons
from services.simulator.props import Props
from services.simulator.town import Town
from services.simulator.weather import Weather

NEAR_M = 0.15
MAX_GROUND_M = 400.0
PROP_RANGE_M = 90.0
TILE = 256  # texture tile, in raster cells (25.6 m)
PAINT_MATERIALS = np.array([Material.PAINT_YELLOW, Material.PAINT_WHITE], np.int64)  # by colour
ROAD_MATERIALS = np.array(
    [
        m in (Material.ASPHALT, Material.GUTTER, Material.PAINT_YELLOW, Material.PAINT_WHITE)
        for m in Material
    ]
)

# Box corners in footprint order.
FOOTPRINT = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]], dtype=np.float64)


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
        w, h = cam.width, cam.height
        cx, cy = cam.principal_point
        pitch = math.radians(cam.pitch_deg)
        u = (np.arange(w) + 0.5 - cx) / cam.focal_px  # each frame pixel's centre, on the sensor
        v = (np.arange(h) + 0.5 - cy) / cam.focal_y_px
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
        cx, cy = cam.principal_point
        z = cam_points[..., 2]
        return np.stack(
            [
                cx + cam.focal_px * cam_points[..., 0] / z,
                cy + cam.focal_y_px * cam_points[..., 1] / z,
            ],
            axis=-1,
        )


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


@dataclass
class Look:
    """A weather's per-camera constants, as full images so the kernel indexes them per pixel:
    lit ground textures, fog and wet-road reflection factors, the sky, rain. Built once."""

    lit: np.ndarray  # (2, materials, TILE, TILE, 3) uint8: in sun / in shadow
    ground: np.ndarray  # (rows, cols) uint8: the town's materials, bit 7 set in shadow
    wet: bool
    fog_a: np.ndarray  # (H, W): ground colour = lit * a + b
    fog_b: np.ndarray  # (H, W, 3)
    wet_a: np.ndarray  # wet road: fog and reflection folded together
    wet_b: np.ndarray
    puddle_a: np.ndarray
    puddle_b: np.ndarray
    sky: np.ndarray  # (H, W, 3)
    cloud_delta: np.ndarray  # (H, W, 3): what full cloud cover adds
    sky_row: np.ndarray  # (H, W) int
    sky_col: np.ndarray
    cloud_cover: np.ndarray  # (256, 256)
    tint: np.ndarray
    fog_colour: np.ndarray
    glass: np.ndarray  # windows mirror the sky
    rain: list[np.ndarray]  # (H, W) alpha layers, empty when dry

    @classmethod
    def build(cls, renderer: Renderer, weather: Weather) -> Look:
        rays = renderer.rays
        h, w = rays.ground.shape
        tint = weather.tint.astype(np.float64)
        sun_ground = weather.sun_light * max(0.0, weather.sun_direction[2])
        tex = renderer.textures.astype(np.float32)
        wet_dim = np.where(ROAD_MATERIALS, 1 - 0.35 * weather.wetness, 1.0)[:, None, None, None]
        lit = np.stack(
            [tex * (weather.ambient + sun_ground * k) * wet_dim * tint for k in (1.0, 0.25)]
        )
        shaded = sun_ground > 0.05
        ground = renderer.ground_raster(weather) if shaded else renderer.town.ground_codes
        fog_colour = weather.fog_colour * tint
        dist = np.where(rays.ground, rays.ground_dist, MAX_GROUND_M)
        fog = 1 - np.exp(-weather.fog_per_m * dist)
        mirror = weather.sky(np.full((h, w), 0.1)) * tint

        def reflect(strength: float):
            r = np.clip(0.15 + dist / 60.0, 0, 0.85) * weather.wetness * strength
            b = mirror * (r * (1 - fog))[..., None] + fog_colour * fog[..., None]
            return (1 - r) * (1 - fog), b

        wet_a, wet_b = reflect(0.55)
        puddle_a, puddle_b = reflect(1.0)
        sky = weather.sky(rays.elevation) * tint
        cloud_rgb = np.array([235.0, 235, 238]) * (0.75 + 0.25 * (1 - weather.rain)) * tint
        cover = np.clip((renderer.clouds - (0.75 - 0.6 * weather.cloudiness)) * 3, 0, 1) * 0.8
        rain = (
            [(layer * weather.rain).astype(np.float32) for layer in renderer.rain_layers]
            if weather.rain > 0
            else []
        )
        f32 = np.float32
        return cls(
            lit=np.clip(lit, 0, 255).astype(np.uint8),
            ground=ground,
            wet=weather.wetness > 0,
            fog_a=(1 - fog).astype(f32),
            fog_b=(fog_colour * fog[..., None]).astype(f32),
            wet_a=wet_a.astype(f32),
            wet_b=wet_b.astype(f32),
            puddle_a=puddle_a.astype(f32),
            puddle_b=puddle_b.astype(f32),
            sky=sky.astype(f32),
            cloud_delta=(cloud_rgb - sky).astype(f32),
            sky_row=np.clip((rays.elevation * 400).astype(np.int64), 0, 255),
            sky_col=(rays.azimuth / (2 * math.pi) * 1024).astype(np.int64) % 256,
            cloud_cover=cover.astype(f32),
            tint=tint,
            fog_colour=fog_colour,
            glass=weather.sky(np.array(0.3)) * 0.55,
            rain=rain,
        )


class Renderer:
    def __init__(self, town: Town, camera: Camera, seed: int = 0):
        self.town = town
        self.camera = camera
        self.rays = CameraRays(camera)
        self.textures = ground_textures(seed)
        self.rng_seed = seed
        self._shadows: dict[tuple[float, float], np.ndarray] = {}
        self._no_rain = np.zeros((camera.height, camera.width), np.float32)
        self._looks: dict[int, Look] = {}
        self._grounds: dict[tuple[float, float], np.ndarray] = {}
        self.static = town.props
        self.paint_material = PAINT_MATERIALS[town.paint.colour]  # per paint style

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

    def ground_raster(self, weather: Weather) -> np.ndarray:
        """Ground codes with bit 7 set where shadowed: one read per pixel gives material,
        paint flag and shadow. Cached per sun position (noon and sunset), not per weather."""
        key = (weather.sun_elevation_deg, weather.sun_azimuth_deg)
        if key not in self._grounds:
            self._grounds[key] = self.town.ground_codes | (self.shadow_mask(weather) << 7)
        return self._grounds[key]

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

    def _buffers(self, n_props: int) -> None:
        capacity = 5 * n_props + 1
        if getattr(self, "_capacity", 0) >= capacity:
            return
        self._capacity = capacity
        self._verts = np.zeros((capacity, 12, 2))
        self._counts = np.zeros(capacity, np.int64)
        self._keys = np.zeros(capacity)
        k = capacity + 1
        self._table = Surfaces(
            label=np.zeros(k, np.uint8),
            material=np.zeros(k, np.uint8),
            color=np.zeros((k, 3), np.float32),
            shade=np.zeros(k, np.float32),
            normal=np.zeros((k, 3)),
            offset=np.zeros(k),
            tangent=np.zeros((k, 3)),
            origin_u=np.zeros(k),
            z0=np.zeros(k),
            size=np.ones((k, 2)),
        )
        self._table.normal[0, 2] = 1.0

    def surfaces(
        self, props: Props, ego_x: float, ego_y: float, yaw: float, weather: Weather
    ) -> tuple[np.ndarray, Surfaces]:
        """Every visible prop face, filled far to near into an id image (0 = no prop), and
        the table of those surfaces (row k describes id k)."""
        cam = self.camera
        self._buffers(len(props))
        t = self._table
        n = build_faces(
            props.x, props.y, props.yaw, props.half_length, props.half_width, props.z0,
            props.height, props.label, props.material, props.color, props.billboard,
            ego_x, ego_y, yaw, cam.x_m, cam.z_m, math.radians(cam.pitch_deg), cam.focal_px,
            cam.focal_y_px, *cam.principal_point, PROP_RANGE_M, math.radians(cam.fov_deg / 2 + 4),
            NEAR_M,
            weather.sun_direction, weather.ambient, weather.sun_light,
            self._verts, self._counts, self._keys,
            t.label, t.material, t.color, t.shade, t.normal, t.offset, t.tangent, t.origin_u,
            t.z0, t.size,
        )  # fmt: skip
        ids = np.zeros((cam.height, cam.width), np.int32)
        order = np.argsort(-self._keys[:n], kind="stable")
        fill_polygons(ids, self._verts, self._counts, order)
        return ids, t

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
        paint = town.paint
        look = self.look(weather)
        props = self.static if dynamic is None or len(dynamic) == 0 else self.static.concat(dynamic)
        ids, surf = self.surfaces(props, ego_x, ego_y, yaw, weather)
        rgb, semantic = empty_images(cam.height, cam.width)
        rain = look.rain[frame_index % len(look.rain)] if look.rain else self._no_rain
        composite(
            rgb, semantic, ids,
            rays.ground, rays.ground_x, rays.ground_y, rays.dirs, rays.norm,
            ego_x, ego_y, math.cos(yaw), math.sin(yaw), cam.x_m, cam.z_m,
            look.ground, town.origin[0], town.origin[1], 1.0 / RES_M, town.ground_label,
            paint.tile_start, paint.tiles_per_row, paint.local, paint.frame, paint.style,
            paint.stripe_offset, paint.stripe_half_width, paint.stripe_broken, self.paint_material,
            look.lit, self.puddles, ROAD_MATERIALS, look.wet,
            look.fog_a, look.fog_b, look.wet_a, look.wet_b, look.puddle_a, look.puddle_b,
            look.sky, look.cloud_delta, look.sky_row, look.sky_col, look.cloud_cover,
            int(yaw / (2 * math.pi) * 1024),
            surf.label, surf.material, surf.color, surf.shade, surf.normal, surf.offset,
            surf.tangent, surf.origin_u, surf.z0, surf.size,
            weather.fog_per_m, look.tint, look.fog_colour, look.glass, self.clouds, rain,
            bool(look.rain),
        )  # fmt: skip
        return rgb, semantic
