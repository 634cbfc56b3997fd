"""Simulated RGB-D scanning: a hand-held trajectory, noisy structured-light depth, and
volumetric fusion into a truncated SDF from which the scan mesh is extracted.

- Depth is ray cast with Embree (through trimesh) at a reduced resolution of a
  Structure-sensor-like camera (58 x 45 degrees field of view).
- Noise, after what structured-light sensors do: axial noise growing with the square of
  the distance (sigma = 1.2 mm + 1.9 mm (z - 0.4 m)^2, the Kinect model of Nguyen et al.
  2012), disparity quantisation (1/8 pixel), lost returns at grazing angles, in the
  projector's shadow beside depth edges and on thin, isolated structures, random
  dropout blobs, a limited range, and a small drift of the estimated camera pose.
- Fusion (Curless and Levoy 1996): projective truncated signed distances averaged in
  3 cm voxels, truncated at 15 cm; voxels never observed are unknown. Colours are fused
  near the surface. The mesh is the zero level set (marching cubes) of observed voxels.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from ..core.fusion import Camera, DepthRenderer, FusedVolume, crop_to_observed, extract_mesh, fuse, look_at
from ..core.geometry import so3_exp
from .rooms import in_quad


@dataclass
class SceneGeometry:
    mesh: trimesh.Trimesh       # everything the sensor can see
    face_instance: np.ndarray   # (F,) instance of each face: 0 the room shell, then objects, then clutter
    colours: np.ndarray         # (instances, 3) base colour of each instance, 0..1


def trajectory(room, rng, n_frames: int, targets: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """Camera poses (R, eye) of a person walking part of a loop through the room's free space at
    eye height, looking at furniture; backs, undersides and some corners stay unseen."""
    (x0, y0), (x1, y1) = room.bounds
    free = []
    for _ in range(400):
        p = rng.uniform([x0 + 0.5, y0 + 0.5], [x1 - 0.5, y1 - 0.5])
        if room.contains(p[None], 0.5)[0] and not any(in_quad(p, pl.footprint, -0.3) for pl in room.placements):
            free.append(p)
        if len(free) >= 7:
            break
    if len(free) < 2:
        free = [np.array([(x0 + x1) / 2, (y0 + y1) / 2]), np.array([(x0 + x1) / 2 + 0.3, (y0 + y1) / 2])]
    free = np.asarray(free)
    centre = free.mean(0)
    order = np.argsort(np.arctan2(free[:, 1] - centre[1], free[:, 0] - centre[0]))
    loop = np.vstack([free[order], free[order][:1]])
    # Walk a part of the loop (never the whole room), sampled evenly by distance.
    seg = np.linalg.norm(np.diff(loop, axis=0), axis=1)
    s = np.concatenate([[0], np.cumsum(seg)])
    start = rng.uniform(0, s[-1])
    walked = s[-1] * rng.uniform(0.7, 1.0)
    path_s = (start + np.linspace(0, walked, n_frames)) % s[-1]
    xy = np.stack([np.interp(path_s, s, loop[:, 0]), np.interp(path_s, s, loop[:, 1])], 1)
    height = rng.uniform(1.25, 1.65) + 0.03 * np.sin(np.linspace(0, 6 * np.pi, n_frames))
    # Look at a slowly changing sequence of targets: mostly furniture, sometimes a sweep of the walls.
    n_keys = max(2, n_frames // 20)
    walls = room.walls()
    keys = []
    for _ in range(n_keys):
        if len(targets) and rng.random() < 0.65:
            keys.append(targets[rng.integers(len(targets))] + rng.normal(0, 0.2, 3) * [1, 1, 0.3])
        else:
            a, b, _ = walls[rng.integers(len(walls))]
            keys.append(np.array([*(a + (b - a) * rng.uniform(0.1, 0.9)), rng.uniform(0.3, 1.6)]))
    keys = np.asarray(keys)
    t = np.linspace(0, n_keys - 1, n_frames)
    look = np.stack([np.interp(t, np.arange(n_keys), keys[:, i]) for i in range(3)], 1)
    poses = []
    for i in range(n_frames):
        eye = np.array([xy[i, 0], xy[i, 1], height[i]])
        target = look[i]
        if np.linalg.norm(target[:2] - eye[:2]) < 0.6:  # too close to look at: look ahead instead
            ahead = xy[min(i + 1, n_frames - 1)] - xy[max(i - 1, 0)]
            target = eye + np.array([*(ahead / (np.linalg.norm(ahead) + 1e-9)), -0.4])
        poses.append((look_at(eye, target), eye))
    return poses


class DepthSensor:
    """Ray-cast depth and colour with a structured-light noise model."""

    BASELINE_FOCAL = 43.5  # focal (px, at 640 wide) x baseline (m) of a Kinect-class sensor: disparity = fb / z

    def __init__(self, geometry: SceneGeometry, camera: Camera, rng):
        self.geometry, self.camera, self.rng = geometry, camera, rng
        self.renderer = DepthRenderer(geometry.mesh, camera)
        self.face_normals = np.asarray(geometry.mesh.face_normals)

    def capture(self, R: np.ndarray, eye: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(depth (H, W) metres along the optical axis, 0 where lost; colour (H, W, 3) 0..1)."""
        cam = self.camera
        dirs, loc, ray_idx, tri = self.renderer.cast(R, eye)
        depth = np.zeros(len(dirs))
        colour = np.zeros((len(dirs), 3))
        if len(ray_idx):
            z = (loc - eye) @ R[:, 2]
            cos_inc = np.abs(np.sum(self.face_normals[tri] * dirs[ray_idx], axis=1))
            # Grazing returns are lost: always below ~8 degrees, often below ~25.
            keep = self.rng.random(len(z)) < np.clip((cos_inc - 0.12) / 0.3, 0, 1)
            keep &= (z > cam.min_range) & (z < cam.max_range)
            z = z + self.rng.normal(0, 1, len(z)) * (0.0012 + 0.0019 * (z - 0.4) ** 2)
            fb = self.BASELINE_FOCAL * cam.width / 640
            disparity = np.round(fb / np.maximum(z, 1e-3) * 8 * 640 / cam.width) / (8 * 640 / cam.width)
            z = fb / np.maximum(disparity, 1e-6)
            depth[ray_idx[keep]] = z[keep]
            inst = self.geometry.face_instance[tri]
            shade = 0.55 + 0.45 * cos_inc
            colour[ray_idx] = self.geometry.colours[inst] * shade[:, None]
        depth = depth.reshape(cam.height, cam.width)
        colour = colour.reshape(cam.height, cam.width, 3)
        depth = self._lose_returns(depth)
        exposure = self.rng.uniform(0.85, 1.15)
        colour = np.clip(colour * exposure + self.rng.normal(0, 0.02, colour.shape), 0, 1)
        return depth, colour

    def _lose_returns(self, depth: np.ndarray) -> np.ndarray:
        valid = depth > 0
        # The projector's shadow: a pixel or two lost beside each edge where the depth jumps back.
        left = np.zeros_like(depth)
        left[:, 1:] = depth[:, :-1]
        jump = valid & (left > 0) & (depth - left > 0.04 * depth)
        shadow = jump.copy()
        shadow[:, 1:] |= jump[:, :-1]
        # Thin and isolated structures: few valid neighbours at a similar depth.
        padded = np.pad(depth, 1)
        similar = np.zeros(depth.shape, dtype=np.int32)
        for dy in (0, 1, 2):
            for dx in (0, 1, 2):
                nb = padded[dy:dy + depth.shape[0], dx:dx + depth.shape[1]]
                similar += (nb > 0) & (np.abs(nb - depth) < 0.03 * np.maximum(depth, 1e-3))
        isolated = valid & (similar < 4) & (self.rng.random(depth.shape) < 0.7)
        # Dropout blobs (specular and dark surfaces, interference).
        coarse = self.rng.random((depth.shape[0] // 8 + 1, depth.shape[1] // 8 + 1)) < 0.04
        blobs = np.kron(coarse, np.ones((8, 8), dtype=bool))[:depth.shape[0], :depth.shape[1]]
        out = depth.copy()
        out[shadow | isolated | blobs] = 0.0
        return out


def scan_room(geometry: SceneGeometry, room, rng, n_frames: int = 120, camera: Camera | None = None,
              drift: bool = True) -> tuple[FusedVolume, trimesh.Trimesh, int]:
    """Scan a scene: walk, capture, fuse (with the drifting pose estimate), extract the mesh.
    Returns the volume, the mesh and the number of frames."""
    camera = camera or Camera()
    targets = np.array([p.pose.t + [0, 0, 0.3] for p in room.placements]) if room.placements else np.zeros((0, 3))
    sensor = DepthSensor(geometry, camera, rng)
    poses = trajectory(room, rng, n_frames, targets)
    frames = []
    drift_t, drift_r = np.zeros(3), np.zeros(3)
    for R, eye in poses:
        depth, colour = sensor.capture(R, eye)
        if drift:  # the tracker's estimate wanders off a little: a random walk
            drift_t = drift_t + rng.normal(0, 0.0012, 3)
            drift_r = drift_r + rng.normal(0, np.radians(0.04), 3)
        frames.append((depth.astype(np.float32), colour.astype(np.float32), so3_exp(drift_r) @ R, eye + drift_t))
    (x0, y0), (x1, y1) = room.bounds
    lo = np.array([x0 - 0.1, y0 - 0.1, -0.1])
    hi = np.array([x1 + 0.1, y1 + 0.1, room.height + 0.1])
    volume = crop_to_observed(fuse(frames, camera, lo, hi))
    return volume, extract_mesh(volume), len(frames)


