"""A vectorised ray caster for the procedural scenes, with exact z-depth.

One ray goes through every pixel centre; depth is that ray's, never an average across an edge.
Anti-aliasing is adaptive quincunx supersampling: a pixel's colour is 1/2 its centre sample plus
1/8 of each of its 4 corner samples (corners are shared between neighbouring pixels, and the
filter is centred on the pixel centre, so the image stays registered to the intrinsics). A corner
gets a ray of its own only where the centres around it do not all see the same object, i.e. on
silhouettes, and that ray is tested against the ground and the objects those centres see;
elsewhere the corner's colour is the centre's, since textures are already filtered over the pixel
footprint (see `textures.py`). So about 1.1 rays are cast per pixel, and 5 samples anti-alias
every silhouette wider than a pixel.

Ray directions are R K^-1 [u, v, 1], unnormalised, so a ray's parameter t at a hit *is* the hit's
camera z: depth comes out of the intersection directly. Each primitive is tested only against the
rays inside the screen rectangle of its bounding box (clipped to the near plane): all
(primitive, ray) pairs of a frame are built and intersected at once, one array operation per step,
and the nearest hit per ray is kept.

A scene with a `Lighting` (the evaluation worlds', `family.py`) has its own ambient light, haze
(`_haze`) and, where asked, shadows: a ray from each shaded point towards the sun is tested against
the objects whose bounding boxes cover the point seen from the sun (`_sunlit`). A scene without one
is lit as it always was.
"""

from __future__ import annotations

import numpy as np

from vid2depth.data.synthetic.materials import SurfaceHits, ground_albedo, object_albedo, sky_color
from vid2depth.data.synthetic.scene import UNKNOWN_KIND, Lighting, Scene, ShapeType

NEAR = 0.05
"""Nearest hit distance (m); also the near plane used to clip bounding boxes before projecting."""
MAX_DEPTH = 250.0
"""Primitives and ground beyond this z-depth (m) are not drawn (sky shows there)."""
AMBIENT = 0.35
"""Ambient light for vertical faces; upward-facing faces get up to 0.15 more (light from the sky)."""
SKY, GROUND = -1, -2
_DEPTH_BATCHES = 10
"""Objects are intersected in this many batches, nearest first, to skip occluded ones."""

_BOX_EDGES = np.array([(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1])


def _check_intrinsics(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"intrinsics must be 3x3, got shape {K.shape}")
    if not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"intrinsics must be finite with positive focal lengths, got fx={K[0, 0]}, fy={K[1, 1]}")
    if np.any(K[[0, 1, 2, 2, 2], [1, 0, 0, 1, 2]] != [0, 0, 0, 0, 1]):
        raise ValueError(f"intrinsics must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
    return K


class Renderer:
    """Renders `Scene`s at a fixed image size and intrinsics.

    Args:
        height, width: image size in pixels.
        K: (3, 3) intrinsics of that image.
    """

    def __init__(self, height: int, width: int, K: np.ndarray) -> None:
        if height < 1 or width < 1:
            raise ValueError(f"image size must be positive, got {height}x{width}")
        self.height, self.width = int(height), int(width)
        self.K = _check_intrinsics(K)
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        # Normalised camera coordinates of the pixel centres and of the pixel corners (offset -1/2).
        self._xn = ((np.arange(self.width + 1) - cx) / fx).astype(np.float32)
        self._yn = ((np.arange(self.height + 1) - cy) / fy).astype(np.float32)
        self._xn_corner = self._xn - np.float32(0.5 / fx)
        self._yn_corner = self._yn - np.float32(0.5 / fy)
        rows, cols = np.divmod(np.arange(self.height * self.width), self.width)
        self._xn_flat, self._yn_flat = self._xn[cols], self._yn[rows]  # centre rays, row-major

    def render(self, scene: Scene, T_world_cam: np.ndarray, exposure: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Render one frame: image (H, W, 3) and depth (H, W), as `render_with_mask` returns them."""
        image, depth, _ = self.render_with_labels(scene, T_world_cam, exposure)
        return image, depth

    def render_with_mask(
        self, scene: Scene, T_world_cam: np.ndarray, exposure: float = 1.0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render one frame, with the mask of the pixels that see a moving object: image, depth
        and moving (H, W) bool, true where `render_with_labels`' label is not -1."""
        image, depth, labels = self.render_with_labels(scene, T_world_cam, exposure)
        return image, depth, labels != -1

    def render_with_labels(
        self, scene: Scene, T_world_cam: np.ndarray, exposure: float = 1.0
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render one frame, with what moving object each pixel sees.

        Args:
            scene: the scene; its first `scene.num_moving` objects are the moving ones, of the
                vehicle kinds `scene.moving_kinds` where it has them.
            T_world_cam: (4, 4) camera-to-world pose in the scene's world frame.
            exposure: gain applied to the linear colour before clipping.

        Returns:
            image (H, W, 3) float32 in [0, 1]; depth (H, W) float32 z-depth in metres, 0 where a
            ray hits nothing (sky); labels (H, W) int8: -1 where the pixel centre's ray hits no
            moving object, else the kind (index into `VEHICLE_KINDS`) of the vehicle it hits, or
            `UNKNOWN_KIND` for a moving object without one (so exactly where the depth is a
            moving object's, labels != -1).
        """
        H, W = self.height, self.width
        R, origin, dirs, t, ids = self._trace_centres(scene, T_world_cam)
        centre = self._shade(scene, origin, t, ids, dirs).reshape(H, W, 3)
        depth, labels = self._depth_and_labels(scene, t, ids)

        # Corners whose 4 surrounding centres (edge-replicated at the border) do not agree.
        around = np.pad(ids.reshape(H, W), 1, mode="edge")
        first = around[:-1, :-1]
        needed = ~((first == around[:-1, 1:]) & (first == around[1:, :-1]) & (first == around[1:, 1:]))
        corner_rows, corner_cols = np.nonzero(needed)
        corner_dirs = _directions(R, self._xn_corner[corner_cols], self._yn_corner[corner_rows])
        # A corner is tested against what its 4 neighbouring centres see: an object seen by none
        # of them is thinner than a pixel there, and its sliver would alias anyway.
        candidates = np.stack([a[corner_rows, corner_cols] for a in (first, around[:-1, 1:], around[1:, :-1],
                                                                      around[1:, 1:])], axis=1)
        t_k, ids_k = self._trace_candidates(scene, origin, corner_dirs, candidates)
        corner = np.zeros((H + 1, W + 1, 3), dtype=np.float32)
        corner[corner_rows, corner_cols] = self._shade(scene, origin, t_k, ids_k, corner_dirs)

        image = centre.copy()
        edge = needed[:-1, :-1] | needed[:-1, 1:] | needed[1:, :-1] | needed[1:, 1:]
        pi, pj = np.nonzero(edge)
        own = centre[pi, pj]
        blend = 0.5 * own
        for di in (0, 1):
            for dj in (0, 1):
                blend += 0.125 * np.where(needed[pi + di, pj + dj][:, None], corner[pi + di, pj + dj], own)
        image[pi, pj] = blend
        return np.clip(image * np.float32(exposure), 0.0, 1.0), depth, labels

    def depth_with_labels(self, scene: Scene, T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Depth (H, W) and labels (H, W) of one frame, as `render_with_labels` returns them,
        without shading it (the pixel-centre rays only)."""
        _, _, _, t, ids = self._trace_centres(scene, T_world_cam)
        return self._depth_and_labels(scene, t, ids)

    def _trace_centres(self, scene: Scene, T_world_cam: np.ndarray):
        """R, origin, and the pixel-centre rays' directions and nearest hits (see `_trace`)."""
        T = np.asarray(T_world_cam, dtype=np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"T_world_cam must be a finite 4x4 matrix, got shape {T.shape}")
        R, origin = T[:3, :3], T[:3, 3]
        bounds = self._screen_bounds(scene, R, origin)
        dirs = _directions(R, self._xn_flat, self._yn_flat)
        t, ids = self._trace(scene, origin, dirs, bounds)
        return R, origin, dirs, t, ids

    def _depth_and_labels(self, scene: Scene, t: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The pixel-centre rays' z-depth (H, W), 0 on the sky, and moving-object labels (H, W)."""
        depth = np.where(ids == SKY, 0.0, t).astype(np.float32).reshape(self.height, self.width)
        hit = (ids >= 0) & (ids < scene.num_moving)
        labels = np.full(ids.shape, -1, dtype=np.int8)
        if hit.any():
            if len(scene.moving_kinds) != scene.num_moving:
                labels[hit] = UNKNOWN_KIND
            else:
                labels[hit] = np.asarray(scene.moving_kinds, dtype=np.int8)[ids[hit]]
        return depth, labels.reshape(self.height, self.width)

    def _screen_bounds(self, scene: Scene, R: np.ndarray, origin: np.ndarray):
        """Objects that may be visible (n,), their screen rectangles (u0, u1, v0, v1) and nearest z."""
        objects = scene.objects
        radius = np.linalg.norm(objects.half, axis=1)
        forward = (objects.center - origin) @ R[:, 2]
        candidates = np.nonzero((forward > -radius) & (forward - radius < MAX_DEPTH))[0]
        cam = (objects.corners[candidates] - origin) @ R  # (n, 8, 3) camera coordinates
        a, b = cam[:, _BOX_EDGES[:, 0]], cam[:, _BOX_EDGES[:, 1]]  # (n, 12, 3) edge endpoints
        za, zb = a[..., 2], b[..., 2]
        crosses = (za - NEAR) * (zb - NEAR) < 0
        with np.errstate(divide="ignore", invalid="ignore"):
            frac = np.where(crosses, (NEAR - za) / (zb - za), 0.0)
        points = np.concatenate([cam, a + frac[..., None] * (b - a)], axis=1)  # (n, 20, 3): clipped hull
        valid = np.concatenate([cam[..., 2] >= NEAR, crosses], axis=1)
        z = np.where(valid, points[..., 2], 1.0)
        u = self.K[0, 0] * points[..., 0] / z + self.K[0, 2]
        v = self.K[1, 1] * points[..., 1] / z + self.K[1, 2]
        u0, u1 = np.where(valid, u, np.inf).min(axis=1), np.where(valid, u, -np.inf).max(axis=1)
        v0, v1 = np.where(valid, v, np.inf).min(axis=1), np.where(valid, v, -np.inf).max(axis=1)
        nearest = np.where(valid, points[..., 2], np.inf).min(axis=1)
        keep = valid.any(axis=1) & (u1 >= -1) & (u0 <= self.width) & (v1 >= -1) & (v0 <= self.height)
        return candidates[keep], u0[keep], u1[keep], v0[keep], v1[keep], nearest[keep]

    def _trace(self, scene: Scene, origin, dirs, bounds):
        """Nearest hit of the pixel-centre rays `dirs` (H*W, 3), row-major.

        Returns t (z-depth, inf on a miss) and id (object index, GROUND or SKY), (H*W,) each.
        """
        t, ids = _ground_hits(origin, dirs)
        components = np.ascontiguousarray(dirs.T)  # (3, n): the pair loops read rows contiguously
        visible, u0, u1, v0, v1, nearest = bounds
        c0 = np.clip(np.ceil(u0 - 1e-3), 0, self.width).astype(np.int64)
        c1 = np.clip(np.floor(u1 + 1e-3) + 1, 0, self.width).astype(np.int64)
        r0 = np.clip(np.ceil(v0 - 1e-3), 0, self.height).astype(np.int64)
        r1 = np.clip(np.floor(v1 + 1e-3) + 1, 0, self.height).astype(np.int64)
        # Near objects first: a far object's pairs are skipped where a nearer hit is already
        # closer than the object's nearest point (most of a street's or a park's far objects).
        order = np.argsort(nearest, kind="stable")
        for batch in np.array_split(order, _DEPTH_BATCHES):
            if len(batch) == 0:
                continue
            batch = np.sort(batch)  # object order, so each shape's pairs form one run
            slot, row, col = _rect_pairs(r0[batch], r1[batch], c0[batch], c1[batch])
            slot = batch[slot]
            ray = row * self.width + col
            keep = t[ray] > nearest[slot]
            _keep_nearest(scene, origin, components, visible, slot[keep], ray[keep], t, ids)
        return t, ids

    @staticmethod
    def _trace_candidates(scene: Scene, origin, dirs, candidates):
        """Nearest hit of rays `dirs` (n, 3) among the ground and `candidates` (n, k) object ids."""
        t, ids = _ground_hits(origin, dirs)
        ray = np.repeat(np.arange(len(dirs), dtype=np.int32), candidates.shape[1])
        slot = candidates.reshape(-1)
        keep = slot >= 0
        ray, slot = ray[keep], slot[keep]
        order = np.argsort(slot, kind="stable")  # object order, so each shape's pairs form one run
        components = np.ascontiguousarray(dirs.T)
        _keep_nearest(scene, origin, components, np.arange(len(scene.objects)), slot[order], ray[order], t, ids)
        return t, ids

    def _shade(self, scene: Scene, origin, t, ids, dirs) -> np.ndarray:
        """Lit colour (n, 3) float32 of every ray's hit."""
        color = np.empty((len(dirs), 3), dtype=np.float32)
        pixel_angle = np.float32(1.0 / self.K[0, 0])

        lighting = scene.lighting
        sky = np.nonzero(ids == SKY)[0]
        if len(sky):
            color[sky] = sky_color(dirs[sky], scene)

        ground = np.nonzero(ids == GROUND)[0]
        if len(ground):
            tg, dg = t[ground], dirs[ground]
            x = origin[0] + tg.astype(np.float64) * dg[:, 0]
            z = origin[2] + tg.astype(np.float64) * dg[:, 2]
            cos_incidence = dg[:, 1] / np.sqrt(dg[:, 0] ** 2 + dg[:, 1] ** 2 + dg[:, 2] ** 2)
            footprint = tg * pixel_angle / np.maximum(cos_incidence, 0.3)
            up = np.array([[0.0, -1.0, 0.0]], dtype=np.float32)
            if lighting is None:
                light = _lighting(up, scene.sun)
            else:
                points = np.stack([x, np.zeros_like(x), z], axis=1)
                sunlit = _sunlit(scene, points, np.full(len(ground), GROUND)) if lighting.shadows else None
                light = _lighting(up, scene.sun, lighting.ambient, sunlit)
            color[ground] = ground_albedo(scene, x, z, footprint) * light

        hit = np.nonzero(ids >= 0)[0]
        if len(hit):
            color[hit] = self._shade_objects(scene, origin, t[hit], ids[hit], dirs[hit], pixel_angle)
        if lighting is not None and lighting.haze > 0:
            color[:] = _haze(color, t, ids, dirs, lighting)
        return color

    @staticmethod
    def _shade_objects(scene: Scene, origin, t, index, dirs, pixel_angle) -> np.ndarray:
        objects = scene.objects
        offset = t[:, None] * dirs  # hit point relative to the camera
        point = offset + origin.astype(np.float32)
        local = offset - (objects.center - origin).astype(np.float32)[index]  # relative to the centre
        half = objects.half[index]
        shape = objects.shape[index]
        normal = np.empty_like(local)
        axis = np.full(len(index), -1, dtype=np.int64)
        # Vertical faces run u along the face from one edge and v up from the ground.
        u = np.zeros(len(index), dtype=np.float32)
        v = -point[:, 1]

        boxes = np.nonzero(shape == ShapeType.BOX)[0]
        if len(boxes):
            cos, sin = (c[index[boxes]] for c in objects.yaw_cos_sin)
            rel = local[boxes]
            q = np.stack([cos * rel[:, 0] - sin * rel[:, 2], rel[:, 1], sin * rel[:, 0] + cos * rel[:, 2]], axis=1)
            h = half[boxes]
            # A box hit lies on the face whose axis has the largest |q| / half-extent.
            face = np.argmax(np.abs(q) / h, axis=1)
            rows = np.arange(len(boxes))
            n_local = np.zeros_like(q)
            n_local[rows, face] = np.sign(q[rows, face])
            normal[boxes] = np.stack([cos * n_local[:, 0] + sin * n_local[:, 2], n_local[:, 1],
                                      -sin * n_local[:, 0] + cos * n_local[:, 2]], axis=1)
            top = face == 1  # a box top uses its local (x, z)
            u[boxes] = np.where(face == 0, q[:, 2] + h[:, 2], np.where(top, q[:, 0], q[:, 0] + h[:, 0]))
            v[boxes] = np.where(top, q[:, 2], v[boxes])
            axis[boxes] = face
        # Round shapes ignore yaw (they are symmetric about the vertical).
        cylinders = np.nonzero(shape == ShapeType.CYLINDER)[0]
        if len(cylinders):
            rel, radius = local[cylinders], half[cylinders, 0]
            normal[cylinders] = rel * (np.array([1.0, 0.0, 1.0], dtype=np.float32) / radius[:, None])
            u[cylinders] = np.arctan2(rel[:, 2], rel[:, 0]) * radius
        spheres = np.nonzero(shape == ShapeType.SPHERE)[0]
        if len(spheres):
            normal[spheres] = local[spheres] / half[spheres, :1]

        cos_incidence = np.abs(normal[:, 0] * dirs[:, 0] + normal[:, 1] * dirs[:, 1] + normal[:, 2] * dirs[:, 2])
        cos_incidence /= np.linalg.norm(dirs, axis=1)
        footprint = t * pixel_angle / np.maximum(cos_incidence, 0.3)
        hits = SurfaceHits(point, axis, u, v, footprint, index)
        lighting = scene.lighting
        if lighting is None:
            return object_albedo(scene, hits) * _lighting(normal, scene.sun)
        sunlit = None
        if lighting.shadows:  # only faces towards the sun can be shaded from it
            sunlit = np.zeros(len(index), dtype=np.float32)
            facing = np.nonzero(normal @ scene.sun.astype(np.float32) > 0)[0]
            sunlit[facing] = _sunlit(scene, point[facing], index[facing])
        return object_albedo(scene, hits) * _lighting(normal, scene.sun, lighting.ambient, sunlit)


def _ground_hits(origin: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """t and id (GROUND or SKY) of rays `dirs` (n, 3) against the ground plane y = 0 alone."""
    t = np.full(len(dirs), np.inf, dtype=np.float32)
    ids = np.full(len(dirs), SKY, dtype=np.int32)
    height = -float(origin[1])
    if height > 0:
        with np.errstate(divide="ignore"):
            t_ground = np.where(dirs[:, 1] > 0, np.float32(height) / dirs[:, 1], np.float32(np.inf))
        on_ground = t_ground < MAX_DEPTH
        t[on_ground] = t_ground[on_ground]
        ids[on_ground] = GROUND
    return t, ids


def _keep_nearest(scene: Scene, origin, components, visible, slot, ray, t, ids) -> None:
    """Intersect the pairs (object visible[slot], ray) and keep each ray's nearest hit in t, ids.

    `components` (3, n) are the rays' directions, component-major.
    """
    if len(ray) == 0:
        return
    t_pair = _intersect(scene, origin, visible, slot, components[:, ray])
    closer = t_pair < t[ray]
    slot, ray, t_pair = slot[closer], ray[closer], t_pair[closer]
    np.minimum.at(t, ray, t_pair)
    won = t_pair == t[ray]
    ids[ray[won]] = visible[slot[won]]


def _directions(R: np.ndarray, xn: np.ndarray, yn: np.ndarray) -> np.ndarray:
    """World directions R @ [xn, yn, 1] of rays (n, 3) float32; their camera z is 1."""
    R32 = R.astype(np.float32)
    return np.stack([R32[i, 0] * xn + R32[i, 1] * yn + R32[i, 2] for i in range(3)], axis=1)


def _rect_pairs(r0, r1, c0, c1):
    """All (rectangle, row, col) triples of the grid cells in rectangles [r0, r1) x [c0, c1)."""
    width = np.maximum(c1 - c0, 0).astype(np.int32)
    area = np.maximum(r1 - r0, 0).astype(np.int32) * width
    total = int(area.sum())
    slot = np.repeat(np.arange(len(area), dtype=np.int32), area)
    k = np.arange(total, dtype=np.int32) - np.repeat(np.cumsum(area, dtype=np.int32) - area, area)  # index within the rectangle
    w = np.repeat(width, area)
    row, col = np.divmod(k, w)
    return slot, np.repeat(r0.astype(np.int32), area) + row, np.repeat(c0.astype(np.int32), area) + col


def _intersect(scene: Scene, origin, visible, slot, d) -> np.ndarray:
    """t (P,) of the first hit of each (object, ray) pair, inf on a miss; rays start at `origin`.

    `d` (3, P) are the pairs' ray directions. Objects are sorted by shape, so the pairs of each
    shape form one contiguous run. Arrays are component-major, (3, ...), for contiguous rows.
    """
    objects = scene.objects
    centre = (objects.center[visible] - origin).T.astype(np.float32)  # (3, n) relative to the camera
    half = objects.half[visible].T
    shape = objects.shape[visible][slot]
    starts = np.searchsorted(shape, [ShapeType.BOX, ShapeType.CYLINDER, ShapeType.SPHERE, len(ShapeType)])
    t = np.empty(len(slot), dtype=np.float32)
    with np.errstate(divide="ignore", invalid="ignore"):
        run = slice(starts[0], starts[1])
        if run.start < run.stop:
            cos, sin = (c[visible] for c in objects.yaw_cos_sin)
            # The camera (the rays' origin) in each box's frame; slab bounds relative to it.
            o = -np.stack([cos * centre[0] - sin * centre[2], centre[1], sin * centre[0] + cos * centre[2]])
            k = slot[run]
            t[run] = _hit_boxes(d[:, run], cos[k], sin[k], (-half - o)[:, k], (half - o)[:, k])
        run = slice(starts[1], starts[2])
        if run.start < run.stop:
            k = slot[run]
            t[run] = _hit_cylinders(d[:, run], centre[:, k], half[0, k], half[1, k])
        run = slice(starts[2], starts[3])
        if run.start < run.stop:
            k = slot[run]
            t[run] = _hit_spheres(d[:, run], centre[:, k], half[0, k])
    return t


def _hit_boxes(d, cos, sin, low, high) -> np.ndarray:
    """Slab test of rays `d` (3, P) against boxes; `low`/`high` (3, P) are the slabs relative to the
    camera in each box's frame, rotated by `cos`/`sin` of its yaw."""
    local = (cos * d[0] - sin * d[2], d[1], sin * d[0] + cos * d[2])
    near = np.full(d.shape[1], -np.inf, dtype=np.float32)
    far = np.full(d.shape[1], np.inf, dtype=np.float32)
    for axis in range(3):
        inverse = 1.0 / local[axis]
        a, b = low[axis] * inverse, high[axis] * inverse
        np.maximum(near, np.minimum(a, b), out=near)
        np.minimum(far, np.maximum(a, b), out=far)
    return np.where((near <= far) & (near > NEAR), near, np.float32(np.inf))


def _hit_cylinders(d, centre, radius, half_height) -> np.ndarray:
    """Rays `d` (3, P) from the origin against the sides of vertical cylinders at `centre` (3, P)."""
    a = d[0] * d[0] + d[2] * d[2]
    b = centre[0] * d[0] + centre[2] * d[2]  # minus half the linear coefficient
    c = centre[0] * centre[0] + centre[2] * centre[2] - radius * radius
    disc = b * b - a * c
    t = (b - np.sqrt(disc)) / a
    ok = (disc >= 0) & (t > NEAR) & (np.abs(t * d[1] - centre[1]) <= half_height)
    return np.where(ok, t, np.float32(np.inf))


def _hit_spheres(d, centre, radius) -> np.ndarray:
    """Rays `d` (3, P) from the origin against spheres at `centre` (3, P)."""
    a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    b = centre[0] * d[0] + centre[1] * d[1] + centre[2] * d[2]
    c = centre[0] * centre[0] + centre[1] * centre[1] + centre[2] * centre[2] - radius * radius
    disc = b * b - a * c
    t = (b - np.sqrt(disc)) / a
    return np.where((disc >= 0) & (t > NEAR), t, np.float32(np.inf))


def _lighting(normal: np.ndarray, sun: np.ndarray, ambient: float = AMBIENT,
              sunlit: np.ndarray | None = None) -> np.ndarray:
    """Lambertian light (M, 1): ambient (more for upward faces) plus the sun, times `sunlit` (M,)
    where given (0 in a shadow)."""
    up = np.clip(-normal[:, 1], 0.0, 1.0)
    diffuse = np.clip(normal @ sun.astype(np.float32), 0.0, 1.0)
    if sunlit is not None:
        diffuse = diffuse * sunlit
    return (ambient + 0.15 * up + (1.0 - ambient) * diffuse).astype(np.float32)[:, None]


HAZE_HEIGHT = 100.0
"""Thickness (m) of the hazy air that a ray towards the sky crosses when it looks straight up;
a ray at elevation e crosses HAZE_HEIGHT / sin(e) of it."""
SHADOW_CELL = 2.0
"""Cell size (m) of the grid, in the plane seen from the sun, that pairs points with the objects
that may shade them."""


def _haze(color: np.ndarray, t: np.ndarray, ids: np.ndarray, dirs: np.ndarray, lighting: Lighting) -> np.ndarray:
    """`color` (M, 3) seen through `lighting.haze`: a hit at distance d keeps exp(-haze d) of its
    colour; the sky takes the haze's colour near the horizon."""
    norm = np.linalg.norm(dirs, axis=1)
    elevation = np.clip(-dirs[:, 1] / norm, 1e-3, 1.0)
    distance = np.where(ids == SKY, HAZE_HEIGHT / elevation, t * norm)
    kept = np.exp(-np.float32(lighting.haze) * distance).astype(np.float32)[:, None]
    return color * kept + np.asarray(lighting.haze_color, dtype=np.float32) * (1.0 - kept)


def _sunlit(scene: Scene, points: np.ndarray, own: np.ndarray) -> np.ndarray:
    """1 where the ray from each point (M, 3) towards the sun meets no object but the point's own
    (`own` (M,) its object index, or GROUND), else 0; (M,) float32.

    Each object's bounding box, seen from the sun (projected on the plane perpendicular to it),
    covers some cells of a `SHADOW_CELL` grid; a point is tested only against the objects that
    cover its cell, with the camera rays' intersection tests (the ray starts at the point).
    """
    objects = scene.objects
    lit = np.ones(len(points), dtype=np.float32)
    if len(objects) == 0 or len(points) == 0:
        return lit
    sun = np.asarray(scene.sun, dtype=np.float64)
    e1 = np.cross(sun, [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(sun, e1)
    basis = np.stack([e1, e2], axis=1)  # (3, 2)
    corners = objects.corners @ basis  # (N, 8, 2): the boxes seen from the sun
    low, high = corners.min(axis=1), corners.max(axis=1)
    seen = points.astype(np.float64) @ basis  # (M, 2)
    origin = seen.min(axis=0)
    cells = np.floor((seen.max(axis=0) - origin) / SHADOW_CELL).astype(np.int64) + 1
    c0 = np.clip(np.floor((low - origin) / SHADOW_CELL).astype(np.int64), 0, cells)
    c1 = np.clip(np.floor((high - origin) / SHADOW_CELL).astype(np.int64) + 1, 0, cells)
    # Objects towards the sun from some point: the others cannot shade anything seen.
    reach = (objects.corners @ sun).max(axis=1)
    ahead = reach > (points @ sun).min()
    candidates = np.nonzero(ahead & (c1[:, 0] > c0[:, 0]) & (c1[:, 1] > c0[:, 1]))[0]
    slot, row, col = _rect_pairs(c0[candidates, 0], c1[candidates, 0], c0[candidates, 1], c1[candidates, 1])
    cell_of_pair = row.astype(np.int64) * cells[1] + col
    order = np.argsort(cell_of_pair, kind="stable")
    cell_objects = candidates[slot[order]]
    starts = np.searchsorted(cell_of_pair[order], np.arange(cells[0] * cells[1] + 1))
    point_cell = np.minimum(np.floor((seen - origin) / SHADOW_CELL).astype(np.int64), cells - 1)
    flat = point_cell[:, 0] * cells[1] + point_cell[:, 1]
    first, count = starts[flat], starts[flat + 1] - starts[flat]
    ray = np.repeat(np.arange(len(points)), count)
    k = np.arange(len(ray)) - np.repeat(np.cumsum(count) - count, count)  # index within the cell's list
    obj = cell_objects[np.repeat(first, count) + k]
    # Not the point's own object (convex: it shades only the faces turned away from the sun), and
    # only objects reaching further towards the sun than the point.
    keep = (obj != own[ray]) & (reach[obj] > (points @ sun)[ray])
    ray, obj = ray[keep], obj[keep]
    order = np.argsort(objects.shape[obj], kind="stable")  # one run per shape
    ray, obj = ray[order], obj[order]
    shaded = np.zeros(len(points), dtype=bool)
    for shape in ShapeType:
        run = np.nonzero(objects.shape[obj] == shape)[0]
        if len(run) == 0:
            continue
        r, o = ray[run], obj[run]
        d = np.repeat(sun.astype(np.float32)[:, None], len(run), axis=1)  # (3, P)
        centre = (objects.center[o] - points[r]).T.astype(np.float32)  # (3, P), relative to the ray's start
        half = objects.half[o].T
        with np.errstate(divide="ignore", invalid="ignore"):
            if shape == ShapeType.BOX:
                cos, sin = (c[o] for c in objects.yaw_cos_sin)
                start = -np.stack([cos * centre[0] - sin * centre[2], centre[1], sin * centre[0] + cos * centre[2]])
                t = _hit_boxes(d, cos, sin, -half - start, half - start)
            elif shape == ShapeType.CYLINDER:
                t = _hit_cylinders(d, centre, half[0], half[1])
            else:
                t = _hit_spheres(d, centre, half[0])
        shaded[r[np.isfinite(t)]] = True
    lit[shaded] = 0.0
    return lit
