"""A simulated spinning LiDAR that ray-casts a :class:`~mtlfw.data.synthetic.world.World`."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mtlfw.data.synthetic.world import World


def hdl64_elevations() -> np.ndarray:
    """64 beams as on a Velodyne HDL-64E: an upper block of 32 from +2.0 to -8.33 deg and a
    lower block of 32 from -8.83 to -24.9 deg."""
    return np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.9, 32)])


def hdl32_elevations() -> np.ndarray:
    """32 beams as on a Velodyne HDL-32E: +10.67 to -30.67 deg in 1.33 deg steps."""
    return np.linspace(10.67, -30.67, 32)


GROUND, NONE = 0, -1
#: what a ray hit, by the ``material`` index every return carries
MATERIALS = ("ground", "curb", "building", "pole", "trunk", "crown", "vehicle", "pedestrian")
# intensity by material: ground, curb face, building, pole, trunk, crown, vehicle, pedestrian
_REFLECTIVITY = np.array([0.12, 0.20, 0.35, 0.45, 0.25, 0.15, 0.55, 0.30])


@dataclass(frozen=True)
class LidarConfig:
    beams: int = 64
    azimuth_step_deg: float = 0.2
    mount_height: float = 1.9  # sensor above the ground under the ego origin (m)
    max_range: float = 100.0
    range_noise: float = 0.012  # std of the range error (m), clipped at 2.5 sigma
    dropout: float = 0.04  # base probability that a return is lost
    far_dropout: float = 0.25  # extra loss probability at max range (grows with range^2)
    # objects reflect from a body this much inside their labelled box on every side, so that
    # returns with range noise (clipped at 2.5 sigma) stay inside the box they belong to
    object_margin: float = 0.05


def _part(box, along: float, length: float, bottom: float, height: float, width: float) -> list[float]:
    """A body part of the object ``box`` (x, y, z, l, w, h, yaw): centred ``along`` metres ahead
    of the box centre on its heading, ``length`` x ``width`` x ``height``, its base ``bottom``
    metres above the box's base."""
    x, y, z, _, _, h, yaw = box
    return [x + along * np.cos(yaw), y + along * np.sin(yaw), z - h / 2 + bottom + height / 2, length, width, height, yaw]


def object_bodies(objects: np.ndarray, labels: np.ndarray, margin: float) -> tuple[np.ndarray, np.ndarray]:
    """The solid boxes that reflect each object, inside its labelled box by ``margin``, and the
    object each belongs to. Every object is shaped so that its front and rear differ, as real
    ones do (the heading, and the part location of a point, can be told from the points):

    * cars and vans (up to 6.5 m): a lower body over the whole length (55 % of the height) and a
      cabin on it over the rear 55 % of the length;
    * trucks (6.5-10 m): a cab at the front (2.2 m, 75 % of the height), a 0.3 m gap, and the
      cargo box over the rest, full height;
    * buses (longer): one box with the windshield set back: above 40 % of the height the front
      0.6 m is open;
    * pedestrians: legs over the whole footprint (the stride, 50 % of the height, 70 % of the
      width) and the torso and head above them over the rear 60 % of the length (a walking
      person's box reaches further ahead of the body than behind it).
    """
    out, owner = [], []
    for i, b in enumerate(objects):
        length, width, height = np.maximum(np.array(b[3:6]) - 2 * margin, 0.05)
        box = [*b[:3], length, width, height, b[6]]
        if labels[i] != 0:  # pedestrian
            legs, top = 0.5 * height, 0.6 * length
            parts = [_part(box, 0.0, length, 0.0, legs, 0.7 * width),
                     _part(box, -(length - top) / 2, top, legs, height - legs, width)]
        elif length <= 6.5:  # car, van
            body, cab = 0.55 * height, 0.55 * length
            parts = [_part(box, 0.0, length, 0.0, body, width),
                     _part(box, -(length - cab) / 2, cab, body, height - body, 0.92 * width)]
        elif length <= 10.0:  # truck
            cab, gap = min(2.2, 0.3 * length), 0.3
            cargo = length - cab - gap
            parts = [_part(box, (length - cab) / 2, cab, 0.0, 0.75 * height, width),
                     _part(box, -(length - cargo) / 2, cargo, 0.0, height, width)]
        else:  # bus
            low, shield = 0.4 * height, 0.6
            parts = [_part(box, 0.0, length, 0.0, low, width),
                     _part(box, -shield / 2, length - shield, low, height - low, width)]
        out += parts
        owner += [i] * len(parts)
    return np.asarray(out, dtype=np.float64).reshape(-1, 7), np.asarray(owner, dtype=np.int64)


class SpinningLidar:
    """Casts ``beams x (360 / azimuth_step)`` rays from the sensor and returns the first hit
    of each against the terrain (with curbs), structures and objects, so nearer surfaces
    occlude farther ones; then adds range noise and random dropout."""

    def __init__(self, config: LidarConfig | None = None) -> None:
        self.config = cfg = config or LidarConfig()
        if cfg.beams == 64:
            elev = hdl64_elevations()
        elif cfg.beams == 32:
            elev = hdl32_elevations()
        else:
            raise ValueError(f"LidarConfig.beams must be 32 or 64, got {cfg.beams}")
        self.elevations = np.deg2rad(elev)
        n_az = round(360.0 / cfg.azimuth_step_deg)
        self.azimuths = np.arange(n_az) * (2 * np.pi / n_az) - np.pi

    def scan(self, world: World, pose_xy_yaw: tuple[float, float, float], t: float = 0.0, seed: int = 0):
        """Returns points (N, 4) world-frame x, y, z, intensity, the material of each point
        (0 ground, 1 curb face, 2 building, 3 pole, 4 trunk, 5 crown, 6 vehicle, 7 pedestrian),
        the object index of object hits (-1 otherwise), the object boxes at time ``t``, the
        sensor origin, and the ring (beam index, 0 = lowest beam) of each point."""
        cfg = self.config
        rng = np.random.default_rng(seed)
        ex, ey, eyaw = pose_xy_yaw
        gz = float(world.ground_height(np.array([ex]), np.array([ey]))[0])
        o = np.array([ex, ey, gz + cfg.mount_height])
        n_b, n_a = self.elevations.size, self.azimuths.size
        # small per-revolution azimuth jitter, as a real sensor's firing times wander
        az = self.azimuths + eyaw + rng.uniform(-0.5, 0.5) * (2 * np.pi / n_a)
        ce = np.cos(self.elevations)[:, None]
        d = np.stack(
            [ce * np.cos(az)[None, :], ce * np.sin(az)[None, :], np.broadcast_to(np.sin(self.elevations)[:, None], (n_b, n_a))],
            axis=-1,
        )  # (B, A, 3)
        t_hit = np.full((n_b, n_a), np.inf)
        mat = np.full((n_b, n_a), NONE, dtype=np.int64)
        obj = np.full((n_b, n_a), -1, dtype=np.int64)

        self._ground(world, o, d, t_hit, mat, cfg.max_range)
        objects = world.objects_at(t)
        bodies, owner = object_bodies(objects, world.object_labels, cfg.object_margin)
        for i in range(world.structures.shape[0]):
            self._box(o, d, az, world.structures[i], int(world.materials[i]), -1, t_hit, mat, obj, cfg.max_range)
        for body, i in zip(bodies, owner):
            self._box(o, d, az, body, 6 if world.object_labels[i] == 0 else 7, int(i), t_hit, mat, obj, cfg.max_range)
        for s in world.spheres_arr:
            self._sphere(o, d, az, s, t_hit, mat, obj, cfg.max_range)

        hit = np.isfinite(t_hit) & (t_hit <= cfg.max_range)
        r = t_hit[hit]
        keep = rng.random(r.size) >= cfg.dropout + cfg.far_dropout * (r / cfg.max_range) ** 2
        r = r[keep]
        noise = np.clip(rng.normal(0.0, cfg.range_noise, r.size), -2.5 * cfg.range_noise, 2.5 * cfg.range_noise)
        dirs = d[hit][keep]
        pts = o + (r + noise)[:, None] * dirs
        m = mat[hit][keep]
        refl = _REFLECTIVITY[m] * (1.0 + 0.3 * np.abs(dirs[:, 2])) / (1.0 + r / 60.0)
        inten = np.clip(refl + rng.normal(0, 0.02, r.size), 0.0, 1.0)
        points = np.concatenate([pts, inten[:, None]], axis=1)
        # the ring of each return: beams are numbered from the lowest (0) up, as sensors do
        ring = (n_b - 1 - np.nonzero(hit)[0][keep]).astype(np.int16)
        return points, m, obj[hit][keep], objects, o, ring

    @staticmethod
    def _ground(world: World, o, d, t_hit, mat, max_range):
        # near-horizontal upward rays can still meet rising terrain: include them
        down = d[..., 2] < 0.05
        dd = d[down]
        dz = dd[:, 2]

        def residual(t, level, rows):
            x, y = o[0] + t * dd[rows, 0], o[1] + t * dd[rows, 1]
            return o[2] + t * dz[rows] - world.base_height(x, y) - level

        def solve(level):
            """First t with o_z + t d_z = base(o + t d) + level, or inf."""
            t = np.full(dz.size, np.inf)
            steep = np.nonzero(dz < -0.02)[0]
            ts = (world.base_height(o[0], o[1]) + level - o[2]) / dz[steep]
            for _ in range(6):  # fixed point: converges where the ray is steeper than the terrain
                ts = np.clip(ts, 0.0, 2 * max_range)
                x, y = o[0] + ts * dd[steep, 0], o[1] + ts * dd[steep, 1]
                ts = (world.base_height(x, y) + level - o[2]) / dz[steep]
            ok = (ts > 0) & (np.abs(residual(ts, level, steep)) < 1e-3)
            t[steep[ok]] = ts[ok]
            # grazing rays and non-converged ones: march to the first sign change, then bisect
            unsolved = np.ones(dz.size, dtype=bool)  # a mask, not np.setdiff1d: its sort-and-unique took 25 ms a call
            unsolved[steep[ok]] = False
            rest = np.nonzero(unsolved)[0]
            grid = np.geomspace(0.5, 1.2 * max_range, 40)
            if rest.size:
                # a ray above the terrain's upper bound (a line along the ray) at both ends of the
                # march stays above it, so its residual never changes sign: it meets no ground
                def clear(t):
                    x, y = o[0] + t * dd[rest, 0], o[1] + t * dd[rest, 1]
                    return o[2] + t * dz[rest] - world.base_height_upper(x, y) - level > 1e-6

                rest = rest[~(clear(0.0) & clear(grid[-1]))]
            if rest.size:
                f = np.stack([residual(np.full(rest.size, g), level, rest) for g in grid], axis=1)
                below = f <= 0
                has = below.any(axis=1)
                k = np.argmax(below, axis=1)
                sel = np.nonzero(has & (k > 0))[0]
                lo, hi = grid[k[sel] - 1], grid[k[sel]]
                rows = rest[sel]
                for _ in range(20):
                    mid = (lo + hi) / 2
                    neg = residual(mid, level, rows) <= 0
                    hi = np.where(neg, mid, hi)
                    lo = np.where(neg, lo, mid)
                t[rows] = hi
            return t

        t_road = solve(0.0)
        t_side = solve(world.curb)
        valid = np.isfinite(t_road) & (t_road < max_range * 1.2)
        fin = np.isfinite(t_side)
        ts_f = np.where(fin, t_side, 0.0)
        x, y = o[0] + ts_f * dd[:, 0], o[1] + ts_f * dd[:, 1]
        side_first = fin & ~world.on_road(x, y)
        t = np.where(side_first, t_side, t_road)
        material = np.zeros(dz.size, dtype=np.int64)
        # over the road at sidewalk level: the ray may meet a curb face before the road surface
        chk = np.nonzero(~side_first & valid & fin)[0]
        if chk.size:
            ts, tr = t_side[chk], t_road[chk]
            prev = ts.copy()
            found = np.zeros(chk.size, dtype=bool)
            lo, hi = ts.copy(), tr.copy()
            for f in (0.25, 0.5, 0.75, 1.0):
                tt = ts + f * (tr - ts)
                x, y = o[0] + tt * dd[chk, 0], o[1] + tt * dd[chk, 1]
                off = ~world.on_road(x, y) & ~found
                lo = np.where(off, prev, lo)
                hi = np.where(off, tt, hi)
                found |= off
                prev = tt
            idx = np.nonzero(found)[0]
            a, b = lo[idx], hi[idx]
            for _ in range(12):  # bisect the road edge
                mid = (a + b) / 2
                x, y = o[0] + mid * dd[chk[idx], 0], o[1] + mid * dd[chk[idx], 1]
                off = ~world.on_road(x, y)
                b = np.where(off, mid, b)
                a = np.where(off, a, mid)
            t[chk[idx]] = b
            material[chk[idx]] = 1
        ok = (valid | side_first) & np.isfinite(t) & (t > 0)
        sub_t = np.where(ok, t, np.inf)
        tb = t_hit[down]
        better = sub_t < tb
        tb[better] = sub_t[better]
        t_hit[down] = tb
        mb = mat[down]
        mb[better] = material[better]
        mat[down] = mb

    @staticmethod
    def _columns(o, az, cx, cy, radius):
        """Azimuth columns whose rays can pass within ``radius`` of (cx, cy)."""
        dist = np.hypot(cx - o[0], cy - o[1])
        if dist <= radius:
            return np.arange(az.size)
        center = np.arctan2(cy - o[1], cx - o[0])
        half = np.arcsin(min(1.0, radius / dist))
        diff = np.angle(np.exp(1j * (az - center)))
        return np.nonzero(np.abs(diff) <= half + 1e-9)[0]

    def _box(self, o, d, az, box, material, obj_index, t_hit, mat, obj, max_range):
        cx, cy, cz, l, w, h, yaw = box
        if np.hypot(cx - o[0], cy - o[1]) - np.hypot(l, w) / 2 > max_range:
            return
        cols = self._columns(o, az, cx, cy, np.hypot(l, w) / 2)
        if cols.size == 0:
            return
        dd = d[:, cols]  # (B, C, 3)
        c, s = np.cos(yaw), np.sin(yaw)
        ox, oy, oz = o[0] - cx, o[1] - cy, o[2] - cz
        lox, loy = ox * c + oy * s, -ox * s + oy * c
        ldx = dd[..., 0] * c + dd[..., 1] * s
        ldy = -dd[..., 0] * s + dd[..., 1] * c
        ldz = dd[..., 2]
        tn = np.full(ldx.shape, -np.inf)
        tf = np.full(ldx.shape, np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            for orig, dirn, half in ((lox, ldx, l / 2), (loy, ldy, w / 2), (oz, ldz, h / 2)):
                t1 = (-half - orig) / dirn
                t2 = (half - orig) / dirn
                lo_, hi_ = np.minimum(t1, t2), np.maximum(t1, t2)
                par = dirn == 0
                inside = np.abs(orig) <= half
                lo_ = np.where(par, np.where(inside, -np.inf, np.inf), lo_)
                hi_ = np.where(par, np.where(inside, np.inf, -np.inf), hi_)
                tn = np.maximum(tn, lo_)
                tf = np.minimum(tf, hi_)
        th = np.where((tn <= tf) & (tn > 0), tn, np.inf)
        self._keep_nearest(cols, th, material, obj_index, t_hit, mat, obj)

    @staticmethod
    def _keep_nearest(cols, th, material, obj_index, t_hit, mat, obj):
        """Where the new hits ``th`` (B, C) on columns ``cols`` are nearer, they win (occlusion)."""
        cur = t_hit[:, cols]
        better = th < cur
        if not better.any():
            return
        cur[better] = th[better]
        t_hit[:, cols] = cur
        m = mat[:, cols]
        m[better] = material
        mat[:, cols] = m
        ob = obj[:, cols]
        ob[better] = obj_index
        obj[:, cols] = ob

    def _sphere(self, o, d, az, sph, t_hit, mat, obj, max_range):
        cx, cy, cz, r = sph
        cols = self._columns(o, az, cx, cy, r)
        if cols.size == 0:
            return
        dd = d[:, cols]
        oc = o - np.array([cx, cy, cz])
        b = dd @ oc
        disc = b * b - (oc @ oc - r * r)
        with np.errstate(invalid="ignore"):
            th = -b - np.sqrt(disc)
        th = np.where((disc >= 0) & (th > 0), th, np.inf)
        self._keep_nearest(cols, th, 5, -1, t_hit, mat, obj)
