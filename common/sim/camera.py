"""The RGB-D camera of the navigation task: vectorised ray casting of a 2.5D world into 84×84 frames.

The world is flat: full-height walls (segments), boxes and cylinders (people, bins) standing on the floor, a
ceiling with lamps. A level camera casts one 2D ray per image column; every object then covers one interval of
rows in that column, so a frame costs a handful of (84, 84) array operations instead of 7,056 3D rays. Colours
come from per-episode materials, tiled floor, wall panels, lamp pools, distance falloff, surface orientation,
a coloured global light and sensor noise, so that no single pixel value tells an obstacle from the background.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ..obs import DEPTH_MAX_M
from .geometry import ray_boxes, ray_circles, ray_segments
from .profiles import Camera

N_WALL_MATERIALS = 4  # 0 wall, 1 door, 2 end wall, 3 recess
TILE_M, PANEL_M, SKIRTING_M = 0.6, 1.25, 0.12


@dataclasses.dataclass
class Look:
    """Materials and lighting of one episode (domain randomisation)."""

    wall_albedo: np.ndarray  # (N_WALL_MATERIALS, 3) in [0, 1]
    floor_albedo: np.ndarray  # (2, 3): the two tile colours
    ceiling_albedo: np.ndarray  # (3,)
    skirting_albedo: np.ndarray  # (3,)
    light_rgb: np.ndarray  # (3,) colour and intensity of the light
    lamp_spacing_m: float
    lamp_phase_m: float
    lamp_depth: float  # how dark it gets between two lamps (0: uniform)
    light_dir: np.ndarray  # (2,) unit: where the key light comes from, for vertical surfaces
    ceiling_height_m: float = 2.7
    corridor_mid_y: float = 1.25
    noise_std: float = 3.0  # RGB sensor noise, 0..255 levels
    exposure_jitter: float = 0.03  # std of the frame-to-frame brightness change
    depth_noise: float = 0.004  # depth noise std = this * Z²
    depth_dropout: float = 0.005  # fraction of depth pixels with no return (0)

    @staticmethod
    def random(rng: np.random.Generator, mid_y: float = 1.25) -> Look:
        base = rng.uniform(0.45, 0.85, 3)
        walls = np.clip(base + rng.normal(0, 0.08, (N_WALL_MATERIALS, 3)), 0.05, 1.0)
        walls[1] = rng.uniform(0.2, 0.6, 3)  # doors: another material
        floor = rng.uniform(0.25, 0.65, 3)
        floor_b = np.clip(floor * rng.uniform(0.85, 1.15), 0, 1)
        angle = rng.uniform(0, 2 * math.pi)
        return Look(
            wall_albedo=walls.astype(np.float32),
            floor_albedo=np.stack([floor, floor_b]).astype(np.float32),
            ceiling_albedo=rng.uniform(0.6, 0.9, 3).astype(np.float32),
            skirting_albedo=rng.uniform(0.1, 0.4, 3).astype(np.float32),
            light_rgb=(rng.uniform(0.6, 1.3) * rng.uniform(0.88, 1.12, 3)).astype(np.float32),
            lamp_spacing_m=float(rng.uniform(3.0, 5.0)),
            lamp_phase_m=float(rng.uniform(0, 5.0)),
            lamp_depth=float(rng.uniform(0.1, 0.45)),
            light_dir=np.array([math.cos(angle), math.sin(angle)], np.float32),
            ceiling_height_m=float(rng.uniform(2.5, 3.0)),
            corridor_mid_y=mid_y,
        )


@dataclasses.dataclass
class Scene:
    """What the camera can see, in world coordinates (metres)."""

    walls: np.ndarray  # (M, 4) full-height segments
    wall_material: np.ndarray  # (M,) int in [0, N_WALL_MATERIALS)
    boxes: np.ndarray  # (B, 4) xmin, ymin, xmax, ymax
    box_height: np.ndarray  # (B,)
    cylinders: np.ndarray  # (C, 4) x, y, radius, height
    albedo: np.ndarray  # (B + C, 3, 3): colour of three height bands per object (boxes first)
    bands: np.ndarray  # (B + C, 2): heights where band 0→1 and 1→2 change


class RGBDRenderer:
    """Renders (rgb uint8[H,W,3], depth float32[H,W]) for one level camera.

    Per frame: walls per column (W rays × M segments), floor and ceiling per pixel of their half of the image,
    then each visible object painted over the block of columns it spans. Sensor noise comes from a fixed bank of
    noise drawn once, read at a random offset per frame (drawing 28k normals per frame would cost a third of
    the frame).
    """

    NOISE_BANK_FRAMES = 16

    def __init__(self, camera: Camera) -> None:
        self.camera = camera
        cols = np.arange(camera.width) + 0.5
        rows = np.arange(camera.height) + 0.5
        self.alpha = np.arctan((camera.cx - cols) / camera.fx)  # + is left, like the robot's y axis
        self.cos_a = np.cos(self.alpha)
        self.sec_a = (1.0 / self.cos_a).astype(np.float32)
        y_r = ((camera.cy - rows) / camera.fy).astype(np.float32)
        self.y_r = y_r[:, None]  # (H, 1): ray height per unit of depth
        self.floor_rows = np.flatnonzero(y_r < 0)
        self.ceiling_rows = np.flatnonzero(y_r >= 0)
        self.z_floor = (camera.mount_height_m / -y_r[self.floor_rows]).astype(np.float32)
        bank = np.random.default_rng(20240601)
        n = camera.width * camera.height
        self._noise = bank.standard_normal(n * (3 + 1) * self.NOISE_BANK_FRAMES, dtype=np.float32)
        self._holes = bank.random(n * self.NOISE_BANK_FRAMES, dtype=np.float32)
        self.last_surface: np.ndarray | None = None  # object index per pixel (-1: background), for tests

    def render(self, pose: tuple[float, float, float], scene: Scene, look: Look,
               rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        x, y, theta = pose
        cam = self.camera
        p = np.array([x + cam.forward_offset_m * math.cos(theta), y + cam.forward_offset_m * math.sin(theta)])
        angles = theta + self.alpha
        u = np.stack([np.cos(angles), np.sin(angles)], axis=1)
        z_wall, wall_colour, skirting_colour = self._walls(p, u, scene, look)
        img, depth = self._planes(p, u, look)
        self._paint_walls(img, depth, z_wall, wall_colour, skirting_colour)
        self.last_surface = np.full(depth.shape, -1, np.int16)
        self._paint_objects(img, depth, p, u, scene, look)
        return self._sensor_rgb(img, look, rng), self._sensor_depth(depth, look, rng)

    # ------------------------------------------------------------------ light
    @staticmethod
    def _light(wx: np.ndarray, z: np.ndarray, look: Look) -> np.ndarray:
        """Lamp pools along the corridor times a gentle falloff with distance."""
        phase = (wx - look.lamp_phase_m) * (2 * np.pi / look.lamp_spacing_m)
        return (1.0 - look.lamp_depth * 0.5 * (1.0 - np.cos(phase))) / (1.0 + 0.03 * z)

    # ------------------------------------------------------------------ background
    def _walls(self, p: np.ndarray, u: np.ndarray, scene: Scene, look: Look):
        """Per column: depth of the nearest wall and its lit colour (panel seams included), and the skirting's."""
        t_wall = ray_segments(p, u, scene.walls)
        j = np.argmin(t_wall, axis=1)
        t = t_wall[np.arange(len(j)), j]
        seg = scene.walls[j]
        tangent = seg[:, 2:] - seg[:, :2]
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1) / np.linalg.norm(tangent, axis=1, keepdims=True)
        hit = p + t[:, None] * u
        along = (hit[:, 0] + hit[:, 1]) / PANEL_M  # walls are axis-aligned: one coordinate is constant on each
        seam = np.where(np.abs(along - np.floor(along) - 0.5) > 0.475, 0.78, 1.0)
        z_wall = (t * self.cos_a).astype(np.float32)
        shade = (0.72 + 0.28 * np.abs(normal @ look.light_dir)) * self._light(hit[:, 0], z_wall, look)
        wall_colour = look.wall_albedo[scene.wall_material[j]] * (shade * seam)[:, None]
        return z_wall, wall_colour.astype(np.float32), (look.skirting_albedo[None, :] * shade[:, None]).astype(
            np.float32)

    def _planes(self, p: np.ndarray, u: np.ndarray, look: Look) -> tuple[np.ndarray, np.ndarray]:
        """Floor (tiles with grout) and ceiling (with lamps): colour and depth of every pixel."""
        h = self.camera.mount_height_m
        z_ceiling = ((look.ceiling_height_m - h) / np.maximum(self.y_r[self.ceiling_rows, 0], 1e-6)).astype(
            np.float32)
        img = np.empty((self.camera.height, self.camera.width, 3), np.float32)
        depth = np.empty((self.camera.height, self.camera.width), np.float32)
        for rows, z, colour in ((self.floor_rows, self.z_floor, self._floor_colour),
                                (self.ceiling_rows, z_ceiling, self._ceiling_colour)):
            t = z[:, None] * self.sec_a[None, :]
            wx, wy = p[0] + t * u[None, :, 0], p[1] + t * u[None, :, 1]
            img[rows] = colour(wx, wy, look) * self._light(wx, z[:, None], look)[..., None]
            depth[rows] = z[:, None]
        return img, depth

    @staticmethod
    def _floor_colour(wx: np.ndarray, wy: np.ndarray, look: Look) -> np.ndarray:
        fx, fy = wx * (1.0 / TILE_M), wy * (1.0 / TILE_M)
        ix, iy = np.floor(fx), np.floor(fy)
        tile = ((ix + iy).astype(np.int64) & 1)[..., None]
        grout = (np.abs(fx - ix - 0.5) > 0.47) | (np.abs(fy - iy - 0.5) > 0.47)
        a, b = look.floor_albedo
        return (a + tile * (b - a)) * np.where(grout, 0.8, 1.0)[..., None]

    @staticmethod
    def _ceiling_colour(wx: np.ndarray, wy: np.ndarray, look: Look) -> np.ndarray:
        phase = (wx - look.lamp_phase_m) / look.lamp_spacing_m
        lamp = (np.abs(phase - np.floor(phase) - 0.5) > 0.45) & (np.abs(wy - look.corridor_mid_y) < 0.3)
        return np.where(lamp[..., None], np.float32(1.6), 0.85 * look.ceiling_albedo)

    def _paint_walls(self, img, depth, z_wall, wall_colour, skirting_colour) -> None:
        is_wall = z_wall[None, :] < depth
        z = self.camera.mount_height_m + z_wall[None, :] * self.y_r  # height of each wall pixel
        rail = np.where((z > 0.9) & (z < 0.97), np.float32(0.78), np.float32(1.0))
        walls = wall_colour[None] * rail[..., None]
        np.copyto(walls, np.broadcast_to(skirting_colour[None], walls.shape), where=(z < SKIRTING_M)[..., None])
        np.copyto(img, walls, where=is_wall[..., None])
        np.copyto(depth, np.broadcast_to(z_wall[None, :], depth.shape), where=is_wall)

    # ------------------------------------------------------------------ objects
    def _paint_objects(self, img, depth, p, u, scene: Scene, look: Look) -> None:
        """Boxes and cylinders stand on the floor: in each column an object covers one interval of rows."""
        t_box, x_face = ray_boxes(p, u, scene.boxes)
        t_cyl = ray_circles(p, u, scene.cylinders)
        t_obj = np.concatenate([t_box, t_cyl], axis=1)
        heights = np.concatenate([scene.box_height, scene.cylinders[:, 3]])
        shade = self._object_orientation(p, u, t_cyl, x_face, scene.cylinders, look)
        h = self.camera.mount_height_m
        for k in np.flatnonzero(np.isfinite(t_obj).any(axis=0)):
            cols = np.flatnonzero(np.isfinite(t_obj[:, k]))
            c0, c1 = cols[0], cols[-1] + 1
            z_k = (t_obj[c0:c1, k] * self.cos_a[c0:c1]).astype(np.float32)
            z_px = h + z_k[None, :] * self.y_r  # height of the ray in each pixel where it meets the object
            covered = (z_px >= 0.0) & (z_px <= heights[k]) & (z_k[None, :] < depth[:, c0:c1])
            if not covered.any():
                continue
            band = (z_px > scene.bands[k, 0]).astype(np.int64) + (z_px > scene.bands[k, 1])
            hit_x = p[0] + t_obj[c0:c1, k] * u[c0:c1, 0]
            lit = shade[c0:c1, k] * self._light(hit_x, z_k, look)
            colour = scene.albedo[k][band] * lit[None, :, None]
            img[:, c0:c1][covered] = colour[covered]
            depth[:, c0:c1][covered] = np.broadcast_to(z_k[None, :], covered.shape)[covered]
            self.last_surface[:, c0:c1][covered] = k

    @staticmethod
    def _object_orientation(p, u, t_cyl, x_face, cylinders: np.ndarray, look: Look) -> np.ndarray:
        """(W, K) shading by surface orientation: the faces of a box differ; a cylinder is lit on one side."""
        light = look.light_dir
        box_shade = np.where(x_face, 0.65 + 0.35 * abs(light[0]), 0.65 + 0.35 * abs(light[1]))
        if t_cyl.shape[1] == 0:
            return box_shade.reshape(len(u), -1)
        t_finite = np.where(np.isfinite(t_cyl), t_cyl, 0.0)
        hit = p[None, None, :] + t_finite[..., None] * u[:, None, :]
        normal = (hit - cylinders[None, :, :2]) / cylinders[None, :, 2:3]
        return np.concatenate([box_shade.reshape(len(u), -1), 0.55 + 0.45 * (0.5 + 0.5 * (normal @ light))], axis=1)

    # ------------------------------------------------------------------ sensor
    def _bank(self, rng: np.random.Generator, size: int) -> np.ndarray:
        start = int(rng.integers(0, len(self._noise) - size))
        return self._noise[start:start + size]

    def _sensor_rgb(self, img: np.ndarray, look: Look, rng: np.random.Generator) -> np.ndarray:
        exposure = 1.0 + look.exposure_jitter * float(rng.standard_normal())  # auto-exposure breathes a little
        rgb = img * (255.0 * exposure * look.light_rgb)
        rgb += self._bank(rng, rgb.size).reshape(rgb.shape) * look.noise_std
        return np.clip(rgb, 0, 255).astype(np.uint8)

    def _sensor_depth(self, depth: np.ndarray, look: Look, rng: np.random.Generator) -> np.ndarray:
        noisy = depth + self._bank(rng, depth.size).reshape(depth.shape) * (look.depth_noise * depth * depth)
        noisy = np.clip(noisy, 0.0, DEPTH_MAX_M)
        start = int(rng.integers(0, len(self._holes) - depth.size))
        noisy[self._holes[start:start + depth.size].reshape(depth.shape) < look.depth_dropout] = 0.0
        noisy[depth < 0.2] = 0.0  # a stereo depth camera sees nothing this close
        return noisy
