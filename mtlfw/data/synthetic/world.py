"""A procedural street scene, deterministic from a seed.

World frame: x along the main road, y to its left, z up, metres. The scene holds

* terrain: ``base_height(x, y)`` (a gentle slope plus a few long undulations) and, off the
  road, a raised sidewalk level ``base + curb`` (a curb step at every road edge);
* roads: a main road and, often, a crossing road (a junction); their union is the drivable
  area, available as polygons;
* structures: buildings, poles and tree trunks as boxes, tree crowns as spheres;
* objects: parked and moving vehicles of several sizes (cars to buses) and pedestrians, as
  labelled boxes (x, y, z_center, l, w, h, yaw) with velocities.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

VEHICLE, PEDESTRIAN = 0, 1

# (length, width, height) ranges per vehicle type, with sampling weights
VEHICLE_TYPES = {
    "car": ((3.9, 4.9), (1.70, 1.95), (1.40, 1.65), 0.55),
    "suv_van": ((4.6, 5.5), (1.85, 2.10), (1.70, 2.20), 0.25),
    "truck": ((6.5, 10.0), (2.30, 2.60), (2.80, 3.80), 0.12),
    "bus": ((10.5, 12.5), (2.50, 2.60), (3.00, 3.40), 0.08),
}
PEDESTRIAN_SIZE = ((0.45, 0.85), (0.45, 0.80), (1.50, 1.90))


@dataclass(frozen=True)
class WorldConfig:
    extent: float = 110.0  # half-size of the populated area (m)
    junction_prob: float = 0.65
    parked_prob: float = 0.55  # chance that a parking slot holds a vehicle
    moving_per_lane: tuple[int, int] = (1, 4)
    pedestrians: tuple[int, int] = (6, 18)
    crossing_pedestrians: tuple[int, int] = (0, 4)
    ego_clearance: float = 12.0  # no vehicle within this many metres (along the road) of the origin
    # chance that a road side is one uniform row of buildings (equal length, gap, depth, height,
    # setback): a repetitive facade, along which a scan's position is ambiguous up to the period
    facade_rows: float = 0.0


@dataclass
class Road:
    cx: float
    cy: float
    yaw: float  # direction of travel
    length: float
    width: float
    sidewalk: float

    def local(self, x, y):
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        dx, dy = x - self.cx, y - self.cy
        return dx * c + dy * s, -dx * s + dy * c

    def contains(self, x, y, margin: float = 0.0):
        u, v = self.local(x, y)
        return (np.abs(u) <= self.length / 2 + margin) & (np.abs(v) <= self.width / 2 + margin)

    def polygon(self) -> np.ndarray:
        hl, hw = self.length / 2, self.width / 2
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        corners = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
        return np.stack([self.cx + corners[:, 0] * c - corners[:, 1] * s, self.cy + corners[:, 0] * s + corners[:, 1] * c], 1)

    def to_world(self, u, v):
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        return self.cx + u * c - v * s, self.cy + u * s + v * c


class World:
    """One procedural scene; see the module docstring. Everything is drawn from ``seed``.

    ``session`` 0 is the scene as drawn; session k > 0 is the same street (terrain, roads,
    buildings, poles, trees) on another visit: every vehicle and pedestrian is drawn anew
    from (seed, session), so parked cars stand in other slots and traffic is elsewhere, as
    between a mapping drive and a later localization drive.
    """

    def __init__(self, seed: int, config: WorldConfig | None = None, session: int = 0) -> None:
        if int(session) < 0:
            raise ValueError(f"World: session must be >= 0, got {session}")
        self.seed = int(seed)
        self.session = int(session)
        self.config = cfg = config or WorldConfig()
        rng = np.random.default_rng(self.seed)
        # terrain: slope + three long undulations
        self.slope = rng.uniform(-0.03, 0.03, size=2)
        n_w = 3
        amp = rng.uniform(0.03, 0.20, n_w)
        wavelength = rng.uniform(18.0, 70.0, n_w)
        ang = rng.uniform(0, np.pi, n_w)
        self._wk = np.stack([np.cos(ang), np.sin(ang)], 1) * (2 * np.pi / wavelength)[:, None]
        self._wa = amp
        self._wp = rng.uniform(0, 2 * np.pi, n_w)
        self.curb = float(rng.uniform(0.10, 0.18))

        length = 2 * cfg.extent + 60
        w_main = float(rng.uniform(10.0, 14.0))
        self.roads = [Road(0.0, 0.0, 0.0, length, w_main, float(rng.uniform(2.5, 4.5)))]
        if rng.random() < cfg.junction_prob:
            xc = float(rng.uniform(15.0, 55.0)) * (1 if rng.random() < 0.8 else -1)
            self.roads.append(Road(xc, 0.0, np.pi / 2, length, float(rng.uniform(8.0, 12.0)), float(rng.uniform(2.5, 4.0))))

        self._structures: list[np.ndarray] = []  # boxes (7,)
        self._materials: list[int] = []  # 2 building, 3 pole, 4 trunk
        self.spheres: list[np.ndarray] = []  # (x, y, z, r) tree crowns
        self._objects: list[np.ndarray] = []
        self._labels: list[int] = []
        self._vel: list[np.ndarray] = []
        self._populate(rng)
        if self.session:
            self._redraw_objects(np.random.default_rng([self.seed, 0x5E55, self.session]))
        self.structures = np.array(self._structures, dtype=np.float64).reshape(-1, 7)
        self.materials = np.array(self._materials, dtype=np.int64)
        self.spheres_arr = np.array(self.spheres, dtype=np.float64).reshape(-1, 4)
        self.objects = np.array(self._objects, dtype=np.float64).reshape(-1, 7)
        self.object_labels = np.array(self._labels, dtype=np.int64)
        self.velocities = np.array(self._vel, dtype=np.float64).reshape(-1, 2)

    # ---------------------------------------------------------------- terrain
    def base_height(self, x, y):
        h = np.asarray(self.slope[0] * x + self.slope[1] * y)
        # the same operations in the same order, in place: the ray marcher calls this ~250 times a frame
        t, u = np.empty_like(h), np.empty_like(h)
        for (kx, ky), a, p in zip(self._wk, self._wa, self._wp):
            np.multiply(kx, x, out=t)
            np.multiply(ky, y, out=u)
            t += u
            t += p
            np.sin(t, out=t)
            t *= a
            h += t
        return h[()]  # a scalar for scalars

    def base_height_upper(self, x, y):
        """An upper bound of :meth:`base_height`: the slope plane plus every undulation's amplitude
        (linear in x and y, so along a ray it is one straight line)."""
        return self.slope[0] * x + self.slope[1] * y + float(np.abs(self._wa).sum())

    def on_road(self, x, y):
        m = self.roads[0].contains(x, y)
        for r in self.roads[1:]:
            m = m | r.contains(x, y)
        return m

    def ground_height(self, x, y):
        """Terrain height: road surface on the drivable area, sidewalk level (a curb higher) off it."""
        return self.base_height(x, y) + self.curb * (~self.on_road(x, y))

    def drivable_polygons(self) -> list[np.ndarray]:
        return [r.polygon() for r in self.roads]

    # ---------------------------------------------------------------- population
    def _free(self, x, y, radius, boxes) -> bool:
        for b in boxes:
            if np.hypot(b[0] - x, b[1] - y) < radius + max(b[3], b[4]) / 2:
                return False
        return True

    def _off_other_roads(self, road_i, u0, u1, v0, v1, margin) -> bool:
        """The road-aligned rectangle [u0,u1] x [v0,v1] of road ``road_i`` keeps off the others."""
        road = self.roads[road_i]
        uu, vv = np.meshgrid(np.linspace(u0, u1, 6), np.linspace(v0, v1, 4))
        x, y = road.to_world(uu.ravel(), vv.ravel())
        for j, other in enumerate(self.roads):
            if j != road_i and bool(np.any(other.contains(x, y, margin))):
                return False
        return True

    def _add_object(self, x, y, l, w, h, yaw, label, vel=(0.0, 0.0)):
        z = float(self.ground_height(np.array([x]), np.array([y]))[0]) + h / 2
        self._objects.append(np.array([x, y, z, l, w, h, yaw]))
        self._labels.append(label)
        self._vel.append(np.array(vel, dtype=np.float64))

    def _vehicle_size(self, rng):
        names = list(VEHICLE_TYPES)
        p = np.array([VEHICLE_TYPES[n][3] for n in names])
        (l0, l1), (w0, w1), (h0, h1), _ = VEHICLE_TYPES[names[rng.choice(len(names), p=p / p.sum())]]
        return rng.uniform(l0, l1), rng.uniform(w0, w1), rng.uniform(h0, h1)

    def _populate(self, rng) -> None:
        for ri, road in enumerate(self.roads):
            self._buildings(rng, ri, road)
            self._street_furniture(rng, ri, road)
            self._vehicles(rng, ri, road)
        self._pedestrians(rng)

    def _redraw_objects(self, rng) -> None:
        """Replace every vehicle and pedestrian by a fresh draw: the same street on another day."""
        self._objects, self._labels, self._vel = [], [], []
        for ri, road in enumerate(self.roads):
            self._vehicles(rng, ri, road)
        self._pedestrians(rng)

    def _buildings(self, rng, ri: int, road: Road) -> None:
        cfg = self.config
        ext = cfg.extent
        half = road.width / 2
        # on both sides, beyond the sidewalk
        for side in (-1, 1):
            row = None
            if cfg.facade_rows > 0 and rng.random() < cfg.facade_rows:  # (no draw at all when off)
                row = (rng.uniform(10.0, 20.0), rng.uniform(8.0, 20.0), rng.uniform(0.0, 3.0), rng.uniform(5.0, 12.0),
                       rng.uniform(2.0, 5.0))
            u = -ext
            while u < ext:
                if row is None:
                    bl = rng.uniform(8.0, 30.0)
                    depth = rng.uniform(8.0, 20.0)
                    setback = rng.uniform(0.0, 3.0)
                else:
                    bl, depth, setback, hgt, gap = row
                v0 = half + road.sidewalk + setback
                if self._off_other_roads(ri, u, u + bl, side * v0, side * (v0 + depth), road.sidewalk + 1.0) and (
                        row is not None or rng.random() < 0.8):
                    cx, cy = road.to_world(u + bl / 2, side * (v0 + depth / 2))
                    if row is None:
                        hgt = rng.uniform(3.5, 15.0)
                    z = float(self.base_height(np.array([cx]), np.array([cy]))[0]) + self.curb + hgt / 2 - 0.3
                    self._structures.append(np.array([cx, cy, z, bl, depth, hgt + 0.6, road.yaw]))
                    self._materials.append(2)
                u += bl + (rng.uniform(2.0, 12.0) if row is None else gap)

    def _street_furniture(self, rng, ri: int, road: Road) -> None:
        """Poles and trees on the sidewalks."""
        ext = self.config.extent
        half = road.width / 2
        for side in (-1, 1):
            u = -ext + rng.uniform(0, 20)
            while u < ext:
                kind = rng.random()
                v = side * (half + (0.5 if kind < 0.5 else road.sidewalk - 1.0))
                x, y = road.to_world(u, v)
                if self._off_other_roads(ri, u - 1, u + 1, v - 0.3, v + 0.3, 0.3):
                    g = float(self.ground_height(np.array([x]), np.array([y]))[0])
                    if kind < 0.5:
                        ph = rng.uniform(4.5, 8.0)
                        self._structures.append(np.array([x, y, g + ph / 2, 0.25, 0.25, ph, 0.0]))
                        self._materials.append(3)
                    else:
                        th = rng.uniform(1.8, 3.0)
                        r = rng.uniform(1.2, 2.6)
                        self._structures.append(np.array([x, y, g + th / 2, 0.35, 0.35, th, rng.uniform(0, np.pi)]))
                        self._materials.append(4)
                        self.spheres.append(np.array([x, y, g + th + 0.7 * r, r]))
                u += rng.uniform(12.0, 35.0)

    def _vehicles(self, rng, ri: int, road: Road) -> None:
        """Parking strips at the road edges, moving traffic in the lanes: right-hand traffic (the lane
        at v < 0 heads along ``road.yaw``), and parked vehicles face their side's traffic."""
        cfg = self.config
        ext = cfg.extent
        half = road.width / 2
        for side in (-1, 1):
            u = -ext + rng.uniform(0, 8)
            while u < ext:
                l, w, h = self._vehicle_size(rng)
                v = side * (half - 0.3 - w / 2)
                x, y = road.to_world(u + l / 2, v)
                near_ego = np.hypot(x, y) - l / 2 < cfg.ego_clearance
                if rng.random() < cfg.parked_prob and not near_ego and self._off_other_roads(ri, u, u + l, v - w, v + w, 0.5):
                    # facing the way of their side's traffic (right-hand: the lane at v < 0 heads
                    # along road.yaw), as parked cars stand
                    yaw = road.yaw + (np.pi if side > 0 else 0.0) + rng.normal(0, 0.04)
                    self._add_object(x, y, l, w, h, yaw, VEHICLE)
                u += l + rng.uniform(0.8, 6.0)
            n_moving = int(rng.integers(cfg.moving_per_lane[0], cfg.moving_per_lane[1] + 1))
            lane_v = -side * road.width / 4 if ri == 0 else side * road.width / 4
            for _ in range(n_moving):
                l, w, h = self._vehicle_size(rng)
                for _try in range(10):
                    u = rng.uniform(-ext, ext)
                    x, y = road.to_world(u, lane_v)
                    if np.hypot(x, y) - l / 2 > cfg.ego_clearance and self._free(x, y, l / 2 + 2.0, self._objects) and self._off_other_roads(ri, u - l / 2, u + l / 2, lane_v - 1, lane_v + 1, 1.0):
                        heading = road.yaw + (0.0 if lane_v < 0 else np.pi)
                        speed = rng.uniform(3.0, 14.0)
                        self._add_object(x, y, l, w, h, heading + rng.normal(0, 0.02), VEHICLE,
                                         (speed * np.cos(heading), speed * np.sin(heading)))
                        break

    def _pedestrians(self, rng) -> None:
        """Pedestrians on the sidewalks, and a few crossing near the junction."""
        cfg = self.config
        ext = cfg.extent
        n_ped = int(rng.integers(cfg.pedestrians[0], cfg.pedestrians[1] + 1))
        for _ in range(n_ped):
            road = self.roads[int(rng.integers(len(self.roads)))]
            for _try in range(10):
                u = rng.uniform(-ext * 0.8, ext * 0.8)
                v = (1 if rng.random() < 0.5 else -1) * (road.width / 2 + rng.uniform(0.6, road.sidewalk - 0.4))
                x, y = road.to_world(u, v)
                if not bool(self.on_road(np.array([x]), np.array([y]))[0]) and self._free(x, y, 0.8, self._structures + self._objects):
                    self._pedestrian(rng, x, y, moving=rng.random() < 0.6)
                    break
        if len(self.roads) > 1:
            main, cross = self.roads
            for _ in range(int(rng.integers(cfg.crossing_pedestrians[0], cfg.crossing_pedestrians[1] + 1))):
                x = cross.cx + (1 if rng.random() < 0.5 else -1) * (cross.width / 2 + 1.5)
                y = rng.uniform(-main.width / 2 + 0.5, main.width / 2 - 0.5)
                if self._free(x, y, 1.0, self._objects):
                    self._pedestrian(rng, x, y, moving=True, heading=np.pi / 2 if rng.random() < 0.5 else -np.pi / 2)

    def _pedestrian(self, rng, x, y, moving: bool, heading: float | None = None) -> None:
        (l0, l1), (w0, w1), (h0, h1) = PEDESTRIAN_SIZE
        yaw = rng.uniform(-np.pi, np.pi) if heading is None else heading
        speed = rng.uniform(0.5, 1.8) if moving else 0.0
        self._add_object(x, y, rng.uniform(l0, l1), rng.uniform(w0, w1), rng.uniform(h0, h1), yaw, PEDESTRIAN,
                         (speed * np.cos(yaw), speed * np.sin(yaw)))

    # ---------------------------------------------------------------- time
    def objects_at(self, t: float) -> np.ndarray:
        """Object boxes at time ``t`` seconds (moving objects follow their velocity; z follows the terrain)."""
        boxes = self.objects.copy()
        if boxes.shape[0] == 0 or t == 0:
            return boxes
        boxes[:, :2] += self.velocities * t
        moved = np.any(self.velocities != 0, axis=1)
        if moved.any():
            boxes[moved, 2] = self.ground_height(boxes[moved, 0], boxes[moved, 1]) + boxes[moved, 5] / 2
        return boxes
