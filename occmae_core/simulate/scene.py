"""A procedural street scene: geometry, per-point labels, ray casting and true occupancy.

World frame: the street runs along +x, its centre line at y = 0. The road surface is ``z = slope * x`` for
``|y| < road_half_width``; sidewalks beyond the curbs are ``curb_height`` higher. Objects are boxes (buildings,
car bodies and cabins, bicycles, with a yaw), vertical capped cylinders (poles, trunks, people) and spheres (tree
crowns). Moving objects (cars, pedestrians, cyclists) translate with constant velocity.

Everything is deterministic for a seed.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from occmae_core.simulate.drive import Drive


class Label(IntEnum):
    """Per-point class of the simulated ``label`` field (0 is never written: every return hits something)."""

    ROAD = 1
    SIDEWALK = 2
    CURB = 3
    BUILDING = 4
    VEGETATION = 5
    POLE = 6
    CAR = 7
    PEDESTRIAN = 8
    CYCLIST = 9


@dataclass
class Primitives:
    """Object geometry at one instant, as arrays (world frame, metres).

    boxes: centre (K, 3), half extents (K, 3), yaw (K,) radians, label (K,), reflectivity (K,) in 0..1.
    cylinders: centre xy (L, 2), z bottom and top (L, 2), radius (L,), label (L,), reflectivity (L,).
    spheres: centre (M, 3), radius (M,), label (M,), reflectivity (M,).
    """

    box_c: np.ndarray
    box_h: np.ndarray
    box_yaw: np.ndarray
    box_label: np.ndarray
    box_refl: np.ndarray
    cyl_xy: np.ndarray
    cyl_z: np.ndarray
    cyl_r: np.ndarray
    cyl_label: np.ndarray
    cyl_refl: np.ndarray
    sph_c: np.ndarray
    sph_r: np.ndarray
    sph_label: np.ndarray
    sph_refl: np.ndarray


REFLECTIVITY = {Label.ROAD: 0.08, Label.SIDEWALK: 0.25, Label.CURB: 0.3}


class StreetScene:
    """A street of ``length_m`` metres starting at x = -150, generated from ``seed``.

    Args:
        seed: random seed; the same seed gives the same scene.
        length_m: street length (make it cover the drive plus the sensor range at both ends).
        drive: how the ego moves (default: straight on at the scene's own speed, 6-10 m/s); the street itself
            is the same for every drive of one seed.
    """

    road_half_width = 5.0
    sidewalk_width = 4.0
    curb_height = 0.15

    def __init__(self, seed: int, length_m: float = 600.0, drive: Drive | None = None):
        rng = np.random.default_rng(seed)
        self.seed = seed
        self.drive = drive or Drive()
        self.x0, self.x1 = -150.0, -150.0 + length_m
        self.slope = float(rng.uniform(-0.03, 0.03))
        self.ego_lane_y = -1.75
        self.ego_speed = float(rng.uniform(6.0, 10.0))  # drawn whatever the drive: the rest of the street follows
        if self.drive.speed_mps is not None:
            self.ego_speed = self.drive.speed_mps  # the cruise speed; the cars ahead in the ego lane keep it
        boxes, cyls, sphs = [], [], []
        self._moving: list[tuple[str, int, np.ndarray]] = []  # (kind, index, velocity xy)
        edge = self.road_half_width + self.sidewalk_width
        for side in (-1.0, 1.0):
            # Buildings: blocks with gaps, set back from the sidewalk edge, axis-aligned with the street.
            x = self.x0
            while x < self.x1:
                length = rng.uniform(10, 40)
                depth, height = rng.uniform(8, 20), rng.uniform(5, 25)
                setback = rng.uniform(0, 3)
                yc = side * (edge + setback + depth / 2)
                boxes.append(((x + length / 2, yc, self.ground_z(x + length / 2, yc) + height / 2),
                              (length / 2, depth / 2, height / 2), 0.0, Label.BUILDING, rng.uniform(0.15, 0.5)))
                x += length + rng.uniform(2, 12)
            # Trees and street lights on the sidewalk.
            x = self.x0 + rng.uniform(0, 10)
            while x < self.x1:
                y = side * (self.road_half_width + rng.uniform(1.0, 2.0))
                g = self.ground_z(x, y)
                trunk_h = rng.uniform(2.0, 3.5)
                cyls.append(((x, y), (g, g + trunk_h), rng.uniform(0.12, 0.25), Label.VEGETATION, 0.2))
                r = rng.uniform(1.5, 3.0)
                sphs.append(((x, y, g + trunk_h + r * 0.8), r, Label.VEGETATION, rng.uniform(0.3, 0.45)))
                x += rng.uniform(8, 18)
            x = self.x0 + rng.uniform(0, 20)
            while x < self.x1:
                y = side * (self.road_half_width + 0.5)
                g = self.ground_z(x, y)
                cyls.append(((x, y), (g, g + rng.uniform(6, 8)), 0.1, Label.POLE, 0.6))
                x += rng.uniform(20, 35)
            # Parked cars along the curb.
            x = self.x0 + rng.uniform(0, 8)
            while x < self.x1:
                if rng.random() < 0.6:
                    self._add_car(boxes, rng, x, side * (self.road_half_width - 1.1), rng.normal(0, 0.05))
                x += rng.uniform(5.5, 12)
            # Pedestrians walking along the sidewalk, cyclists riding near the curb.
            for _ in range(int(length_m / 25)):
                x = rng.uniform(self.x0, self.x1)
                y = side * (self.road_half_width + rng.uniform(0.8, 3.5))
                g = self.ground_z(x, y)
                cyls.append(((x, y), (g, g + rng.uniform(1.5, 1.9)), rng.uniform(0.2, 0.3), Label.PEDESTRIAN,
                             rng.uniform(0.2, 0.5)))
                self._moving.append(("cyl", len(cyls) - 1, np.array([rng.choice([-1, 1]) * rng.uniform(0.8, 1.6), 0])))
            for _ in range(int(length_m / 80)):
                x = rng.uniform(self.x0, self.x1)
                y = side * (self.road_half_width - 2.3)
                g = self.ground_z(x, y)
                v = np.array([-side * rng.uniform(3, 6), 0.0])
                boxes.append(((x, y, g + 0.5), (0.85, 0.08, 0.5), 0.0, Label.CYCLIST, 0.4))
                self._moving.append(("box", len(boxes) - 1, v))
                cyls.append(((x, y), (g + 0.8, g + 1.75), 0.22, Label.CYCLIST, 0.35))
                self._moving.append(("cyl", len(cyls) - 1, v))
        # Oncoming traffic in the far lane, and a few cars ahead in the ego lane at about the ego's speed.
        for _ in range(int(length_m / 40)):
            x = rng.uniform(self.x0, self.x1)
            self._add_car(boxes, rng, x, 1.75, 0.0, velocity=np.array([-rng.uniform(5, 14), 0.0]))
        for k in range(3):
            x = 25.0 + 30.0 * k + rng.uniform(0, 10)
            self._add_car(boxes, rng, x, self.ego_lane_y, 0.0, velocity=np.array([self.ego_speed, 0.0]))
        self._boxes, self._cyls, self._sphs = boxes, cyls, sphs

    def _add_car(self, boxes: list, rng: np.random.Generator, x: float, y: float, yaw: float,
                 velocity: np.ndarray | None = None) -> None:
        g = self.ground_z(x, y)
        refl = rng.uniform(0.1, 0.8)
        length, width = rng.uniform(4.0, 4.9), rng.uniform(1.7, 1.95)
        cabin_back = rng.uniform(-0.6, 0.0)
        c, s = np.cos(yaw), np.sin(yaw)
        boxes.append(((x, y, g + 0.7), (length / 2, width / 2, 0.42), yaw, Label.CAR, refl))
        cx = x + c * cabin_back
        cy = y + s * cabin_back
        boxes.append(((cx, cy, g + 1.35), (length * 0.27, width / 2 - 0.07, 0.25), yaw, Label.CAR, refl * 0.7))
        if velocity is not None:
            self._moving.append(("box", len(boxes) - 2, velocity))
            self._moving.append(("box", len(boxes) - 1, velocity))

    # ---------------------------------------------------------------- geometry
    def ground_z(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray | float:
        """Ground height at (x, y): road surface, or curb-high sidewalk beyond the road edge."""
        z = self.slope * np.asarray(x, dtype=np.float64)
        return z + np.where(np.abs(y) >= self.road_half_width, self.curb_height, 0.0)

    def ego_position(self, t: float) -> np.ndarray:
        """(3,) position of the ego vehicle's base (on the road) at time ``t`` seconds."""
        x = self.drive.distance_m(t, self.ego_speed)
        return np.array([x, self.ego_lane_y, float(self.ground_z(x, self.ego_lane_y))])

    def primitives(self, t: float) -> Primitives:
        """Object geometry at time ``t`` seconds (moving objects advanced by velocity x t)."""
        def arr(items, i, dtype=np.float64):
            return np.array([it[i] for it in items], dtype=dtype)

        box_c, cyl_xy = arr(self._boxes, 0).reshape(-1, 3), arr(self._cyls, 0).reshape(-1, 2)
        for kind, i, v in self._moving:
            if kind == "box":
                box_c[i, :2] += v * t
                box_c[i, 2] = float(self.ground_z(box_c[i, 0], box_c[i, 1])) + (self._boxes[i][0][2] - float(
                    self.ground_z(self._boxes[i][0][0], self._boxes[i][0][1])))
            else:
                cyl_xy[i] += v * t
        cyl_z = arr(self._cyls, 1).reshape(-1, 2)
        for kind, i, _ in self._moving:
            if kind == "cyl":
                dz = float(self.ground_z(cyl_xy[i, 0], cyl_xy[i, 1])) - float(
                    self.ground_z(self._cyls[i][0][0], self._cyls[i][0][1]))
                cyl_z[i] += dz
        return Primitives(
            box_c, arr(self._boxes, 1).reshape(-1, 3), arr(self._boxes, 2), arr(self._boxes, 3, np.int16),
            arr(self._boxes, 4), cyl_xy, cyl_z, arr(self._cyls, 2), arr(self._cyls, 3, np.int16),
            arr(self._cyls, 4), arr(self._sphs, 0).reshape(-1, 3), arr(self._sphs, 1), arr(self._sphs, 2, np.int16),
            arr(self._sphs, 3))

    # ---------------------------------------------------------------- ray casting
    def cast(self, origin: np.ndarray, dirs: np.ndarray, t: float, max_range: float) -> tuple[np.ndarray, ...]:
        """Cast rays from ``origin`` (3,) along unit ``dirs`` (A, B, 3), world frame, A azimuth columns.

        Returns (range (A, B) float64, inf for no hit within ``max_range``; label (A, B) int16; reflectivity
        (A, B) float64; cosine of the incidence angle (A, B) float64).
        """
        A, B, _ = dirs.shape
        rng_out = np.full((A, B), np.inf)
        label = np.zeros((A, B), np.int16)
        refl = np.zeros((A, B))
        normal_cos = np.ones((A, B))
        self._cast_ground(origin, dirs, rng_out, label, refl, normal_cos, max_range)
        prims = self.primitives(t)
        col_step = 2 * np.pi / A

        def columns(cx: float, cy: float, radius: float) -> np.ndarray | None:
            """Azimuth columns whose rays can reach a bounding circle (centre, radius)."""
            dx, dy = cx - origin[0], cy - origin[1]
            d = np.hypot(dx, dy)
            if d - radius > max_range:
                return None
            if d <= radius:
                return np.arange(A)
            az = np.arctan2(dy, dx) % (2 * np.pi)
            half = np.arcsin(radius / d) + col_step
            lo, hi = int(np.floor((az - half) / col_step)), int(np.ceil((az + half) / col_step))
            return np.arange(lo, hi + 1) % A

        def update(cols: np.ndarray, tt: np.ndarray, lab: int, rf: float, cos: np.ndarray) -> None:
            sub = rng_out[cols]
            better = tt < sub
            if not better.any():
                return
            sub[better] = tt[better]
            rng_out[cols] = sub
            lb = label[cols]
            lb[better] = lab
            label[cols] = lb
            rr = refl[cols]
            rr[better] = rf
            refl[cols] = rr
            nc = normal_cos[cols]
            nc[better] = cos[better]
            normal_cos[cols] = nc

        for cx, cy, radius, hit, lab, rf in _shapes(prims, origin):
            cols = columns(cx, cy, radius)
            if cols is not None:
                tt, cos = hit(dirs[cols])
                update(cols, tt, lab, rf, cos)
        far = rng_out > max_range
        rng_out[far] = np.inf
        label[far] = 0
        return rng_out, label, refl, normal_cos

    def _cast_ground(self, o: np.ndarray, d: np.ndarray, rng_out: np.ndarray, label: np.ndarray,
                     refl: np.ndarray, normal_cos: np.ndarray, max_range: float) -> None:
        """Road plane, sidewalk planes and the vertical curb faces."""
        s, w, hc = self.slope, self.road_half_width, self.curb_height
        dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
        denom = dz - s * dx
        n_len = np.sqrt(1 + s * s)
        with np.errstate(divide="ignore", invalid="ignore"):
            for lift, lab, inside in ((0.0, Label.ROAD, True), (hc, Label.SIDEWALK, False)):
                tt = (s * o[0] + lift - o[2]) / denom
                y = o[1] + tt * dy
                ok = (tt > 0) & (tt < max_range) & ((np.abs(y) < w) if inside else (np.abs(y) >= w))
                better = ok & (tt < rng_out)
                rng_out[better] = tt[better]
                label[better] = lab
                refl[better] = REFLECTIVITY[lab]
                normal_cos[better] = np.abs(denom[better]) / n_len
            for side in (-1.0, 1.0):
                tt = (side * w - o[1]) / dy
                x = o[0] + tt * dx
                z = o[2] + tt * dz - s * x
                ok = (tt > 0) & (z >= 0) & (z <= hc) & (tt < rng_out)
                rng_out[ok] = tt[ok]
                label[ok] = Label.CURB
                refl[ok] = REFLECTIVITY[Label.CURB]
                normal_cos[ok] = np.abs(dy[ok])

    # ---------------------------------------------------------------- true occupancy
    def surface_points(self, t: float, lo: np.ndarray, hi: np.ndarray, spacing: np.ndarray) -> np.ndarray:
        """(P, 3) points on every surface inside the world-frame box [lo, hi), at most ``spacing`` (3,) apart
        along each axis, so that every voxel of at least twice that size touched by a surface gets a point."""
        out = []
        # Ground: one sample per (x, y) cell of the spacing grid, and the curb faces.
        xs = np.arange(lo[0] + spacing[0] / 2, hi[0], spacing[0])
        ys = np.arange(lo[1] + spacing[1] / 2, hi[1], spacing[1])
        gx, gy = np.meshgrid(xs, ys, indexing="ij")
        out.append(np.stack([gx.ravel(), gy.ravel(), np.asarray(self.ground_z(gx, gy)).ravel()], axis=1))
        for side in (-1.0, 1.0):
            y = side * self.road_half_width
            if lo[1] <= y < hi[1]:
                zs = np.arange(0, self.curb_height + 1e-9, spacing[2])
                cx, cz = np.meshgrid(xs, zs, indexing="ij")
                out.append(np.stack([cx.ravel(), np.full(cx.size, y), (self.slope * cx + cz).ravel()], axis=1))
        prims = self.primitives(t)
        for k in range(len(prims.box_c)):
            out.append(_box_surface(prims.box_c[k], prims.box_h[k], prims.box_yaw[k], lo, hi, spacing))
        for k in range(len(prims.cyl_xy)):
            out.append(_cylinder_surface(prims.cyl_xy[k], prims.cyl_z[k], prims.cyl_r[k], lo, hi, spacing))
        for k in range(len(prims.sph_c)):
            out.append(_sphere_surface(prims.sph_c[k], prims.sph_r[k], lo, hi, spacing))
        pts = np.concatenate([p for p in out if len(p)], axis=0)
        keep = np.all((pts >= lo) & (pts < hi), axis=1)
        return pts[keep]


def _shapes(p: Primitives, o: np.ndarray):
    """Every primitive as (centre x, centre y, bounding radius in x-y, ray intersector, label, reflectivity);
    the intersector maps unit directions (..., 3) from origin ``o`` to (distance, |cos incidence|)."""
    for k in range(len(p.box_c)):
        c, h = p.box_c[k], p.box_h[k]
        yield (c[0], c[1], float(np.hypot(h[0], h[1])),
               lambda d, c=c, h=h, yaw=p.box_yaw[k]: _ray_box(o, d, c, h, yaw), int(p.box_label[k]), float(p.box_refl[k]))
    for k in range(len(p.cyl_xy)):
        xy, r = p.cyl_xy[k], float(p.cyl_r[k])
        yield (xy[0], xy[1], r, lambda d, xy=xy, z=p.cyl_z[k], r=r: _ray_cylinder(o, d, xy, z, r),
               int(p.cyl_label[k]), float(p.cyl_refl[k]))
    for k in range(len(p.sph_c)):
        c, r = p.sph_c[k], float(p.sph_r[k])
        yield (c[0], c[1], r, lambda d, c=c, r=r: _ray_sphere(o, d, c, r), int(p.sph_label[k]), float(p.sph_refl[k]))


def _ray_box(o: np.ndarray, d: np.ndarray, c: np.ndarray, h: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray]:
    """Slab test of rays (..., 3) against an oriented box; (distance or inf, |cos incidence|)."""
    cy, sy = np.cos(-yaw), np.sin(-yaw)
    rel = o - c
    ol = np.array([cy * rel[0] - sy * rel[1], sy * rel[0] + cy * rel[1], rel[2]])
    dl = np.stack([cy * d[..., 0] - sy * d[..., 1], sy * d[..., 0] + cy * d[..., 1], d[..., 2]], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dl
        t1 = (-h - ol) * inv
        t2 = (h - ol) * inv
    tmin3 = np.minimum(t1, t2)
    tmin = np.nanmax(tmin3, axis=-1)
    tmax = np.nanmin(np.maximum(t1, t2), axis=-1)
    hit = (tmax >= tmin) & (tmin > 0)
    tt = np.where(hit, tmin, np.inf)
    axis = np.argmax(np.nan_to_num(tmin3, nan=-np.inf), axis=-1)
    cos = np.abs(np.take_along_axis(dl, axis[..., None], axis=-1)[..., 0])
    return tt, cos


def _ray_cylinder(o: np.ndarray, d: np.ndarray, xy: np.ndarray, z: np.ndarray, r: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Rays against a vertical cylinder with a top cap; (distance or inf, |cos incidence|)."""
    ox, oy = o[0] - xy[0], o[1] - xy[1]
    dx, dy, dz = d[..., 0], d[..., 1], d[..., 2]
    a = dx * dx + dy * dy
    b = 2 * (ox * dx + oy * dy)
    cc = ox * ox + oy * oy - r * r
    disc = b * b - 4 * a * cc
    with np.errstate(invalid="ignore", divide="ignore"):
        ts = (-b - np.sqrt(disc)) / (2 * a)
        zs = o[2] + ts * dz
        side = (disc >= 0) & (ts > 0) & (zs >= z[0]) & (zs <= z[1])
        tcap = (z[1] - o[2]) / dz
        px, py = ox + tcap * dx, oy + tcap * dy
        cap = (tcap > 0) & (px * px + py * py <= r * r)
    t_side = np.where(side, ts, np.inf)
    t_cap = np.where(cap, tcap, np.inf)
    tt = np.minimum(t_side, t_cap)
    with np.errstate(invalid="ignore"):
        hx, hy = ox + t_side * dx, oy + t_side * dy
        cos_side = np.abs(hx * dx + hy * dy) / r
    cos = np.where(t_cap < t_side, np.abs(dz), np.nan_to_num(cos_side, nan=1.0))
    return tt, np.clip(cos, 0.0, 1.0)


def _ray_sphere(o: np.ndarray, d: np.ndarray, c: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """Rays against a sphere; (distance or inf, |cos incidence|)."""
    oc = o - c
    b = d @ oc
    cc = float(oc @ oc) - r * r
    disc = b * b - cc
    with np.errstate(invalid="ignore"):
        tt = -b - np.sqrt(disc)
    hit = (disc >= 0) & (tt > 0)
    tt = np.where(hit, tt, np.inf)
    with np.errstate(invalid="ignore"):
        cos = np.abs(np.sqrt(np.maximum(disc, 0))) / r
    return tt, np.clip(cos, 0.0, 1.0)


def _grid(a: float, b: float, step: float) -> np.ndarray:
    n = max(int(np.ceil((b - a) / step)), 1)
    return np.linspace(a, b, n + 1)


def _box_surface(c: np.ndarray, h: np.ndarray, yaw: float, lo: np.ndarray, hi: np.ndarray,
                 spacing: np.ndarray) -> np.ndarray:
    """Points on the six faces of an oriented box, restricted (before sampling, for axis-aligned boxes) to the
    region [lo, hi)."""
    rxy = float(np.hypot(h[0], h[1]))
    if (c[0] + rxy < lo[0] or c[0] - rxy > hi[0] or c[1] + rxy < lo[1] or c[1] - rxy > hi[1]
            or c[2] + h[2] < lo[2] or c[2] - h[2] > hi[2]):
        return np.zeros((0, 3))
    step = float(min(spacing[0], spacing[1]))
    axis_aligned = abs(np.sin(yaw)) < 1e-9
    # local extents clipped to the region when the box is axis aligned (buildings), else full
    ext_lo, ext_hi = -h.copy(), h.copy()
    if axis_aligned:
        ext_lo = np.maximum(ext_lo, lo - c - spacing)
        ext_hi = np.minimum(ext_hi, hi - c + spacing)
        if np.any(ext_lo > ext_hi):
            return np.zeros((0, 3))
    us = [_grid(ext_lo[i], ext_hi[i], step if i < 2 else float(spacing[2])) for i in range(3)]
    faces = []
    for axis in range(3):
        for sgn in (-1.0, 1.0):
            val = sgn * h[axis]
            if val < ext_lo[axis] - 1e-9 or val > ext_hi[axis] + 1e-9:
                continue
            a1, a2 = [i for i in range(3) if i != axis]
            g1, g2 = np.meshgrid(us[a1], us[a2], indexing="ij")
            f = np.empty((g1.size, 3))
            f[:, axis] = val
            f[:, a1] = g1.ravel()
            f[:, a2] = g2.ravel()
            faces.append(f)
    pts = np.concatenate(faces) if faces else np.zeros((0, 3))
    cy, sy = np.cos(yaw), np.sin(yaw)
    out = np.empty_like(pts)
    out[:, 0] = c[0] + cy * pts[:, 0] - sy * pts[:, 1]
    out[:, 1] = c[1] + sy * pts[:, 0] + cy * pts[:, 1]
    out[:, 2] = c[2] + pts[:, 2]
    return out


def _cylinder_surface(xy: np.ndarray, z: np.ndarray, r: float, lo: np.ndarray, hi: np.ndarray,
                      spacing: np.ndarray) -> np.ndarray:
    if xy[0] + r < lo[0] or xy[0] - r > hi[0] or xy[1] + r < lo[1] or xy[1] - r > hi[1]:
        return np.zeros((0, 3))
    step = float(min(spacing[0], spacing[1]))
    n_ang = max(int(np.ceil(2 * np.pi * r / step)), 8)
    ang = 2 * np.pi * np.arange(n_ang) / n_ang
    zs = _grid(z[0], z[1], float(spacing[2]))
    A, Z = np.meshgrid(ang, zs, indexing="ij")
    side = np.stack([xy[0] + r * np.cos(A).ravel(), xy[1] + r * np.sin(A).ravel(), Z.ravel()], axis=1)
    rs = _grid(0, r, step)
    RR, AA = np.meshgrid(rs, ang, indexing="ij")
    top = np.stack([xy[0] + (RR * np.cos(AA)).ravel(), xy[1] + (RR * np.sin(AA)).ravel(),
                    np.full(RR.size, z[1])], axis=1)
    return np.concatenate([side, top])


def _sphere_surface(c: np.ndarray, r: float, lo: np.ndarray, hi: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    if np.any(c + r < lo) or np.any(c - r > hi):
        return np.zeros((0, 3))
    step = float(min(spacing))
    n = max(int(np.ceil(4 * np.pi * r * r / (step * step) * 2.0)), 64)  # Fibonacci points, about step/1.4 apart
    i = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * i / n)
    theta = np.pi * (1 + 5 ** 0.5) * i
    return c + r * np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], axis=1)
